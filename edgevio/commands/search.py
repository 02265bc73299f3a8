"""`edgevio search SPACE --target T --trials N -o RESULTS/`: hardware-aware architecture
search on Optuna; `edgevio search --show STUDY --storage URL`: a study's front and best trials."""

from __future__ import annotations

from pathlib import Path

import click

from edgevio.codegen.targets import DEFAULT_TARGET
from edgevio.errors import UserError


@click.command("search")
@click.argument("space", required=False)
@click.option("--target", default=DEFAULT_TARGET, show_default=True, help="Target profile the pre-filter checks on.")
@click.option("--trials", type=click.IntRange(min=1), default=None,
              help="Finished trials (complete or pruned) the study should hold; a rerun runs what is missing.")
@click.option("--storage", default=None, help="Optuna RDB URL (sqlite:///..., postgresql://...); default "
                                             "an SQLite file RESULTS/search.db.")
@click.option("--study", "study_name", default=None, help="Study name (default: the space's file name).")
@click.option("--jobs", type=click.IntRange(min=1), default=1, show_default=True,
              help="Worker processes on this machine, on the same storage.")
@click.option("--timeout", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Stop after this many seconds: no trial starts after it, and a trial still training "
                   "stops at its next step and is recorded failed (reason: the timeout).")
@click.option("--data", default="synthetic", show_default=True,
              help="'synthetic', or a directory with train.npz [val.npz] ('window', 'pose') as `train` reads.")
@click.option("--heartbeat", type=click.IntRange(min=1), default=10, show_default=True,
              help="Seconds between a running trial's heartbeats; a trial silent for twice that is failed.")
@click.option("-o", "--output", "results", type=click.Path(file_okay=False), default=None,
              help="Results directory (Pareto front, best configuration, plots, trial artefacts).")
@click.option("--show", "show", default=None, metavar="STUDY", help="Print STUDY's front and best trials and exit.")
@click.option("--quiet", is_flag=True, help="No progress bar and no per-trial lines.")
def command(space, target, trials, storage, study_name, jobs, timeout, data, heartbeat, results, show, quiet):
    """Search SPACE (a shipped space: seed000, seed000_mcu; or a .toml file) for the model
    that is most accurate in int8 and deploys on TARGET: each trial builds the zoo model
    with sampled arguments, checks it on the target before training (infeasible: recorded
    as Optuna constraints, not trained), trains it within the space's budget (pruned on
    its validation loss) and scores its int8 model on held-out sequences. Objectives: the
    int8 ATE, check's latency estimate, the weight bytes (Pareto front)."""
    import warnings

    warnings.filterwarnings("ignore", module="optuna")
    if show is not None:
        _show(show, storage)
        return
    from edgevio import fileio
    from edgevio.codegen import targets
    from edgevio.commands._common import check_outputs, data_inputs
    from edgevio.search import results as results_mod
    from edgevio.search import space as spaces
    from edgevio.search import study as studies

    if space is None:
        raise UserError("give a search space (seed000, seed000_mcu or a .toml file), or --show STUDY.")
    if results is None:
        raise UserError("give a results directory with -o RESULTS/.")
    if trials is None:
        raise UserError("give the number of trials with --trials N.")
    sp = spaces.load(space)
    targets.load(target)
    if data != "synthetic":
        if not Path(data).is_dir() or not (Path(data) / "train.npz").is_file():
            raise UserError(f"--data {data} is neither 'synthetic' nor a directory holding train.npz.")
        if any(p.name == "seq_len" for p in sp.params):
            raise UserError(f"--data {data} holds windows of one length: the space cannot search seq_len with it.")
    out = Path(results)
    # every file the run reads: the space, the target profile, the training data
    inputs = [spaces.space_path(space), targets.profile_path(target), *data_inputs(data)]
    # RESULTS/ is written file by file and a rerun resumes the study in it (search.db), so it
    # is never swapped whole: each file it writes is an output, and a non-empty directory
    # must be an earlier search's
    if not out.is_dir():
        check_outputs(inputs=inputs, dirs=[out])
    else:
        check_outputs(inputs=inputs, outputs=[out / f for f in results_mod.FILES + ("search.db", results_mod.MARKER)])
    if out.is_dir() and any(out.iterdir()) and not results_mod.is_results_dir(out):
        raise UserError(f"-o {out} exists, is not empty and holds no earlier search (results.json or search.db): "
                        "name a new or empty directory, or an earlier search's results.")
    url = studies.storage_url(storage, out)
    name = study_name or sp.name
    data = data if data == "synthetic" else str(Path(data).resolve())
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    study = None
    if storage is not None:  # reachable, and the study fits this space, before anything is written
        study = studies.open_study(name, studies.open_storage(url, heartbeat), sp, target, create=True, data=data)
    out.mkdir(parents=True, exist_ok=True)
    fileio.write_text(out / results_mod.MARKER, f"edgevio search results of study {name}\n")
    if study is None:  # the default SQLite file lives in RESULTS/, made just now
        study = studies.open_study(name, studies.open_storage(url, heartbeat), sp, target, create=True, data=data)
    optuna.storages.fail_stale_trials(study)  # a worker killed earlier left its trial running
    done = studies.finished(study)
    quota = studies.quotas(max(0, trials - done), jobs)
    click.echo(f"search {name}: {sp.model} on {target}, {len(sp.params)} parameters, objectives "
               f"{', '.join(sp.objectives)}; {done} of {trials} trials finished, {sum(quota)} to run on "
               f"{len(quota)} worker(s); storage {studies._redact(url)}")
    specs = [studies.WorkerSpec(space_path=str(spaces.space_path(space).resolve()), target=target, results=str(out.resolve()),
                                url=url, study=name, n_trials=q, timeout=timeout, data=data, heartbeat_s=heartbeat, worker=i)
             for i, q in enumerate(quota)]
    progress = studies.Progress(trials, study.get_trials(deepcopy=False), quiet=quiet)
    codes = studies.run(specs, progress) if specs else []
    progress.close()
    optuna.storages.fail_stale_trials(study)
    summary = results_mod.write(out, study, sp, target)
    c = summary["counts"]
    click.echo(f"{c['finished']} trials finished ({c['complete'] - c['infeasible']} trained and scored, "
               f"{c['infeasible']} infeasible and not trained, {c['pruned']} pruned), {c['failed']} failed")
    if summary["best"] is not None:
        b = summary["best"]
        click.echo(f"best: trial {b['number']}, int8 ATE {b['ate_m']:.4f} m, {b['latency_us']:.1f} us, "
                   f"{b['weights_bytes']:,} B; Pareto front of {len(summary['pareto_front'])} -> {out}/pareto.md")
        click.echo(f"  {b['train_command']}")
    else:
        click.echo("no feasible trial was trained and scored yet")
    bad = [code for code in codes if code]
    if bad:
        click.echo(f"{len(bad)} worker process(es) exited with code {bad[0]}: run again to complete the study", err=True)


def _show(name: str, storage: str | None) -> None:
    from edgevio.search import results as results_mod
    from edgevio.search import space as spaces
    from edgevio.search import study as studies

    if storage is None:
        raise UserError("--show needs --storage URL (e.g. sqlite:///RESULTS/search.db).")
    import optuna

    store = studies.open_storage(storage, None)
    names = [s.study_name for s in optuna.study.get_all_study_summaries(store, include_best_trial=False)]
    if name not in names:
        raise UserError(f"study {name!r} does not exist in {studies._redact(storage)} (studies: {', '.join(sorted(names)) or 'none'}).")
    study = optuna.load_study(study_name=name, storage=store)
    attrs = study.user_attrs
    if "space_raw" not in attrs:
        raise UserError(f"study {name!r} was not created by edgevio search (it has no search space).")
    sp = spaces.parse(attrs["space_raw"], attrs.get("space", name))
    summary = results_mod.summarize(study, sp, attrs.get("target", "?"))
    click.echo(results_mod.front_table(summary).rstrip())
    ranked = sorted((r for r in summary["trials"] if r["ate_m"] is not None and r["feasible"] and r["state"] == "COMPLETE"),
                    key=lambda r: r["ate_m"])[:5]
    if ranked:
        click.echo("\nbest trials by int8 ATE:")
        for r in ranked:
            click.echo(f"  trial {r['number']}: ATE {r['ate_m']:.4f} m, {r['latency_us']:.1f} us, {r['weights_bytes']:,} B")
