"""What a search leaves in RESULTS/, and `edgevio search --show`.

    results.json     "kind": "search": study, space, target, objectives, every trial
                     (state, feasibility, values, timings), the Pareto front, the best trial
    pareto.json      the Pareto front (feasible, complete trials Optuna finds non-dominated)
    pareto.md        the same as a table, then the best configuration's `train` command
    best.json        the best configuration (lowest int8 ATE among feasible trials): model,
                     kwargs, training settings, the `edgevio train` command line
    history.png      ATE of each trial and the best so far (infeasible trials marked)
    pareto.png       ATE against check's latency, weight bytes as colour, the front joined
    importances.png  parameter importances for the ATE (Optuna's PED-ANOVA)

All are written atomically; the plots only where there are trials to plot.
"""

from __future__ import annotations

import io
import json
import math
import shlex
from pathlib import Path
from typing import Any

from edgevio import fileio

FILES = ("results.json", "pareto.json", "pareto.md", "best.json", "history.png", "pareto.png", "importances.png")


MARKER = ".edgevio-search"  # written first into RESULTS/, so a killed run's directory is resumable


def is_results_dir(path: Path) -> bool:
    """A directory an earlier `edgevio search` wrote: its marker, search.db or results.json."""
    if (path / MARKER).is_file() or (path / "search.db").is_file():
        return True
    try:
        return json.loads((path / "results.json").read_text()).get("kind") == "search"
    except (OSError, ValueError, AttributeError):
        return False


def _finite(v):
    return v if isinstance(v, (int, float)) and math.isfinite(v) else None


def trial_record(t) -> dict[str, Any]:
    a = t.user_attrs
    pre = a.get("prefilter", {})
    return {"number": t.number, "state": t.state.name, "feasible": bool(pre.get("feasible", False)),
            "reasons": pre.get("reasons", []), "values": [_finite(v) for v in (t.values or [])],
            "ate_m": a.get("score", {}).get("ate_m"), "latency_us": pre.get("latency_us"),
            "weights_bytes": pre.get("weights_bytes"), "params": dict(t.params),
            "model_kwargs": a.get("model_kwargs", {}), "train_settings": a.get("train_settings", {}),
            "timing": a.get("timing", {}), "val_loss": a.get("val_loss", []),
            "epochs_trained": a.get("epochs_trained", 0)}


def feasible_complete(study) -> list:
    from optuna.trial import TrialState

    return [t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
            if t.user_attrs.get("prefilter", {}).get("feasible") and t.values and math.isfinite(t.values[0])]


def pareto_front(study) -> list:
    """Optuna's non-dominated feasible trials (one objective: the best trial)."""
    ok = feasible_complete(study)
    if not ok:
        return []
    if len(study.directions) == 1:
        return [min(ok, key=lambda t: t.values[0])]
    keep = {t.number for t in ok}
    return sorted((t for t in study.best_trials if t.number in keep), key=lambda t: t.values[0])


def best_trial(study):
    ok = feasible_complete(study)
    return min(ok, key=lambda t: t.values[0]) if ok else None


def train_command(model: str, record: dict, budget: dict, seed: int, data: str = "synthetic",
                  output: str = "best.pt") -> str:
    """The `edgevio train` command line that trains the configuration on the search's data."""
    s = record["train_settings"]
    args = ["edgevio", "train", model, "--data", data, "-o", output, "--epochs", str(budget["epochs"]), "--seed", str(seed)]
    if data == "synthetic":
        args += ["--num-sequences", str(budget["num_sequences"]), "--duration", f"{budget['duration_s']:g}",
                 "--eval-sequences", str(budget["val_sequences"])]
    flags = {"batch_size": "--batch-size", "lr": "--lr", "optimizer": "--optimizer", "weight_decay": "--weight-decay",
             "l2_reg": "--l2-reg", "alpha": "--alpha", "beta": "--beta", "noise_pos_m": "--noise-pos",
             "noise_angle_deg": "--noise-angle"}
    for key, flag in flags.items():
        if key in s:
            args += [flag, f"{s[key]:g}" if isinstance(s[key], float) else str(s[key])]
    for key, value in sorted(record["model_kwargs"].items()):
        args += ["--model-arg", f"{key}={json.dumps(value, separators=(',', ':'))}"]
    return " ".join(shlex.quote(a) for a in args)


def summarize(study, space, target: str) -> dict[str, Any]:
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    records = [trial_record(t) for t in trials]
    finished = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    infeasible = [r for r in records if r["state"] == "COMPLETE" and not r["feasible"]]
    front = [trial_record(t) for t in pareto_front(study)]
    best = best_trial(study)
    best_rec = None
    if best is not None:
        best_rec = trial_record(best)
        best_rec["train_command"] = train_command(space.model, best_rec, space.budget, space.seed,
                                                  study.user_attrs.get("data", "synthetic"))
        best_rec["model"] = space.model
    timing = [r["timing"] for r in records if r["timing"]]
    # the synthetic data is generated once per window length (cached): not counted in the trials
    total = sum(x.get("total_s", 0.0) - x.get("data_s", 0.0) for x in timing)
    train = sum(x.get("train_s", 0.0) for x in timing)
    # the same split in CPU seconds (trials recorded by an edgevio without them: none)
    cpu = None
    if timing and all("total_cpu_s" in x for x in timing):
        cpu_total = sum(x["total_cpu_s"] - x.get("data_cpu_s", 0.0) for x in timing)
        cpu_train = sum(x.get("train_cpu_s", 0.0) for x in timing)
        cpu = {"total": round(cpu_total, 1), "train": round(cpu_train, 1), "other": round(cpu_total - cpu_train, 1),
               "prefilter": round(sum(x.get("prefilter_cpu_s", 0.0) for x in timing), 1),
               "score": round(sum(x.get("score_cpu_s", 0.0) for x in timing), 1),
               "other_share": round((cpu_total - cpu_train) / cpu_total, 4) if cpu_total else None}
    starts = [v for k, v in study.user_attrs.items() if k.startswith("worker_") and k.endswith("_start")]
    return {
        "kind": "search", "study": study.study_name, "space": space.path, "model": space.model, "target": target,
        "objectives": list(space.objectives), "metric": _metric(best),
        "counts": {"trials": len(trials), "finished": len(finished),
                   "complete": sum(r["state"] == "COMPLETE" for r in records),
                   "pruned": sum(r["state"] == "PRUNED" for r in records),
                   "failed": sum(r["state"] == "FAIL" for r in records),
                   "running": sum(r["state"] == "RUNNING" for r in records),
                   "infeasible": len(infeasible),
                   "feasible": sum(r["state"] in ("COMPLETE", "PRUNED") and r["feasible"] for r in records)},
        "time_s": {"total": round(total, 1), "train": round(train, 1), "other": round(total - train, 1),
                   "prefilter": round(sum(x.get("prefilter_s", 0.0) for x in timing), 1),
                   "score": round(sum(x.get("score_s", 0.0) for x in timing), 1),
                   "other_share": round((total - train) / total, 4) if total else None},
        "cpu_s": cpu,
        # each worker's imports before its first trial (study.preload): once per worker, not per trial
        "worker_start": {"workers": len(starts), "s": round(sum(w.get("s", 0.0) for w in starts), 1),
                         "cpu_s": round(sum(w.get("cpu_s", 0.0) for w in starts), 1)},
        "pareto_front": front, "best": best_rec, "trials": records, "files": list(FILES),
    }


def _metric(best) -> str | None:
    return None if best is None else best.user_attrs.get("score", {}).get("metric")


def front_table(summary: dict) -> str:
    lines = [f"Pareto front of study {summary['study']} ({summary['model']} on {summary['target']}; "
             f"{summary['counts']['finished']} finished trials, {summary['counts']['infeasible']} infeasible, "
             f"{summary['counts']['pruned']} pruned, {summary['counts']['failed']} failed)", "",
             "| trial | int8 ATE (m) | latency (us) | weights (B) | parameters |", "|---:|---:|---:|---:|---|"]
    for r in summary["pareto_front"]:
        params = ", ".join(f"{k}={_fmt(v)}" for k, v in sorted(r["params"].items()))
        lines.append(f"| {r['number']} | {r['ate_m']:.4f} | {r['latency_us']:.1f} | {r['weights_bytes']:,} | {params} |")
    if not summary["pareto_front"]:
        lines.append("| - | no feasible complete trial yet | | | |")
    b = summary["best"]
    if b is not None:
        lines += ["", f"best (lowest int8 ATE): trial {b['number']}, ATE {b['ate_m']:.4f} m ({summary['metric']}), "
                      f"{b['latency_us']:.1f} us, {b['weights_bytes']:,} B", "", "    " + b["train_command"]]
    t = summary["time_s"]
    if t["other_share"] is not None:
        lines += ["", f"time: {t['total']:.0f} s in trials (data generation excluded), {t['train']:.0f} s training; "
                      f"everything but training {t['other_share']:.1%} (pre-filter {t['prefilter']:.0f} s, "
                      f"int8 scoring {t['score']:.0f} s)"]
    c = summary.get("cpu_s")
    if c and c["other_share"] is not None:
        lines += [f"CPU time: {c['total']:.0f} s in trials, {c['train']:.0f} s training; everything but training "
                  f"{c['other_share']:.1%} (pre-filter {c['prefilter']:.0f} s, int8 scoring {c['score']:.0f} s)"]
    return "\n".join(lines) + "\n"


def _fmt(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def write(results: Path, study, space, target: str) -> dict[str, Any]:
    summary = summarize(study, space, target)
    fileio.write_json(results / "results.json", summary)
    fileio.write_json(results / "pareto.json", {"kind": "search-pareto", "objectives": summary["objectives"],
                                                "front": summary["pareto_front"]})
    fileio.write_text(results / "pareto.md", front_table(summary))
    if summary["best"] is not None:
        fileio.write_json(results / "best.json", {k: summary["best"][k] for k in
                                                  ("number", "model", "model_kwargs", "train_settings", "params",
                                                   "ate_m", "latency_us", "weights_bytes", "train_command")})
    plots(results, study, summary)
    return summary


def _png(path: Path, fig) -> None:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    fileio.write_bytes(path, buf.getvalue())


def plots(results: Path, study, summary: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = [r for r in summary["trials"] if r["state"] == "COMPLETE"]
    if not recs:
        return
    feas = [r for r in recs if r["feasible"] and r["ate_m"] is not None]
    fig, ax = plt.subplots(figsize=(7, 4))
    if feas:
        ax.plot([r["number"] for r in feas], [r["ate_m"] for r in feas], "o", label="feasible trial")
        best, xs, ys = math.inf, [], []
        for r in sorted(feas, key=lambda r: r["number"]):
            best = min(best, r["ate_m"])
            xs.append(r["number"])
            ys.append(best)
        ax.step(xs, ys, where="post", color="C3", label="best so far")
    infeas = [r["number"] for r in recs if not r["feasible"]]
    if infeas:
        ax.plot(infeas, [0] * len(infeas), "x", color="grey", label="infeasible (not trained)")
    ax.set_xlabel("trial")
    ax.set_ylabel("int8 ATE (m)")
    ax.set_title(f"objective history, study {summary['study']}")
    ax.legend()
    _png(results / "history.png", fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    if feas:
        sc = ax.scatter([r["latency_us"] for r in feas], [r["ate_m"] for r in feas],
                        c=[r["weights_bytes"] / 1024 for r in feas], cmap="viridis")
        fig.colorbar(sc, ax=ax, label="int8 weights (KiB)")
        front = sorted(summary["pareto_front"], key=lambda r: r["latency_us"])
        ax.plot([r["latency_us"] for r in front], [r["ate_m"] for r in front], "o-", mfc="none", color="C3",
                ms=12, label="Pareto front")
        ax.legend()
    ax.set_xlabel("check's latency estimate (us)")
    ax.set_ylabel("int8 ATE (m)")
    ax.set_title("Pareto front (feasible trials)")
    _png(results / "pareto.png", fig)

    imp = importances(study)
    if imp:
        fig, ax = plt.subplots(figsize=(7, max(2.5, 0.3 * len(imp))))
        names = list(imp)[::-1]
        ax.barh(names, [imp[n] for n in names])
        ax.set_xlabel("importance for the int8 ATE (PED-ANOVA)")
        ax.set_title("parameter importances")
        _png(results / "importances.png", fig)


def importances(study) -> dict[str, float]:
    """Optuna's PED-ANOVA importances of the parameters for the ATE, over feasible trials."""
    import warnings

    import optuna

    ok = feasible_complete(study)
    if len(ok) < 3:
        return {}
    view = optuna.create_study(directions=["minimize"])  # in memory: the ATE alone, feasible trials only
    for t in ok:
        view.add_trial(optuna.trial.create_trial(params=t.params, distributions=t.distributions, value=t.values[0]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return optuna.importance.get_param_importances(
                view, evaluator=optuna.importance.PedAnovaImportanceEvaluator())
        except (ValueError, RuntimeError):
            return {}
