"""edgevio search: the space file, bad input, infeasible trials, and whole studies on SQLite
and on a PostgreSQL server the test starts (two workers; a worker killed mid-trial)."""

from __future__ import annotations

import glob
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import one_sentence, run_cli

from edgevio.errors import UserError
from edgevio.search import space as spaces

TINY = """
[search]
model = "seed000_csa_mcu"
latency_budget_ms = {budget}
seed = 0
[budget]
epochs = 1
num_sequences = 2
val_sequences = 1
heldout_sequences = 1
duration_s = 4.0
calibration_windows = 8
[params]
num_blocks = [1, 2]
ff_dim = [17, 34]
embedding_dim = [16, 32]
mlp_layers_dim = {{ values = [16, 32], layers = 2 }}
learning_rate = {{ low = 1e-3, high = 5e-3, log = true }}
"""


def tiny_space(tmp_path: Path, budget_ms: float = 5.0, extra: str = "") -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text(TINY.format(budget=budget_ms) + extra)
    return path


def states(url: str, name: str = "tiny") -> list:
    import optuna

    study = optuna.load_study(study_name=name, storage=url)
    return sorted(study.get_trials(deepcopy=False), key=lambda t: t.number)


# ---- the space file ------------------------------------------------------------------------
def test_shipped_spaces_load_and_name_table_v():
    full = spaces.load("seed000")
    assert full.model == "seed000_csa" and full.mlp_layers == (7,)
    names = {p.name for p in full.params}
    for table_v in ("num_blocks", "ff_dim", "embedding_dim", "dw_kernel_size", "pooling_type", "positional_encoding",
                    "dropout", "mlp_dropout", "l2_reg", "weight_decay", "noise_angle", "noise_pos", "use_batch_norm",
                    "optimizer", "learning_rate", "batch_size", "alpha", "beta", "seq_len"):
        assert table_v in names
    assert {f"mlp_layers_dim_{i}" for i in range(1, 8)} <= names
    assert spaces.load("seed000_mcu").model == "seed000_csa_mcu"


@pytest.mark.parametrize("params, words", [
    ("num_blockz = [1, 2]", "unknown parameter 'num_blockz' (did you mean num_blocks?)"),
    ("learning_rate = { low = 1e-2, high = 1e-3 }", "empty range"),
    ("ff_dim = []", "empty list"),
    ("optimizer = ['lion']", "Lion is not in torch"),
    ("dropout = [1.5]", "must be in [0, 1)"),
    ("num_blocks = [1, 1]", "lists a value twice"),
])
def test_space_errors_are_one_sentence(params, words):
    import tomllib

    with pytest.raises(UserError) as exc:
        spaces.parse(tomllib.loads("[params]\n" + params), "s.toml")
    assert words in str(exc.value) and str(exc.value).count(". ") == 0


def test_sampling_maps_table_v_onto_kwargs_and_settings():
    import optuna

    sp = spaces.load("seed000")
    trial = optuna.create_study(directions=["minimize"] * 3).ask()
    model_kw, train_kw = sp.sample(trial)
    assert len(model_kw["mlp_dims"]) == 7 and model_kw["pooling"] in ("avg", "max", "none")
    assert set(train_kw) == {"l2_reg", "weight_decay", "noise_angle_deg", "noise_pos_m", "optimizer", "lr",
                             "batch_size", "alpha", "beta"}


# ---- bad input: exit 2, one sentence, nothing written -------------------------------------
@pytest.mark.parametrize("edit, storage, words", [
    ("[params]\nnum_blockz = [1]\n", None, "unknown"),
    ("[params]\nlearning_rate = { low = 1e-2, high = 1e-3 }\n", None, "empty range"),
    (None, "postgresql+psycopg2://nobody@127.0.0.1:1/nothing", "unreachable"),
    (None, "sqlite:////nonexistent-dir/x/search.db", "unreachable"),
])
def test_bad_input_exits_2_and_writes_nothing(tmp_path, edit, storage, words):
    if storage and storage.startswith("postgresql"):
        pytest.importorskip("psycopg2", reason="psycopg2 (pip install edgevio[postgres]) not installed")
    space = tiny_space(tmp_path) if edit is None else tmp_path / "bad.toml"
    if edit is not None:
        space.write_text(edit)
    out = tmp_path / "results"
    args = ["search", space, "--trials", "2", "-o", out] + (["--storage", storage] if storage else [])
    code, text = run_cli(*args)
    assert code == 2, text
    assert words in one_sentence(text)
    assert not out.exists()


def test_infeasible_configuration_never_trains(tmp_path, monkeypatch):
    """A latency budget nothing meets: every trial is recorded infeasible by check's
    pre-filter (Optuna constraints), and training is never entered."""
    import edgevio.train.loop

    def no_training(*a, **k):
        raise AssertionError("an infeasible configuration was trained")

    monkeypatch.setattr(edgevio.train.loop, "train", no_training)
    out = tmp_path / "r"
    code, text = run_cli("search", tiny_space(tmp_path, budget_ms=0.01), "--trials", "2", "-o", out, "--quiet")
    assert code == 0, text
    trials = states(f"sqlite:///{out / 'search.db'}")
    assert len(trials) == 2
    for t in trials:
        assert t.state.name == "COMPLETE" and t.user_attrs["prefilter"]["feasible"] is False
        assert t.user_attrs["timing"]["train_s"] == 0.0 == t.user_attrs["timing"]["train_cpu_s"]
        assert 0 < t.user_attrs["timing"]["prefilter_cpu_s"] <= t.user_attrs["timing"]["total_cpu_s"]
        assert t.system_attrs["constraints:latency_us_over"] > 0  # Optuna constraint: violated
    assert not glob.glob(str(out / "trials" / "*" / "ckpt.pt"))
    assert "2 infeasible and not trained" in text
    import json

    # the worker's imports, before the trials (here ~0: this test process has them already)
    start = json.loads((out / "results.json").read_text())["worker_start"]
    assert start["workers"] == 1 and start["s"] >= 0 and start["cpu_s"] >= 0


def test_worker_preload_imports_what_a_trial_runs():
    """In a fresh process the preload pays the imports (seconds) and leaves the trial's
    modules loaded."""
    code = ("import json, sys; from edgevio.search.study import preload; t = preload(); "
            "print(json.dumps([t, all(m in sys.modules for m in ('onnxruntime', 'edgevio.export', "
            "'edgevio.quant.quantize', 'edgevio.refint.interpreter', 'edgevio.train.loop'))]))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    import json

    timing, loaded = json.loads(res.stdout.strip().splitlines()[-1])
    assert loaded and timing["s"] > 0.05 and timing["cpu_s"] > 0.05


def test_prefilter_keeps_int8_outputs_so_an_all_npu_configuration_passes(tmp_path):
    """The pre-filter quantizes with int8 graph outputs: quantize's int16 default would put
    the output step on the CPU and reject every configuration of an all-NPU space."""
    import onnx

    from edgevio.search.prefilter import prefilter

    pre = prefilter("seed000_csa_mcu", {"num_blocks": 1}, "stm32n6-npu", tmp_path, False, None)
    assert pre["cpu_steps"] == 0 and pre["feasible"], pre["reasons"]
    model = onnx.load(str(tmp_path / "untrained.q.onnx"))
    producers = {o: n for n in model.graph.node for o in n.output}
    for out in model.graph.output:  # each output dequantizes an int8 tensor
        dq = producers[out.name]
        assert dq.op_type == "DequantizeLinear"
        zp = next(i for i in model.graph.initializer if i.name == dq.input[2])
        assert zp.data_type == onnx.TensorProto.INT8


def test_timeout_stops_the_trial_under_way_and_records_it_failed(tmp_path):
    """--timeout reaches the training loop: a trial whose budget would take minutes stops at
    the next step after the deadline and is recorded FAIL with the reason (a rerun replaces
    it, as for any failed trial); no trial is left RUNNING and no further one starts."""
    space = tmp_path / "long.toml"
    space.write_text(TINY.format(budget=5.0).replace("epochs = 1", "epochs = 1000"))
    out = tmp_path / "r"
    t0 = time.monotonic()
    code, text = run_cli("search", space, "--trials", "3", "--timeout", "2", "-o", out)
    assert code == 0, text
    assert time.monotonic() - t0 < 120  # 1000 epochs would take far longer
    trials = states(f"sqlite:///{out / 'search.db'}", "long")
    assert [t.state.name for t in trials] == ["FAIL"]
    a = trials[0].user_attrs
    assert a["phase"] == "training" and a["error"].startswith("stopped by --timeout during training, at step ")
    assert a["timing"]["train_s"] > 0 and a["timing"]["train_cpu_s"] > 0
    assert "failed in its training phase (stopped by --timeout" in text and "1 failed" in text


def test_storage_url_study_is_opened_once_before_anything_is_written(tmp_path, monkeypatch):
    """With --storage the study is opened (reachable, fits the space) before RESULTS/ is
    written, and that one study object serves the run; the worker loads it for itself."""
    from edgevio.search import study as studies

    opened = []
    real = studies.open_study

    def counting(*a, **k):
        opened.append(k.get("create", a[4] if len(a) > 4 else None))
        return real(*a, **k)

    monkeypatch.setattr(studies, "open_study", counting)
    out = tmp_path / "r"
    code, text = run_cli("search", tiny_space(tmp_path, budget_ms=0.01), "--trials", "1", "-o", out, "--quiet",
                         "--storage", f"sqlite:///{tmp_path / 'shared.db'}")
    assert code == 0, text
    assert opened == [True, False]  # the command's one, then the worker's
    assert len(states(f"sqlite:///{tmp_path / 'shared.db'}")) == 1 and not (out / "search.db").exists()


# ---- whole studies -------------------------------------------------------------------------
@pytest.mark.slow
def test_small_space_runs_to_completion_on_sqlite_and_resumes(tmp_path):
    import json

    out = tmp_path / "r"
    space = tiny_space(tmp_path)
    code, text = run_cli("search", space, "--trials", "3", "-o", out)
    assert code == 0, text
    trials = states(f"sqlite:///{out / 'search.db'}")
    assert [t.number for t in trials] == [0, 1, 2] and all(t.state.name == "COMPLETE" for t in trials)
    assert text.count("trial ") >= 3 and "best: trial" in text
    res = json.loads((out / "results.json").read_text())
    assert res["kind"] == "search" and res["counts"]["finished"] == 3
    cpu = res["cpu_s"]  # the time split in CPU seconds too
    assert 0 < cpu["train"] < cpu["total"] and 0 < cpu["other_share"] < 1 and cpu["score"] > 0
    assert res["best"]["train_command"].startswith("edgevio train seed000_csa_mcu")
    for name in ("pareto.json", "pareto.md", "best.json", "history.png", "pareto.png"):
        assert (out / name).stat().st_size > 0, name
    assert all(len(t.intermediate_values) == 1 for t in trials)  # the val loss went to the pruner's record
    # resume: one more trial, the first three untouched
    code, text = run_cli("search", space, "--trials", "4", "-o", out, "--quiet")
    assert code == 0, text
    again = states(f"sqlite:///{out / 'search.db'}")
    assert len(again) == 4 and [t.values for t in again[:3]] == [t.values for t in trials]
    code, text = run_cli("search", "--show", "tiny", "--storage", f"sqlite:///{out / 'search.db'}")
    assert code == 0 and "Pareto front of study tiny" in text and "best trials by int8 ATE" in text


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def postgres_url():
    """A PostgreSQL server in a temporary directory on a free loopback port (as the
    postgres user when run as root: the server refuses to run as root)."""
    bins = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    initdb = shutil.which("initdb") or (bins[-1] if bins else None)
    if initdb is None:
        pytest.skip("PostgreSQL is not installed (Debian: apt-get install postgresql)")
    pytest.importorskip("psycopg2", reason="psycopg2 (pip install edgevio[postgres]) not installed")
    pg_ctl = str(Path(initdb).with_name("pg_ctl"))
    as_user: list[str] = []
    root = tempfile.mkdtemp(prefix="edgevio-pg-")
    if os.geteuid() == 0:
        import pwd

        try:
            pw = pwd.getpwnam("postgres")
        except KeyError:
            pytest.skip("running as root and there is no postgres user to run the server as")
        os.chmod(root, 0o755)
        os.chown(root, pw.pw_uid, pw.pw_gid)
        as_user = ["runuser", "-u", "postgres", "--"]
    data, port = os.path.join(root, "data"), _free_port()
    subprocess.run(as_user + [initdb, "-D", data, "-A", "trust", "-U", "postgres"], check=True, capture_output=True)
    subprocess.run(as_user + [pg_ctl, "-D", data, "-l", os.path.join(root, "log"), "-w", "-o",
                              f"-h 127.0.0.1 -p {port} -k {root}", "start"], check=True, capture_output=True)
    try:
        yield f"postgresql+psycopg2://postgres@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run(as_user + [pg_ctl, "-D", data, "-m", "immediate", "stop"], capture_output=True)
        shutil.rmtree(root, ignore_errors=True)


@pytest.mark.slow
def test_two_workers_on_postgresql_lose_and_duplicate_no_trial(tmp_path, postgres_url):
    out = tmp_path / "r"
    code, text = run_cli("search", tiny_space(tmp_path), "--trials", "4", "--jobs", "2", "--storage", postgres_url,
                         "-o", out, "--quiet")
    assert code == 0, text
    trials = states(postgres_url)
    assert [t.number for t in trials] == [0, 1, 2, 3]
    # finished, none lost: which trial the median pruner stops depends on the order the two workers finish in
    assert all(t.state.name in ("COMPLETE", "PRUNED") for t in trials), [t.state.name for t in trials]
    assert len({t._trial_id for t in trials}) == 4
    assert "4 trials finished" in text


@pytest.mark.slow
def test_worker_killed_mid_trial_is_failed_and_rerun_completes(tmp_path, postgres_url):
    import optuna

    out = tmp_path / "r"
    space = tiny_space(tmp_path)
    args = [sys.executable, "-m", "edgevio.cli", "search", str(space), "--trials", "2", "--storage", postgres_url,
            "--heartbeat", "1", "-o", str(out), "--quiet"]
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    proc = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    killed = None
    deadline = time.time() + 300
    try:
        while time.time() < deadline and proc.poll() is None:
            try:
                running = optuna.load_study(study_name="tiny", storage=postgres_url).get_trials(
                    deepcopy=False, states=(optuna.trial.TrialState.RUNNING,))
            except KeyError:  # the study is not created yet
                running = []
            if running and running[0].user_attrs.get("phase") in ("training", "scoring"):
                killed = running[0].number
                os.kill(proc.pid, signal.SIGKILL)
                break
            time.sleep(0.2)
    finally:
        if proc.poll() is None and killed is None:
            proc.kill()
        proc.wait()
    assert killed is not None, "no trial reached training in time"
    time.sleep(2.5)  # past the grace period (twice the 1 s heartbeat)
    code, text = subprocess.run(args[:-1], env=env, capture_output=True, text=True).returncode, ""
    assert code == 0
    trials = states(postgres_url)
    failed = [t for t in trials if t.state.name == "FAIL"]
    assert [t.number for t in failed] == [killed]
    assert sum(t.state.name == "COMPLETE" for t in trials) == 2
    assert not [t for t in trials if t.state.name == "RUNNING"]


# ---- what the search needs of `train` ------------------------------------------------------
TINY_TRAIN = dict(num_sequences=2, val_sequences=1, duration_s=4.0, batch_size=32, threads=1, epochs=5)


def test_train_on_epoch_hook_stops_training_and_sees_each_epoch(tmp_path):
    from edgevio.train.loop import TrainConfig, train

    seen = []
    report = train("seed000_csa_mcu", tmp_path / "a.pt", TrainConfig(**TINY_TRAIN), progress=False,
                   on_epoch=lambda entry: seen.append(entry["epoch"]) or len(seen) == 2)
    assert seen == [0, 1] and report["epochs_done"] == 2


@pytest.mark.parametrize("optimizer, l2_reg", [("adamw", 0.0), ("sgd", 1e-2)])
def test_train_takes_table_v_optimizers_and_l2(tmp_path, optimizer, l2_reg):
    from edgevio.train.checkpoint import load_checkpoint
    from edgevio.train.loop import TrainConfig, train

    cfg = TrainConfig(**{**TINY_TRAIN, "epochs": 1}, optimizer=optimizer, l2_reg=l2_reg, weight_decay=0.0)
    report = train("seed000_csa_mcu", tmp_path / "a.pt", cfg, progress=False)
    assert np.isfinite(report["val_loss"])
    assert load_checkpoint(tmp_path / "a.pt")["config"]["optimizer"] == optimizer


def test_unknown_optimizer_is_one_sentence(tmp_path):
    from edgevio.train.loop import TrainConfig, train

    with pytest.raises(UserError, match="optimizer 'lion' is not one of adam, adamw, sgd"):
        train("seed000_csa_mcu", tmp_path / "a.pt", TrainConfig(**TINY_TRAIN, optimizer="lion"), progress=False)


# ---- the int8 score ------------------------------------------------------------------------
def test_batched_int8_rollout_equals_each_sequence_alone_byte_for_byte(tmp_path):
    """The scoring rollout runs the held-out sequences side by side through the integer
    reference (one batch row each; the feedback is sequential within a sequence only): its
    poses are those of rolling each sequence out on its own, byte for byte, also once the
    shorter sequence has ended and the batch shrinks."""
    from edgevio.data.windows import seed000_dataset
    from edgevio.demo import shipped_checkpoint
    from edgevio.search.scoring import int8_model
    from edgevio.train.evaluate import rollout_with

    calib = seed000_dataset(1, 0, duration_s=4.0, T=50)["inputs"][:8]
    predict, compose, mean, scale = int8_model(shipped_checkpoint(), tmp_path, calib)
    held = seed000_dataset(3, 7, duration_s=4.0, T=50)
    ids = held["sequence_ids"]
    keep = np.ones(len(ids), bool)
    keep[np.flatnonzero(ids == ids[0])[-5:]] = False  # the first sequence ends 5 windows early
    x, ids = held["inputs"][keep], ids[keep]
    together = rollout_with(predict, x, ids, mean, scale, compose)
    for s in np.unique(ids):
        ix = np.flatnonzero(ids == s)
        alone = rollout_with(predict, x[ix], ids[ix], mean, scale, compose)
        assert alone.tobytes() == together[ix].tobytes()
    assert np.all(np.isfinite(together))


def test_data_dir_scoring_windows_are_trains_validation_split(tmp_path):
    """With --data DIR the int8 score uses the validation windows `train` held out: val.npz,
    else the last 10 % of train.npz (the task's own split, not a copy of it)."""
    from edgevio import fileio
    from edgevio.data.windows import seed000_dataset
    from edgevio.demo import shipped_checkpoint
    from edgevio.search.data import validation_arrays

    d = seed000_dataset(1, 3, duration_s=4.0, T=50)
    x, y = d["inputs"].astype(np.float32), d["targets"].astype(np.float32)
    fileio.write_npz(tmp_path / "train.npz", {"window": x, "pose": y})
    vx, vy = validation_arrays(tmp_path, shipped_checkpoint())
    k = len(x) // 10
    assert np.array_equal(vx, x[-k:]) and np.array_equal(vy, y[-k:])
    fileio.write_npz(tmp_path / "val.npz", {"window": x[:5], "pose": y[:5]})
    vx, vy = validation_arrays(tmp_path, shipped_checkpoint())
    assert np.array_equal(vx, x[:5]) and np.array_equal(vy, y[:5])
