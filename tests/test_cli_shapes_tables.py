"""quantize --input-shape for a model exported with a dynamic batch; --top N / --quiet for
the per-layer tables of quantize and check."""

from __future__ import annotations

import numpy as np
import onnx
import pytest

from edgevio import fileio
from edgevio import testmodels as torch_models
from helpers import one_sentence, run_cli


@pytest.fixture(scope="module")
def dynamic(tmp_path_factory):
    """edgevio.testmodels' gated_temporal (9 layers) with its batch made dynamic, as
    torch.onnx.export(..., dynamic_axes={"x": {0: "batch"}}) writes it."""
    d = tmp_path_factory.mktemp("dyn")
    model = onnx.load_model_from_string(torch_models.export("gated_temporal"))
    model.graph.input[0].type.tensor_type.shape.dim[0].dim_param = "batch"
    onnx.save(model, d / "dyn.onnx")
    fileio.write_npz(d / "calib.npz", torch_models.calibration("gated_temporal", 32))
    return d


def test_a_dynamic_batch_is_fixed_with_input_shape(dynamic):
    d = dynamic
    code, out = run_cli("quantize", d / "dyn.onnx", "--calib", d / "calib.npz", "-o", d / "q.onnx")
    assert code == 2 and "--input-shape x=1,..." in one_sentence(out)
    code, out = run_cli("quantize", d / "dyn.onnx", "--calib", d / "calib.npz", "-o", d / "q.onnx",
                        "--input-shape", "x=1,50,17")
    assert code == 0, out
    q = onnx.load(d / "q.onnx")
    assert [v.dim_value for v in q.graph.input[0].type.tensor_type.shape.dim] == [1, 50, 17]
    for bad, message in (("x=1,50,16", "does not fit input 'x'"), ("y=1,50,17", "which is not an input"),
                         ("x=1,a", "is not NAME=D1,D2,..."), ("x=0,50,17", "is not NAME=D1,D2,...")):
        code, out = run_cli("quantize", d / "dyn.onnx", "--calib", d / "calib.npz", "-o", d / "bad.onnx",
                            "--input-shape", bad)
        assert code == 2 and message in one_sentence(out), (bad, out)
    assert not (d / "bad.onnx").exists()


def _table_rows(out: str, header: str) -> list[str]:
    lines = out.splitlines()
    if not any(ln.startswith(header) for ln in lines):
        return []
    start = next(i for i, ln in enumerate(lines) if ln.startswith(header)) + 1
    rows = []
    for ln in lines[start:]:
        if ln.startswith(STEP_SUMMARIES):  # quantize's methods after its table
            break
        if ln and not ln.startswith(("(", "output ", "estimated", "weights", "  ", "left in", "int16 outputs")):
            rows.append(ln)
    return rows


STEP_SUMMARIES = ("held-back output", "bias correction:", "output bias correction", "equalization:", "AdaRound:",
                  "range per tensor")


def test_top_and_quiet_shorten_the_tables(dynamic):
    d = dynamic
    args = ["quantize", d / "dyn.onnx", "--calib", d / "calib.npz", "--input-shape", "x=1,50,17"]
    code, full = run_cli(*args, "-o", d / "q.onnx")
    code3, top3 = run_cli(*args, "-o", d / "q3.onnx", "--top", "3")
    codeq, quiet = run_cli(*args, "-o", d / "qq.onnx", "--quiet")
    assert code == code3 == codeq == 0
    rows = _table_rows(full, "layer ")
    assert len(rows) >= 6 and len(_table_rows(top3, "layer ")) == 3 and _table_rows(quiet, "layer ") == []
    sqnr = {ln.split()[0]: float(ln.split()[-1]) for ln in rows if ln.split()[-1] != "inf"}
    kept = [ln.split()[0] for ln in _table_rows(top3, "layer ")]
    assert sorted(sqnr.values())[:3] == sorted(sqnr[k] for k in kept)  # the three of lowest SQNR
    assert f"({len(rows) - 3} of {len(rows)} layers not shown; these are the 3 of lowest SQNR)" in top3
    assert "output y (int16): SQNR" in quiet  # int16 graph outputs by default
    # the step's summary, not its layers
    assert "bias correction: kept on" in quiet and "before -> after" not in quiet and "before -> after" in full
    code, full = run_cli("check", d / "q.onnx")
    code2, top2 = run_cli("check", d / "q.onnx", "--top", "2")
    codeq, quiet = run_cli("check", d / "q.onnx", "--quiet")
    steps = _table_rows(full, "step ")
    assert code == code2 == codeq == 0 and len(steps) >= 6
    us = sorted((float(ln.split()[4]) for ln in steps), reverse=True)
    assert sorted(float(ln.split()[4]) for ln in _table_rows(top2, "step ")) == sorted(us[:2])
    assert _table_rows(quiet, "step ") == [] and "estimated latency" in quiet
