"""The score of a trained trial: its int8 model, as the firmware computes it.

The checkpoint is exported (with its parity check), quantized on training windows and
lowered to the integer program; the reference interpreter then rolls it out auto-
regressively on the held-out sequences (the host composing the pose increment, as on the
device) and the ATE RMSE (m, unaligned: the start is known) is the search's first objective.
With windows but no sequences (`--data DIR`), the score is the position RMSE of the int8
model on DIR's validation windows, fed their true previous pose.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from edgevio import fileio


def int8_model(checkpoint: Path, workdir: Path, calib_windows: np.ndarray):
    """(predict_raw(x scaled) -> output, compose, mean, scale) of the checkpoint's int8 program."""
    import onnx

    from edgevio.export import export
    from edgevio.infer import reference_predictor
    from edgevio.quant.quantize import quantize
    from edgevio.search.prefilter import OUTPUT_BITS
    from edgevio.zoo.postprocess import composer_from_metadata

    export(checkpoint, workdir / "model.onnx")
    meta = {p.key: p.value for p in onnx.load(str(workdir / "model.onnx")).metadata_props}
    scaler = json.loads(meta["edgevio.input_scaler"])
    mean, scale = np.asarray(scaler["mean"]), np.asarray(scaler["scale"])
    fileio.write_npz(workdir / "calib.npz", {"window": ((calib_windows - mean) / scale).astype(np.float32)})
    # as the pre-filter: int8 outputs and plain ranges (bias correction's passes would cost every trial
    # seconds outside training; they rank models alike)
    quantize(workdir / "model.onnx", workdir / "calib.npz", workdir / "model.q.onnx", sqnr=False,
             bias_correction="off", output_bits=OUTPUT_BITS)
    predict_raw = reference_predictor(workdir / "model.q.onnx")
    return predict_raw, composer_from_metadata(meta), mean, scale


def score(checkpoint: Path, workdir: Path, calib_windows: np.ndarray, heldout: dict | None = None,
          val: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, Any]:
    """{"ate_m": ..., ...} on `heldout` sequences, or on `val` windows without sequences."""
    from edgevio.train.evaluate import rollout_with, score_predictions
    from edgevio.zoo.postprocess import normalize_pose_np

    t0 = time.perf_counter()
    predict_raw, compose, mean, scale = int8_model(checkpoint, workdir, calib_windows)
    if heldout is not None:
        preds = rollout_with(predict_raw, heldout["inputs"], heldout["sequence_ids"], mean, scale, compose)
        ev = score_predictions(heldout, preds)
        m, d = ev["model"], ev["dead_reckoning"]
        out = {"ate_m": m["ate_rmse_m"], "ate_aligned_m": m["ate_rmse_aligned_m"], "are_deg": m["are_rmse_deg"],
               "dead_reckoning_ate_m": d["ate_rmse_m"], "metric": f"held-out rollout ATE ({len(ev['sequences'])} sequences)"}
    else:
        x, y = val
        raw = np.asarray(predict_raw(((x - mean) / scale).astype(np.float32)), np.float64)
        if compose is not None:
            raw = compose(x[:, -1, -7:].astype(np.float64), raw)
        pose = normalize_pose_np(raw)
        out = {"ate_m": float(np.sqrt(np.mean(np.sum((pose[:, :3] - y[:, :3]) ** 2, axis=1)))),
               "metric": f"position RMSE on {len(x)} validation windows (true previous pose)"}
    out["seconds"] = round(time.perf_counter() - t0, 3)
    return out
