"""Training runs: the loss goes down, resume continues the same run, checkpoints export, CLI codes."""

import numpy as np
import onnx
import pytest
import torch
from click.testing import CliRunner

from edgevio import export as ex
from edgevio.cli import cli
from edgevio.data.windows import seed000_dataset
from edgevio.train.checkpoint import load_checkpoint
from edgevio.train.evaluate import _imu_stream, dead_reckoning, evaluate_pose7
from edgevio.train.loop import TrainConfig, train

# 2 short sequences: ~150 windows, 5 batches of 32 per epoch.
TINY = dict(num_sequences=2, val_sequences=1, duration_s=4.0, batch_size=32, threads=1, epochs=50)


def _run(out, **kw):
    cfg = TrainConfig(**{**TINY, **kw})
    return train("seed000_csa_mcu", out, cfg, progress=False)


def test_a_short_run_lowers_the_validation_loss(tmp_path):
    first = _run(tmp_path / "a.pt", max_steps=1)
    later = _run(tmp_path / "b.pt", max_steps=60, lr=2e-3)
    assert later["val_loss"] < 0.7 * first["val_loss"]
    ckpt = load_checkpoint(tmp_path / "b.pt")
    assert ckpt["step"] == 60 and ckpt["model"] == "seed000_csa_mcu"
    assert len(ckpt["scaler"]["mean"]) == 17 and ckpt["history"]  # epochs were recorded


def test_resume_continues_exactly_where_the_checkpoint_stopped(tmp_path):
    straight = tmp_path / "straight.pt"
    _run(straight, max_steps=17, checkpoint_every=5)
    split = tmp_path / "split.pt"
    _run(split, max_steps=12, checkpoint_every=5)          # stops mid-epoch (12 = 2 x 5 + 2)
    assert load_checkpoint(split)["step"] == 12
    cfg = TrainConfig(**{**TINY, "max_steps": 17})
    train("seed000_csa_mcu", split, cfg, resume=True, progress=False)
    a, b = load_checkpoint(straight), load_checkpoint(split)
    assert b["step"] == 17 and b["epoch"] == a["epoch"] and b["batch"] == a["batch"]
    for k in a["state_dict"]:
        assert torch.allclose(a["state_dict"][k], b["state_dict"][k], atol=1e-6), k


def test_checkpoint_exports_with_its_scaler(tmp_path):
    ck = tmp_path / "m.pt"
    _run(ck, max_steps=3)
    out = tmp_path / "m.onnx"
    report = ex.export(str(ck), out)
    assert report["source"] == str(ck) and report["non_npu_nodes"] == []
    meta = {m.key: m.value for m in onnx.load(out).metadata_props}
    assert meta["edgevio.model"] == "seed000_csa_mcu" and "mean" in meta["edgevio.input_scaler"]


def test_imu_stream_reconstruction_and_noiseless_dead_reckoning():
    d = seed000_dataset(1, seed=3, duration_s=4.0, imu_noise=None)
    x, stamps = d["inputs"], d["timestamps"]
    stream = _imu_stream(x, stride=10)
    assert len(stream) == 50 + 10 * (len(x) - 1)
    assert np.array_equal(stream[-50:, :10], x[-1][:, :10])  # the last window is the tail (pose channels differ per window)
    poses = dead_reckoning(x, stamps, d["gt_trajectories"][0], rate_hz=200.0)
    err = np.linalg.norm(poses[:, :3] - d["targets"][:, :3], axis=1)
    assert err.max() < 0.05  # noiseless IMU: only integration error over 4 s


def test_evaluation_reports_model_and_dead_reckoning(tmp_path):
    ck = tmp_path / "m.pt"
    _run(ck, max_steps=2)
    ckpt = load_checkpoint(ck)
    from edgevio.train.checkpoint import model_from_checkpoint

    held = seed000_dataset(2, seed=11, duration_s=4.0)
    r = evaluate_pose7(model_from_checkpoint(ckpt), held, np.array(ckpt["scaler"]["mean"]),
                       np.array(ckpt["scaler"]["scale"]))
    assert len(r["sequences"]) == 2
    for who in ("model", "dead_reckoning"):
        assert np.isfinite(r[who]["ate_rmse_m"]) and np.isfinite(r[who]["are_rmse_deg"])


def test_cli_train_then_resume(tmp_path):
    out = tmp_path / "c.pt"
    args = ["train", "seed000_csa_mcu", "-o", str(out), "--num-sequences", "1", "--duration", "4",
            "--eval-sequences", "1", "--batch-size", "32", "--threads", "1", "--quiet", "--epochs", "1"]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    assert "held-out rollout" in r.output and "dead reckoning" in r.output
    r = CliRunner().invoke(cli, args[:-1] + ["2", "--resume", "--eval-sequences", "0"])
    assert r.exit_code == 0, r.output
    assert load_checkpoint(out)["epoch"] == 2


def test_cli_train_from_a_directory(tmp_path):
    d = seed000_dataset(1, seed=2, duration_s=4.0)
    from edgevio import fileio

    fileio.write_npz(tmp_path / "train.npz", {"window": d["inputs"], "pose": d["targets"]})
    r = CliRunner().invoke(cli, ["train", "seed000_csa_mcu", "--data", str(tmp_path), "-o", str(tmp_path / "m.pt"),
                                 "--max-steps", "3", "--threads", "1", "--quiet"])
    assert r.exit_code == 0, r.output
    assert "train / " in r.output and "held-out rollout" not in r.output


@pytest.mark.parametrize("args,needle", [
    (["train", "nope", "-o", "{tmp}/x.pt"], "unknown zoo model"),
    (["train", "seed001_vsvio_mcu", "-o", "{tmp}/x.pt"], "no training task"),
    (["train", "seed000_csa_mcu", "--resume", "-o", "{tmp}/x.pt"], "does not exist"),
    (["train", "seed000_csa_mcu", "--data", "{tmp}/nodir", "-o", "{tmp}/x.pt"], "neither 'synthetic' nor a directory"),
    (["train", "seed000_csa_mcu", "--data", "{tmp}/bad", "-o", "{tmp}/x.pt"], "lacks the array 'pose'"),
    (["train", "seed000_csa_mcu", "--resume", "-o", "{tmp}/garbage.pt"], "not a readable torch file"),
])
def test_cli_train_bad_input_exits_2(tmp_path, args, needle):
    (tmp_path / "bad").mkdir()
    from edgevio import fileio

    fileio.write_npz(tmp_path / "bad" / "train.npz", {"window": np.zeros((4, 50, 17), np.float32)})
    (tmp_path / "garbage.pt").write_bytes(b"junk")
    r = CliRunner().invoke(cli, [a.replace("{tmp}", str(tmp_path)) for a in args])
    assert r.exit_code == 2, r.output
    assert needle in r.output and "Traceback" not in r.output
    assert not (tmp_path / "x.pt").exists()


def test_cli_model_args_reach_the_checkpoint_and_export(tmp_path):
    ck = tmp_path / "m.pt"
    r = CliRunner().invoke(cli, ["train", "seed000_csa_mcu", "-o", str(ck), "--num-sequences", "1", "--duration", "4",
                                 "--eval-sequences", "1", "--max-steps", "2", "--threads", "1", "--quiet",
                                 "--model-arg", "ff_dim=16", "--model-arg", "mlp_dims=[16,8]"])
    assert r.exit_code == 0, r.output
    kw = load_checkpoint(ck)["kwargs"]
    assert kw["ff_dim"] == 16 and tuple(kw["mlp_dims"]) == (16, 8) and kw["residual_pose"] == "body"
    # the rotation prior's window spacing is the data contract's, recorded like the other kwargs
    assert kw["gyro_prior"] is True and kw["stride"] == 10 and kw["rate_hz"] == 200.0
    report = ex.export(str(ck), tmp_path / "m.onnx")
    assert report["max_abs_diff"] <= 1e-4


@pytest.mark.parametrize("arg,needle", [("ff_dim", "not KEY=VALUE"), ("no_such=1", "does not accept")])
def test_cli_bad_model_arg_exits_2(tmp_path, arg, needle):
    r = CliRunner().invoke(cli, ["train", "seed000_csa_mcu", "-o", str(tmp_path / "x.pt"), "--model-arg", arg,
                                 "--num-sequences", "1", "--duration", "4", "--quiet"])
    assert r.exit_code == 2 and needle in r.output


def test_rollpitch_training_lowers_the_loss_and_reports_seed003_metrics(tmp_path):
    cfg = dict(num_sequences=3, val_sequences=1, batch_size=32, threads=1, epochs=30)
    first = train("seed003_mcu", tmp_path / "a.pt", TrainConfig(**cfg, max_steps=1), progress=False)
    later = train("seed003_mcu", tmp_path / "b.pt", TrainConfig(**cfg, max_steps=80), progress=False)
    assert first["task"] == "rollpitch" and later["val_loss"] < 0.7 * first["val_loss"]
    r = CliRunner().invoke(cli, ["export", str(tmp_path / "b.pt"), "-o", str(tmp_path / "b.onnx")])
    assert r.exit_code == 0, r.output


@pytest.mark.parametrize("name", ["seed002_io", "seed004_io_lstm"])
def test_imu_odometry_models_train_and_export(tmp_path, name):
    ck = tmp_path / "io.pt"
    r = CliRunner().invoke(cli, ["train", name, "-o", str(ck), "--num-sequences", "1", "--duration", "6",
                                 "--eval-sequences", "1", "--max-steps", "3", "--batch-size", "16",
                                 "--threads", "1", "--quiet"])
    assert r.exit_code == 0, r.output
    assert load_checkpoint(ck)["task"] in ("io6", "io7")
    assert ex.export(str(ck), tmp_path / "io.onnx")["max_abs_diff"] <= 1e-4
