"""Summary statistics of an error vector, with evo's names (rmse = sqrt(mean(e^2)))."""

from __future__ import annotations

import numpy as np


def summarize(errors: np.ndarray) -> dict[str, float]:
    e = np.asarray(errors, dtype=np.float64)
    if len(e) == 0:
        return {k: float("nan") for k in ("rmse", "mean", "median", "std", "min", "max", "sse")}
    return {"rmse": float(np.sqrt(np.mean(e * e))), "mean": float(np.mean(e)),
            "median": float(np.median(e)), "std": float(np.std(e)), "min": float(np.min(e)),
            "max": float(np.max(e)), "sse": float(np.sum(e * e))}
