"""The report's figures, drawn with matplotlib from the commands' JSON reports.

Each function takes report dicts and returns the figure as PNG or SVG bytes. Drawn with
the Agg back end and no timestamps in the file (metadata Date/Software cleared), so that the
same reports give the same bytes on the same matplotlib.
"""

from __future__ import annotations

import io

import numpy as np

NPU, CPU = "#1f77b4", "#d62728"
# one colour per estimate label, fixed so a label keeps its colour across figures
COLOURS = {"ground truth": "black", "float": "#1f77b4", "int8": "#d62728", "dead_reckoning": "#7f7f7f"}
_OTHERS = ["#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf"]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, fmt: str = "png") -> bytes:
    buf = io.BytesIO()
    meta = {"Date": None, "Creator": None} if fmt == "svg" else {"Software": None}
    kw = {"metadata": meta}
    if fmt == "svg":
        import matplotlib

        matplotlib.rcParams["svg.hashsalt"] = "edgevio"  # stable element ids
    fig.savefig(buf, format=fmt, dpi=100, bbox_inches="tight", **kw)
    _plt().close(fig)
    return buf.getvalue()


def colour(label: str, order: list[str]) -> str:
    if label in COLOURS:
        return COLOURS[label]
    others = [k for k in order if k not in COLOURS]
    return _OTHERS[others.index(label) % len(_OTHERS)] if label in others else _OTHERS[0]


def _label(d: dict) -> str:
    return d.get("label") or str(d.get("est", "estimate")).rsplit(".", 1)[0]


def with_series(evaluates: list[dict]) -> list[dict]:
    return [d for d in evaluates if isinstance(d.get("series"), dict) and d["series"].get("t_s")]


def _estimates(evaluates: list[dict]) -> list[tuple[dict, dict, str, str]]:
    """(report, its series, label, colour) of every evaluate report with a series: what the
    figures over all estimates draw, each label in its fixed colour."""
    evs = with_series(evaluates)
    order = [_label(d) for d in evs]
    return [(d, d["series"], lab, colour(lab, order)) for d, lab in zip(evs, order)]


def trajectories(evaluates: list[dict], fmt: str = "png") -> bytes:
    """Top view (x, y) and height (z over time) of the reference and every estimate."""
    plt = _plt()
    estimates = _estimates(evaluates)
    fig, (top, height) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [1, 1.4]})
    ref = estimates[0][1]
    top.plot(ref["ref_xyz"][0], ref["ref_xyz"][1], color="black", lw=2, label="ground truth")
    height.plot(ref["t_s"], ref["ref_xyz"][2], color="black", lw=2, label="ground truth")
    for d, s, lab, c in estimates:
        top.plot(s["est_xyz"][0], s["est_xyz"][1], color=c, lw=1.2, label=f"{lab} (align {d.get('align', '-')})")
        height.plot(s["t_s"], s["est_xyz"][2], color=c, lw=1.2, label=lab)
    top.set_xlabel("x [m]"), top.set_ylabel("y [m]"), top.set_title("top view")
    top.set_aspect("equal", adjustable="datalim")
    height.set_xlabel("time [s]"), height.set_ylabel("z [m]"), height.set_title("height")
    top.legend(fontsize=8, loc="best")
    for ax in (top, height):
        ax.grid(alpha=0.3)
    return _save(fig, fmt)


def errors_over_time(evaluates: list[dict], fmt: str = "png") -> bytes:
    """Position error (ATE) and orientation error (ARE) pose by pose, every estimate."""
    plt = _plt()
    fig, (pos, rot) = plt.subplots(2, 1, figsize=(11, 5), sharex=True)
    for _, s, lab, c in _estimates(evaluates):
        pos.plot(s["t_s"], s["ate_m"], color=c, lw=1.2, label=lab)
        rot.plot(s["t_s"], s["are_deg"], color=c, lw=1.2, label=lab)
    pos.set_ylabel("position error [m]"), rot.set_ylabel("orientation error [deg]")
    rot.set_xlabel("time [s]")
    pos.set_title("error against ground truth over time")
    pos.legend(fontsize=8)
    for ax in (pos, rot):
        ax.grid(alpha=0.3)
    return _save(fig, fmt)


def error_cdfs(evaluates: list[dict], fmt: str = "png") -> bytes:
    """Cumulative distribution of the position and orientation errors, every estimate."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for _, s, lab, c in _estimates(evaluates):
        for ax, key in zip(axes, ("ate_m", "are_deg")):
            e = np.sort(np.asarray(s[key], dtype=np.float64))
            ax.step(e, np.arange(1, len(e) + 1) / len(e), where="post", color=c, label=lab)
    axes[0].set_xlabel("position error [m]"), axes[1].set_xlabel("orientation error [deg]")
    for ax in axes:
        ax.set_ylabel("fraction of poses"), ax.set_ylim(0, 1.02), ax.grid(alpha=0.3)
    axes[0].set_title("position error CDF"), axes[1].set_title("orientation error CDF")
    axes[1].legend(fontsize=8, loc="lower right")
    return _save(fig, fmt)


def evaluate_figure(report: dict, fmt: str = "png") -> bytes:
    """`evaluate --plot`: one estimate against its reference, trajectories and errors."""
    plt = _plt()
    s, lab = report["series"], _label(report)
    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    (top, height), (pos, rot) = axes
    top.plot(s["ref_xyz"][0], s["ref_xyz"][1], color="black", lw=2, label="reference")
    top.plot(s["est_xyz"][0], s["est_xyz"][1], color=COLOURS["int8"], lw=1.2, label=f"{lab} (align {report['align']})")
    top.set_aspect("equal", adjustable="datalim"), top.set_title("top view"), top.legend(fontsize=8)
    top.set_xlabel("x [m]"), top.set_ylabel("y [m]")
    height.plot(s["t_s"], s["ref_xyz"][2], color="black", lw=2)
    height.plot(s["t_s"], s["est_xyz"][2], color=COLOURS["int8"], lw=1.2)
    height.set_title("height"), height.set_xlabel("time [s]"), height.set_ylabel("z [m]")
    pos.plot(s["t_s"], s["ate_m"], color=COLOURS["int8"])
    pos.set_title(f"position error (ATE RMSE {report['ate_rmse_m']:.3f} m)"), pos.set_xlabel("time [s]"), pos.set_ylabel("m")
    rot.plot(s["t_s"], s["are_deg"], color=COLOURS["int8"])
    rot.set_title(f"orientation error (ARE RMSE {report['are_rmse_deg']:.2f} deg)"), rot.set_xlabel("time [s]")
    rot.set_ylabel("deg")
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, fmt)


def weakest_layers(quantize: dict, n: int = 5) -> list[tuple[str, str, float]]:
    """(layer, op, SQNR dB) of the n lowest-SQNR layers (layers left in float have none)."""
    rows = [(k, v["op"], v["sqnr_db"]) for k, v in quantize["layers"].items() if v.get("sqnr_db") is not None]
    return sorted(rows, key=lambda r: (r[2], r[0]))[:n]


def sqnr_bars(quantize: dict, n_named: int = 5, fmt: str = "png") -> bytes:
    """Per-layer int8 SQNR on the calibration set, graph order, the weakest layers named."""
    plt = _plt()
    rows = [(k, v["op"], v["sqnr_db"]) for k, v in quantize["layers"].items() if v.get("sqnr_db") is not None]
    weak = {k for k, _, _ in weakest_layers(quantize, n_named)}
    fig, ax = plt.subplots(figsize=(11, 3.8))
    x = np.arange(len(rows))
    vals = [r[2] for r in rows]
    ax.bar(x, vals, color=[CPU if r[0] in weak else NPU for r in rows], width=0.85)
    named = 0
    for i, (k, op, v) in enumerate(rows):
        if k in weak:  # labels staggered in height: neighbours often are both weak
            ax.annotate(f"{k} ({op}) {v:.1f} dB", (i, v), xytext=(0, 10 + 16 * (named % 3)), textcoords="offset points", fontsize=7,
                        rotation=20, ha="left", arrowprops={"arrowstyle": "-", "lw": 0.5})
            named += 1
    ax.set_xlabel(f"layer (graph order, {len(rows)} layers)"), ax.set_ylabel("SQNR int8 vs float [dB]")
    ax.set_title("per-layer SQNR on the calibration set (red: the weakest)")
    if len(rows) <= 40:
        ax.set_xticks(x, [r[0] for r in rows], rotation=90, fontsize=6)
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, fmt)


def placement_strip(check: dict, fmt: str = "png") -> bytes:
    """Every integer step, coloured by the unit it runs on: its MACs and its estimated time."""
    plt = _plt()
    steps = check["steps"]
    x = np.arange(len(steps))
    cols = [NPU if st["unit"] == "npu" else CPU for st in steps]
    fig, (strip, macs, us) = plt.subplots(3, 1, figsize=(11, 5), sharex=True,
                                          gridspec_kw={"height_ratios": [0.35, 1, 1]})
    strip.bar(x, np.ones(len(steps)), color=cols, width=1.0)
    strip.set_yticks([]), strip.set_title(f"placement on {check['target']}: blue NPU, red CPU "
                                          f"({check['summary']['npu_steps']}/{check['summary']['steps']} steps on the NPU)")
    macs.bar(x, [max(st["macs"], 0) for st in steps], color=cols, width=0.9)
    macs.set_ylabel("MACs"), macs.set_yscale("symlog", linthresh=1)
    us.bar(x, [st["us"] or 0.0 for st in steps], color=cols, width=0.9)
    us.set_ylabel("estimated us"), us.set_xlabel("step")
    for ax in (macs, us):
        ax.grid(axis="y", alpha=0.3)
    return _save(fig, fmt)


def memory_map(memory: dict, fmt: str = "png") -> bytes:
    """The activation arena: each tensor a box from its first to its last step (x) at its
    offset and size (y); the arena size and the liveness lower bound as lines."""
    plt = _plt()
    from matplotlib.patches import Rectangle

    fig, ax = plt.subplots(figsize=(11, 4.5))
    placement = memory["placement"]
    last = max([p["last_step"] for p in placement] + [1])
    cmap = plt.get_cmap("tab20")
    for i, p in enumerate(placement):
        ax.add_patch(Rectangle((p["first_step"] - 0.45, p["offset"]), p["last_step"] - p["first_step"] + 0.9, p["bytes"],
                               facecolor=cmap(i % 20), edgecolor="black", lw=0.3, alpha=0.85))
    arena, bound = memory["arena_bytes"], memory["liveness_lower_bound"]
    ax.axhline(arena, color="black", lw=1, label=f"arena {arena:,} B")
    ax.axhline(bound, color=CPU, lw=1, ls="--", label=f"liveness lower bound {bound:,} B")
    ax.set_xlim(-1, last + 1), ax.set_ylim(0, max(arena, bound, 1) * 1.08)
    ax.set_xlabel("step (tensor lifetime)"), ax.set_ylabel("arena offset [bytes]")
    ax.set_title(f"activation arena: {len(placement)} tensors")
    ax.legend(fontsize=8, loc="upper right")
    return _save(fig, fmt)


