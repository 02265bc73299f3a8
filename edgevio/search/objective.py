"""One Optuna trial: sample a configuration, pre-filter it on the target, train, score.

An infeasible configuration (Optuna constraints from the pre-filter: memory, CPU steps,
latency budget) is recorded with its latency and weight bytes and an ATE of +inf, and is
never trained. A feasible one trains within the per-trial budget (epochs, and seconds when
set), reporting its validation loss after each epoch to the space's pruner, and is scored
on its int8 model. Timings of each phase are the trial's user attributes.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from edgevio.search import data as trial_data
from edgevio.search.prefilter import prefilter
from edgevio.search.scoring import score
from edgevio.search.space import Space


@dataclass
class TrialContext:
    space: Space
    target: str
    results: Path          # RESULTS/: trials/<number>/ and the data cache live there
    data: str = "synthetic"
    pruner: Any = None     # the Optuna pruner the study was opened with
    deadline: float | None = None  # time.time() at which --timeout runs out: training stops there


class SearchTimeout(Exception):
    """The search's --timeout ran out during a trial's training: the trial fails with this reason."""


def make_pruner(name: str):
    import optuna

    if name == "median":
        # compared with the median of at least 3 trials that trained that far (infeasible
        # trials are complete too, but have no validation losses)
        return optuna.pruners.MedianPruner(n_startup_trials=3, n_warmup_steps=0, n_min_trials=3)
    if name == "successive_halving":
        return optuna.pruners.SuccessiveHalvingPruner()
    return optuna.pruners.NopPruner()


class _ValLossView:
    """The study as a pruner sees it: one minimized value per step, the validation loss.

    Optuna's Trial.report refuses multi-objective studies; its pruners only need the
    trials' intermediate values, which the storage records for any study, and a direction.
    """

    def __init__(self, study):
        import optuna

        self._study, self._storage, self._study_id = study, study._storage, study._study_id
        self.direction = optuna.study.StudyDirection.MINIMIZE

    def get_trials(self, deepcopy: bool = True, states=None):
        return self._study.get_trials(deepcopy=deepcopy, states=states)


def _should_prune(trial, pruner, step: int, value: float) -> bool:
    if len(trial.study.directions) == 1:
        trial.report(value, step)
        return trial.should_prune()
    storage = trial.study._storage
    storage.set_trial_intermediate_value(trial._trial_id, step, value)
    return pruner.prune(_ValLossView(trial.study), storage.get_trial(trial._trial_id))


def train_config(space: Space, train_kw: dict, data_dir: str):
    from edgevio.train.loop import TrainConfig

    b = space.budget
    return TrainConfig(data=str(data_dir), epochs=int(b["epochs"]), seed=space.seed, num_sequences=int(b["num_sequences"]),
                       val_sequences=int(b["val_sequences"]), duration_s=float(b["duration_s"]),
                       checkpoint_every=10**9, threads=int(b["threads"]), **train_kw)


def run_config(space: Space, model_kw: dict, train_kw: dict, target: str, results: Path, workdir: Path,
               data: str = "synthetic", on_epoch: Callable[[dict], bool] | None = None,
               on_phase: Callable[[str, dict], None] = lambda phase, info: None,
               record: dict[str, Any] | None = None, deadline: float | None = None) -> dict[str, Any]:
    """Pre-filter, then (if feasible) train and score one configuration; the trial's record
    (filled into `record` as it goes, so a pruned trial's caller still has its timings).

    on_phase(phase, info) is told of each phase as it starts ("prefilter", "training",
    "scoring") and of the pre-filter's result ("prefiltered"), before training starts.
    At `deadline` (a time.time() value) training stops at the next optimizer step, raising
    SearchTimeout."""
    from edgevio.train.loop import train

    t_start, c_start = time.perf_counter(), time.process_time()
    b = space.budget
    on_phase("prefilter", {})
    pre = prefilter(space.model, model_kw, target, workdir, space.allow_cpu_steps, space.latency_budget_us,
                    seed=space.seed)
    on_phase("prefiltered", pre)
    record = {} if record is None else record
    # wall seconds, and CPU seconds of this process (`_cpu_s`, all its threads): the CPU
    # figures do not grow when other work shares the machine
    record.update(prefilter=pre, timing={"prefilter_s": pre["seconds"], "train_s": 0.0, "score_s": 0.0,
                                         "prefilter_cpu_s": _cpu(c_start), "train_cpu_s": 0.0, "score_cpu_s": 0.0})
    if not pre["feasible"]:
        record["timing"].update(total_s=round(time.perf_counter() - t_start, 3), total_cpu_s=_cpu(c_start))
        return record
    seq_len = int(model_kw.get("seq_len", _zoo_kwarg(space.model, "seq_len", 50)))
    # generated once per window length and cached: not the trial's own cost
    t_data, c_data = time.perf_counter(), time.process_time()
    heldout = None
    if data == "synthetic":
        data_dir = trial_data.synthetic_dir(results / "data", seq_len, int(b["num_sequences"]),
                                            int(b["val_sequences"]), float(b["duration_s"]), space.seed)
        heldout = trial_data.heldout_sequences(int(b["heldout_sequences"]), space.seed, seq_len, float(b["duration_s"]))
    else:
        data_dir = Path(data)
    record["timing"].update(data_s=round(time.perf_counter() - t_data, 3), data_cpu_s=_cpu(c_data))
    on_phase("training", {})
    t_train, c_train = time.perf_counter(), time.process_time()

    def train_time() -> None:
        record["timing"].update(train_s=round(time.perf_counter() - t_train, 3), train_cpu_s=_cpu(c_train))

    def epoch_done(entry: dict) -> bool:
        train_time()
        stop = on_epoch(entry) if on_epoch is not None else False
        return bool(stop) or (bool(b["seconds"]) and time.perf_counter() - t_train >= float(b["seconds"]))

    def step_done(at: dict) -> None:
        if deadline is not None and time.time() >= deadline:
            train_time()
            raise SearchTimeout(f"stopped by --timeout during training, at step {at['step']} "
                                f"(epoch {at['epoch']}, {at['batch']} batches into it)")

    report = train(space.model, workdir / "ckpt.pt", train_config(space, train_kw, data_dir), progress=False,
                   model_kwargs=model_kw, on_epoch=epoch_done, on_step=step_done)
    train_time()
    record["epochs_trained"] = report["epochs_done"]
    on_phase("scoring", {})
    t_score, c_score = time.perf_counter(), time.process_time()
    calib = trial_data.calibration_windows(data_dir, int(b["calibration_windows"]), space.seed)
    if heldout is not None:
        sc = score(workdir / "ckpt.pt", workdir, calib, heldout=heldout)
    else:
        sc = score(workdir / "ckpt.pt", workdir, calib, val=trial_data.validation_arrays(data_dir, workdir / "ckpt.pt"))
    record["score"] = sc
    record["timing"].update(score_s=round(time.perf_counter() - t_score, 3), score_cpu_s=_cpu(c_score),
                            total_s=round(time.perf_counter() - t_start, 3), total_cpu_s=_cpu(c_start))
    return record


def _cpu(since: float) -> float:
    return round(time.process_time() - since, 3)


def objective(trial, ctx: TrialContext):
    import optuna

    space = ctx.space
    multi = len(space.objectives) > 1
    model_kw, train_kw = space.sample(trial)
    trial.set_user_attr("model_kwargs", {k: list(v) if isinstance(v, tuple) else v for k, v in model_kw.items()})
    trial.set_user_attr("train_settings", train_kw)
    history: list[float] = []

    def on_phase(phase: str, info: dict) -> None:
        if phase == "prefiltered":
            trial.set_user_attr("prefilter", info)
            for key, value in info["constraints"].items():
                trial.set_constraint(key, value)
        else:
            trial.set_user_attr("phase", phase)

    def on_epoch(entry: dict) -> bool:
        history.append(entry["val_loss"])
        trial.set_user_attr("val_loss", history)
        if math.isfinite(entry["val_loss"]) and _should_prune(trial, ctx.pruner, entry["epoch"], entry["val_loss"]):
            raise optuna.TrialPruned(f"validation loss {entry['val_loss']:.4g} at epoch {entry['epoch']}")
        return False

    workdir = ctx.results / "trials" / f"{trial.number:05d}"
    t0, c0 = time.perf_counter(), time.process_time()
    record: dict[str, Any] = {}

    def timing() -> dict:  # a pruned or failed trial's, to where it stopped
        return dict(record.get("timing", {}), total_s=round(time.perf_counter() - t0, 3), total_cpu_s=_cpu(c0))
    try:
        run_config(space, model_kw, train_kw, ctx.target, ctx.results, workdir, ctx.data, on_epoch, on_phase, record,
                   ctx.deadline)
    except optuna.TrialPruned:
        if multi:
            # Optuna's TPE cannot rank the pruned trials of a multi-objective study (it asks
            # for the study's one direction): a pruned trial counts as infeasible instead.
            trial.set_constraint("pruned", 1.0)
        trial.set_user_attr("timing", timing())
        raise
    except Exception as exc:  # a configuration the model or a stage refuses: the trial fails, the study goes on
        trial.set_user_attr("timing", timing())
        why = str(exc) if isinstance(exc, SearchTimeout) else \
            f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        trial.set_user_attr("error", why[:300])
        raise
    pre = record["prefilter"]
    trial.set_user_attr("timing", record["timing"])
    if multi:
        trial.set_constraint("pruned", 0.0)
    if not pre["feasible"]:
        trial.set_user_attr("phase", "infeasible")
        return _values(space, math.inf, pre)
    trial.set_user_attr("epochs_trained", record["epochs_trained"])
    trial.set_user_attr("score", record["score"])
    trial.set_user_attr("phase", "done")
    if not math.isfinite(record["score"]["ate_m"]):
        raise RuntimeError(f"the int8 model's ATE is {record['score']['ate_m']} (diverged)")
    return _values(space, record["score"]["ate_m"], pre)


def _values(space: Space, ate: float, pre: dict) -> tuple[float, ...]:
    named = {"ate": ate, "latency": float(pre["latency_us"] or 0.0), "weights": float(pre["weights_bytes"])}
    return tuple(named[o] for o in space.objectives)


def _zoo_kwarg(model: str, key: str, default):
    from edgevio import zoo

    return zoo.entry(model).kwargs.get(key, default)
