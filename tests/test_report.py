"""edgevio report: the commands' JSON reports, recognized by content, as one Markdown page."""

from __future__ import annotations

import json

from click.testing import CliRunner

from edgevio.cli import cli as main


def _reports(differing: int = 0) -> dict[str, dict]:
    timing = {"instructions_per_inference": 1849485.8, "ticks_per_inference": 59183.5}
    return {
        "quantize.json": {"model": "m.onnx", "method": "minmax", "calibration_samples": 512, "weights": "per-channel",
                          "quantized_nodes": 3, "nodes": 4, "output_sqnr_db": {"y": 37.04},
                          "layers": {"/a": {"op": "Conv", "sqnr_db": 41.0}, "/b": {"op": "Mul", "sqnr_db": 20.3}},
                          "float_nodes": [{"node": "/g", "op": "GRU", "reason": "no int8 kernel"}]},
        "check.json": {"target": "stm32n6-npu", "model": "m.q.onnx",
                       "summary": {"npu_steps": 2, "steps": 3, "npu_mac_share": 0.75, "macs": 1000, "estimated_us": 640.1,
                                   "estimated_npu_us": 600.0, "estimated_cpu_us": 40.1},
                       "memory": {"weights_bytes": 28672, "arena_bytes": 9216,
                                  "regions": {"arena": {"region": "axisram2", "use": 0.009, "fits": True}}},
                       "steps": [{"step": "/g", "op": "cpu", "unit": "cpu", "macs": 250, "us": 40.1,
                                  "reasons": ["GRU: no integer lowering"], "notes": []}]},
        "verify_qemu.json": {"sim": "qemu", "vectors": 10, "bytes_compared": 70, "bytes_differing": differing, "timing": timing},
        "validate.json": {"device": "QEMU mps3-an547 UART0", "vectors": 4, "bytes_compared": 28, "bytes_differing": 0, "timing": timing},
        "evaluate_int8.json": {"est": "int8.tum", "ate_rmse_m": 2.2366, "are_rmse_deg": 1.6747, "rpe_trans_rmse_m": 0.0549,
                               "rpe_rot_rmse_deg": 0.1023, "align": "none"},
        "notes.json": {"something": "else"},  # not a report: ignored in a directory
    }


def _write(tmp_path, reports):
    for name, data in reports.items():
        (tmp_path / name).write_text(json.dumps(data))


def test_a_directory_of_reports_becomes_one_page(tmp_path):
    _write(tmp_path, _reports())
    out = tmp_path / "report.md"
    res = CliRunner().invoke(main, ["report", str(tmp_path), "-o", str(out)])
    assert res.exit_code == 0, res.output
    text = out.read_text()
    assert text.startswith("# edgevio report: m.onnx")
    assert "output SQNR (int8 vs float, calibration set): y 37.0 dB" in text
    assert "lowest layer SQNR: /b (Mul) 20.3 dB, /a (Conv) 41.0 dB" in text
    assert "left in float: /g (GRU): no int8 kernel" in text
    assert "2/3 steps on the NPU, 75.0% of 1,000 MACs; estimated 0.640 ms" in text
    assert "| /g | cpu | 250 | 40.1 | GRU: no integer lowering |" in text
    assert "| `verify_qemu.json` | verify --sim qemu | 10 | 70 | 0 | 1,849,486 instructions |" in text
    assert "| `evaluate_int8.json` | int8.tum | 2.237 | 1.67 | 0.055 | 0.10 | none |" in text
    assert "- firmware: PASS: every one of 98 firmware output bytes equals the reference interpreter's over 2 run(s)." in text
    assert text.rstrip().endswith("- accuracy: not judged: no evaluate reports labelled float and int8 "
                                  "(`edgevio evaluate --label float|int8`).")
    again = tmp_path / "again.md"
    CliRunner().invoke(main, ["report", str(tmp_path), "-o", str(again)])
    assert again.read_bytes() == out.read_bytes()  # deterministic


def test_a_mismatch_is_the_verdict(tmp_path):
    _write(tmp_path, _reports(differing=3))
    CliRunner().invoke(main, ["report", str(tmp_path), "-o", str(tmp_path / "r.md")])
    assert "- firmware: FAIL: 3 of 98 firmware output bytes differ from the reference interpreter" in (tmp_path / "r.md").read_text()


def test_bad_inputs_are_exit_2(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "notes.json").write_text(json.dumps({"something": "else"}))
    (tmp_path / "broken.json").write_text("{")
    for args, message in ((["report", str(tmp_path / "empty")], "no edgevio JSON reports found"),
                          (["report", str(tmp_path / "notes.json")], "is not a report of an edgevio command"),
                          (["report", str(tmp_path / "broken.json")], "is not a JSON file"),
                          (["report", str(tmp_path / "missing")], "does not exist")):
        res = CliRunner().invoke(main, args + ["-o", str(tmp_path / "r.md")])
        assert res.exit_code == 2, res.output
        assert message in res.output and len(res.output.strip().splitlines()) == 1
        assert not (tmp_path / "r.md").exists()


def test_a_training_report_shows_its_held_out_rollout_error(tmp_path):
    """train --json writes evaluation.model.ate_rmse_m (commands/train.py): the page quotes it."""
    train = {"model": "seed000_csa_mcu", "epochs_done": 3, "steps": 120, "seconds": 41.2, "data": "synthetic",
             "val_loss": 0.0123, "history": [],
             "evaluation": {"model": {"ate_rmse_m": 1.234, "ate_rmse_aligned_m": 0.5, "are_rmse_deg": 2.0},
                            "dead_reckoning": {"ate_rmse_m": 9.0}, "sequences": ["a"]}}
    (tmp_path / "train.json").write_text(json.dumps(train))
    res = CliRunner().invoke(main, ["report", str(tmp_path / "train.json"), "-o", str(tmp_path / "r.md")])
    assert res.exit_code == 0, res.output
    assert "held-out rollout ATE 1.234 m" in (tmp_path / "r.md").read_text()


def test_rewrite_report_without_equivalence_figure_renders(tmp_path):
    """A rewrite report run with --no-verify has max_relative_diff null: rendered, not a traceback."""
    import json

    from helpers import run_cli

    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "rewrite.json").write_text(json.dumps(
        {"changes": [], "dynamic_matmuls_before": [], "dynamic_matmuls_after": [], "max_relative_diff": None}))
    code, out = run_cli("report", tmp_path / "r", "-o", tmp_path / "report.md")
    assert code == 0, out
    assert "## Rewrites" in (tmp_path / "report.md").read_text()


def test_each_report_is_read_and_parsed_once(tmp_path, monkeypatch):
    """The output check (which files are inputs) and the page come from one read of each file."""
    from edgevio import fileio

    _write(tmp_path, _reports())
    parsed = []
    json_loads = fileio.json_loads
    monkeypatch.setattr(fileio, "json_loads", lambda text: parsed.append(text) or json_loads(text))
    res = CliRunner().invoke(main, ["report", str(tmp_path), "-o", str(tmp_path / "report.md")])
    assert res.exit_code == 0, res.output
    assert len(parsed) == len(_reports()) == len(set(parsed))
