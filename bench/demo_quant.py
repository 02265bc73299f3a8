"""The demo's rollout scored for quantization variants, and where its int8 error comes from.

    python -m bench.demo_quant BUILD [--variant NAME ...]

BUILD is a finished `make demo` directory (model.onnx, calib.npz, heldout.npz; read only).
Per variant (edgevio quantize options, below) the model is quantized into a temporary
directory and rolled out auto-regressively on the demo's held-out trajectories exactly as
edgevio.demo does (int8: the integer reference interpreter, what the firmware computes;
float: onnxruntime), scored on held-out sequence 0 unaligned (ATE m / ARE deg).

It also prints, on the held-out windows fed the float rollout's own poses (no feedback),
the per-component SQNR of the int8 pose_increment against float: which of position and
rotation increments the int8 output loses, without the rollout's feedback mixing them.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from edgevio import fileio

VARIANTS = {
    "minmax": {"equalization": "off", "bias_correction": "off"},
    "default": {"bias_correction": "auto"},
    "default_out8": {"bias_correction": "auto", "output_bits": 8},  # the others: int16 outputs (default)
    "default+adaround": {"bias_correction": "auto", "adaround_iters": 200},
}
HELD_OUT_SEED = 1000  # edgevio.demo's
N_HELD_SEQUENCES = 4


def _score(held, poses, tmp: Path, who: str) -> dict:
    from edgevio.data.loaders import write_tum_trajectory
    from edgevio.data.windows import windows_to_trajectory
    from edgevio.metrics.evaluate import evaluate_files

    ids, stamps = held["sequence_ids"], held["timestamps"]
    s0 = int(np.unique(ids)[0])
    ix = np.flatnonzero(ids == s0)
    write_tum_trajectory(tmp / "gt.tum", windows_to_trajectory(stamps[ix], held["targets"][ix]))
    write_tum_trajectory(tmp / f"{who}.tum", windows_to_trajectory(stamps[ix], poses[ix]))
    r = evaluate_files(tmp / "gt.tum", tmp / f"{who}.tum", align="none")
    return {"ate_m": round(float(r["ate_rmse_m"]), 3), "are_deg": round(float(r["are_rmse_deg"]), 2)}


def component_sqnr(f: np.ndarray, q: np.ndarray) -> list[float]:
    """SQNR (dB) of each output component (last axis) of q against f."""
    f, q = f.reshape(-1, f.shape[-1]).astype(np.float64), q.reshape(-1, q.shape[-1]).astype(np.float64)
    noise = ((f - q) ** 2).sum(axis=0)
    return [round(float(10 * np.log10((f[:, c] ** 2).sum() / max(noise[c], 1e-300))), 1) for c in range(f.shape[1])]


def _fake_int8(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    from edgevio.quant.qdq import qparams_from_range

    out = np.empty_like(x, dtype=np.float64)
    for c in range(x.shape[-1]):
        qp = qparams_from_range(float(lo[c]), float(hi[c]))
        q = np.clip(np.rint(x[..., c] / qp.scale) + qp.zero_point, -128, 127)
        out[..., c] = (q - qp.zero_point) * qp.scale
    return out


def output_floors(f: np.ndarray) -> dict[str, list[float]]:
    """Per component SQNR of the float output through one int8 tensor alone (its min/max
    range over these windows): with the one scale all components share (the graph's Concat),
    and with one scale per component (what splitting the head into two outputs would give)."""
    f = f.reshape(-1, f.shape[-1]).astype(np.float64)
    c = f.shape[1]
    shared = _fake_int8(f, np.full(c, f.min()), np.full(c, f.max()))
    split = _fake_int8(f, f.min(axis=0), f.max(axis=0))
    return {"shared_scale": component_sqnr(f, shared), "scale_per_component": component_sqnr(f, split)}


def run(build: Path, variants: list[str]) -> dict:
    import onnx

    from edgevio.data.windows import seed000_dataset
    from edgevio.infer import run_onnxruntime
    from edgevio.lower.from_qdq import lower_qdq
    from edgevio.quant.quantize import quantize
    from edgevio.refint.interpreter import dequantize_outputs, quantize_inputs, run_program
    from edgevio.train.evaluate import rollout_with
    from edgevio.zoo.postprocess import composer_from_metadata

    model = build / "model.onnx"
    meta = {p.key: p.value for p in onnx.load(str(model)).metadata_props}
    scaler = json.loads(meta["edgevio.input_scaler"])
    mean, scale = np.asarray(scaler["mean"]), np.asarray(scaler["scale"])
    compose = composer_from_metadata(meta)
    held = seed000_dataset(num_sequences=N_HELD_SEQUENCES, seed=HELD_OUT_SEED)
    held_x = fileio.read_npz(build / "heldout.npz")
    input_name = next(iter(held_x))
    ids = held["sequence_ids"]
    out: dict = {"build": str(build), "variants": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        out_name = None

        def float_raw(x):
            return next(iter(run_onnxruntime(model, {input_name: x}).values()))
        est_f = rollout_with(float_raw, held["inputs"], ids, mean, scale, compose)
        out["float"] = _score(held, est_f, tmp, "float")
        # the windows the float rollout saw: the same inputs for float and int8, no feedback
        seen = held["inputs"].astype(np.float32).copy()
        for s in np.unique(ids):
            ix = np.flatnonzero(ids == s)
            prev = np.concatenate([held["inputs"][ix[:1], -1, -7:], est_f[ix[:-1]]])
            seen[ix, :, -7:] = prev[:, None, :]
        seen_std = ((seen - mean) / scale).astype(np.float32)
        f_open = float_raw(seen_std)
        out["output_floor_component_sqnr_db"] = output_floors(f_open)
        for v in variants:
            q = tmp / f"{v}.q.onnx"
            rep = quantize(model, build / "calib.npz", q, **VARIANTS[v])
            prog = lower_qdq(q)
            out_name = next(iter(prog.float_outputs))

            def int8_raw(x, prog=prog, out_name=out_name):
                return dequantize_outputs(prog, run_program(prog, quantize_inputs(prog, {input_name: x})))[out_name]
            est_q = rollout_with(int8_raw, held["inputs"], ids, mean, scale, compose)
            rec = _score(held, est_q, tmp, v)
            rec["open_loop_component_sqnr_db"] = component_sqnr(f_open, int8_raw(seen_std))
            rec["output_scale"] = rep["tensors"][out_name]["scale"]
            rec["chosen"] = rep["steps"].get("selection", {}).get("chosen")
            rec["seconds"] = rep["seconds"]
            out["variants"][v] = rec
    return out


def main(argv: list[str]) -> int:
    args = [a for a in argv if not a.startswith("--")]
    variants = [a.split("=", 1)[1] for a in argv if a.startswith("--variant=")] or list(VARIANTS)
    r = run(Path(args[0]), variants)
    fl = r["output_floor_component_sqnr_db"]
    print(f"int8 output tensor alone, SQNR per component dB: shared scale {fl['shared_scale']}, "
          f"one scale per component {fl['scale_per_component']}")
    print(f"held-out sequence 0, unaligned: float ATE {r['float']['ate_m']} m ARE {r['float']['are_deg']} deg")
    for v, rec in r["variants"].items():
        print(f"  quantized {v:18s} ATE {rec['ate_m']} m ARE {rec['are_deg']} deg  (output scale {rec['output_scale']:.3g}, "
              f"open-loop SQNR per component dB {rec['open_loop_component_sqnr_db']}, chose {rec['chosen']})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
