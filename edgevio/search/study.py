"""The study: its storage, its worker processes and their progress.

Storage is an SQLite file by default (RESULTS/search.db) or any Optuna RDB URL
(postgresql://..., mysql://...), so workers on many machines share one study. Heartbeats
are on: a worker killed mid-trial stops beating, and the next worker to start a trial (or
the next `edgevio search` on the study) marks that trial failed. `--trials N` is the number
of finished trials (complete or pruned) the study should hold: a rerun runs what is
missing, split over the --jobs worker processes.
"""

from __future__ import annotations

import multiprocessing
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from edgevio.errors import UserError

DEFAULT_HEARTBEAT_S = 10


def storage_url(storage: str | None, results: Path) -> str:
    return storage or f"sqlite:///{(results / 'search.db').resolve()}"


def open_storage(url: str, heartbeat_s: int | None = DEFAULT_HEARTBEAT_S):
    """An Optuna RDBStorage on `url`, connected (UserError if it cannot be)."""
    import optuna

    try:
        return optuna.storages.RDBStorage(url, heartbeat_interval=heartbeat_s,
                                          grace_period=None if heartbeat_s is None else 2 * heartbeat_s,
                                          engine_kwargs=_engine_kwargs(url))
    except ModuleNotFoundError as exc:
        raise UserError(f"storage URL {_redact(url)} needs the Python module {exc.name!r} "
                        "(pip install edgevio[postgres] for PostgreSQL).") from None
    except Exception as exc:  # sqlalchemy's ArgumentError, OperationalError, ...
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UserError(f"storage URL {_redact(url)} is unreachable or invalid ({first[:160]}).") from None


def _engine_kwargs(url: str) -> dict:
    # a server that does not answer should fail in seconds, not after the OS's TCP timeout
    if url.startswith(("postgresql", "postgres")):
        return {"connect_args": {"connect_timeout": 5}}
    if url.startswith("sqlite"):
        return {"connect_args": {"timeout": 60}}  # K writers on one file wait for the lock
    return {}


def _redact(url: str) -> str:
    """The URL without its password."""
    from sqlalchemy.engine import make_url

    try:
        return make_url(url).render_as_string(hide_password=True)
    except Exception:
        return url


def directions(objectives) -> list[str]:
    return ["minimize"] * len(objectives)


def sampler(space, worker: int, n_existing: int):
    import optuna

    # seeded per worker and per restart: distinct random start-up suggestions across them
    return optuna.samplers.TPESampler(seed=space.seed * 1_000_003 + worker * 7919 + n_existing,
                                      n_startup_trials=8, multivariate=True, constant_liar=True)


def open_study(name: str, storage, space, target: str, create: bool, worker: int = 0, pruner=None,
               data: str = "synthetic"):
    """Load (or, with create, create) study `name`; a study made for another space or target is refused."""
    import optuna

    existing = {s.study_name: s for s in optuna.study.get_all_study_summaries(storage, include_best_trial=False)}
    if name not in existing and not create:
        raise UserError(f"study {name!r} does not exist in this storage (studies: {', '.join(sorted(existing)) or 'none'}).")
    n = existing[name].n_trials if name in existing else 0
    study = optuna.create_study(study_name=name, storage=storage, directions=directions(space.objectives),
                                sampler=sampler(space, worker, n), pruner=pruner, load_if_exists=True)
    attrs = study.user_attrs
    if not attrs:
        study.set_user_attr("space_digest", space.digest)
        study.set_user_attr("space", str(Path(space.path).resolve()))
        study.set_user_attr("space_raw", space.raw)  # --show needs no file
        study.set_user_attr("target", target)
        study.set_user_attr("model", space.model)
        study.set_user_attr("objectives", list(space.objectives))
        study.set_user_attr("data", data)
    elif attrs.get("space_digest") != space.digest or attrs.get("target") != target:
        raise UserError(f"study {name!r} was created for space {attrs.get('space')} on {attrs.get('target')}, "
                        f"not this space on {target}: name another --study.")
    return study


def finished(study) -> int:
    from optuna.trial import TrialState

    return len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED)))


@dataclass
class WorkerSpec:
    space_path: str
    target: str
    results: str
    url: str
    study: str
    n_trials: int
    timeout: float | None
    data: str
    heartbeat_s: int
    worker: int


def run_worker(spec: WorkerSpec, callbacks=()) -> None:
    """One worker: `spec.n_trials` trials of the study (fewer if the timeout comes first)."""
    import logging
    import warnings

    import optuna

    warnings.filterwarnings("ignore", module="optuna")
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)

    from edgevio.search import space as spaces
    from edgevio.search.objective import TrialContext, make_pruner, objective

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    logging.getLogger("optuna").setLevel(logging.ERROR)  # failed trials are reported by the progress lines
    # Optuna's timeout only stops starting trials; the deadline also stops the one under way
    deadline = None if spec.timeout is None else time.time() + spec.timeout
    space = spaces.load(spec.space_path)
    pruner = make_pruner(space.pruner)
    storage = open_storage(spec.url, spec.heartbeat_s)
    study = open_study(spec.study, storage, space, spec.target, create=False, worker=spec.worker, pruner=pruner)
    study.set_user_attr(f"worker_{spec.worker}_start", preload())
    ctx = TrialContext(space=space, target=spec.target, results=Path(spec.results), data=spec.data, pruner=pruner,
                       deadline=deadline)
    study.optimize(lambda t: objective(t, ctx), n_trials=spec.n_trials, timeout=spec.timeout,
                   catch=(Exception,), callbacks=list(callbacks), gc_after_trial=True)


def preload() -> dict[str, float]:
    """Import what every trial runs (export, quantization, check, the interpreter, training),
    once per worker before its first trial, so that trial's timings are its own work, not
    the worker's start-up; returns that start-up's wall and CPU seconds (results.json's
    `worker_start`)."""
    t0, c0 = time.perf_counter(), time.process_time()
    import onnx  # noqa: F401
    import onnxruntime  # noqa: F401

    import edgevio.commands.check  # noqa: F401
    import edgevio.export  # noqa: F401
    import edgevio.infer  # noqa: F401
    import edgevio.lower.from_qdq  # noqa: F401
    import edgevio.quant.quantize  # noqa: F401
    import edgevio.refint.interpreter  # noqa: F401
    import edgevio.train.evaluate  # noqa: F401
    import edgevio.train.loop  # noqa: F401
    return {"s": round(time.perf_counter() - t0, 3), "cpu_s": round(time.process_time() - c0, 3)}


def _worker_process(spec: WorkerSpec) -> None:
    import torch

    torch.set_num_threads(1)
    run_worker(spec)


def quotas(remaining: int, jobs: int) -> list[int]:
    """`remaining` trials split over at most `jobs` workers (no worker with nothing to do)."""
    return [q for q in (remaining // jobs + (i < remaining % jobs) for i in range(jobs)) if q]


def run(specs: list[WorkerSpec], progress) -> list[int]:
    """Run the workers (in this process for one, else one process each); returns exit codes."""
    if len(specs) == 1:
        run_worker(specs[0], callbacks=[lambda study, trial: progress.update(study.get_trials(deepcopy=False))])
        return [0]
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_worker_process, args=(s,), name=f"edgevio-search-{s.worker}") for s in specs]
    for p in procs:
        p.start()
    monitor = open_storage(specs[0].url, None)
    import optuna

    study = optuna.load_study(study_name=specs[0].study, storage=monitor)
    try:
        while any(p.is_alive() for p in procs):
            progress.update(study.get_trials(deepcopy=False))
            time.sleep(1.0)
    finally:
        for p in procs:
            p.join()
    progress.update(study.get_trials(deepcopy=False))
    return [p.exitcode for p in procs]


def trial_line(t) -> str:
    """One line for a finished trial."""
    from optuna.trial import TrialState

    a: dict[str, Any] = t.user_attrs
    pre = a.get("prefilter", {})
    timing = a.get("timing", {})
    if t.state == TrialState.FAIL:
        why = a.get("error") or t.system_attrs.get("fail_reason") or "its worker stopped: no heartbeat"
        return f"trial {t.number}: failed in its {a.get('phase', 'start-up')} phase ({why.splitlines()[0][:200]})"
    if t.state == TrialState.PRUNED:
        losses = a.get("val_loss", [])
        return (f"trial {t.number}: pruned after epoch {len(losses) - 1} (val loss {losses[-1]:.4g}), "
                f"{pre.get('latency_us', 0):.0f} us, {pre.get('weights_bytes', 0):,} B") if losses else f"trial {t.number}: pruned"
    if not pre.get("feasible", False):
        return (f"trial {t.number}: infeasible, not trained ({'; '.join(pre.get('reasons', []))}; "
                f"pre-filter {timing.get('prefilter_s', 0):.1f} s)")
    sc = a.get("score", {})
    return (f"trial {t.number}: ATE {sc.get('ate_m', float('nan')):.3f} m, {pre['latency_us']:.0f} us, "
            f"{pre['weights_bytes']:,} B (pre-filter {timing.get('prefilter_s', 0):.1f} s, "
            f"train {timing.get('train_s', 0):.1f} s, score {timing.get('score_s', 0):.1f} s)")


class Progress:
    """A bar of finished trials (best feasible ATE so far) and one line per finished trial."""

    def __init__(self, total: int, trials, quiet: bool = False):
        from tqdm import tqdm

        from optuna.trial import TrialState

        self._seen = {t.number for t in trials if t.state.is_finished()}
        done = sum(t.state in (TrialState.COMPLETE, TrialState.PRUNED) for t in trials)
        self.bar = tqdm(total=total, initial=min(done, total), unit="trial", desc="search", disable=quiet,
                        dynamic_ncols=True)
        self.quiet = quiet
        self._best = best_ate(trials)
        self._post()

    def _post(self) -> None:
        if self._best is not None:
            self.bar.set_postfix(best_ate=f"{self._best:.3f} m")

    def update(self, trials) -> None:
        from optuna.trial import TrialState

        for t in sorted(trials, key=lambda t: t.number):
            if t.number in self._seen or not t.state.is_finished():
                continue
            self._seen.add(t.number)
            self.bar.write(trial_line(t)) if not self.quiet else None
            if t.state in (TrialState.COMPLETE, TrialState.PRUNED):
                self.bar.update(1)
        self._best = best_ate(trials)
        self._post()

    def close(self) -> None:
        self.bar.close()


def best_ate(trials) -> float | None:
    import math

    from optuna.trial import TrialState

    ates = [t.values[0] for t in trials if t.state == TrialState.COMPLETE and t.values and math.isfinite(t.values[0])]
    return min(ates) if ates else None
