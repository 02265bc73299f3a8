"""`edgevio csa`: the softmax attention of a trained seed000 model swapped for CSA and
distilled; the checkpoint is the registered CSA twin's, and the command compares both."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("torch")


def _teacher(tmp_path, name="seed000_softmax_mcu"):
    from edgevio.train.loop import TrainConfig, train

    path = tmp_path / "teacher.pt"
    train(name, path, TrainConfig(epochs=1, max_steps=2, num_sequences=1, val_sequences=1, duration_s=4.0, threads=1),
          progress=False)
    return path


def test_student_is_the_registered_csa_twin_and_other_models_are_refused(tmp_path):
    from edgevio.errors import UserError
    from edgevio.train.checkpoint import load_checkpoint
    from edgevio.train.distill import student_spec

    path = _teacher(tmp_path)
    name, kwargs = student_spec(load_checkpoint(path), path)
    assert name == "seed000_csa_mcu" and kwargs["attention"] == "csa"
    other = tmp_path / "other"
    other.mkdir()
    csa = _teacher(other, "seed000_csa_mcu")
    with pytest.raises(UserError, match="no softmax attention block"):
        student_spec(load_checkpoint(csa), csa)


def test_block_distillation_trains_only_the_new_blocks_and_fits_the_teacher_attention(tmp_path):
    import torch

    from edgevio.train.checkpoint import load_checkpoint
    from edgevio.train.distill import distill

    teacher = _teacher(tmp_path)
    out = tmp_path / "csa.pt"
    report = distill(teacher, out, epochs=15, threads=1)  # one 4 s sequence: one batch per epoch
    losses = [h["train_loss"] for h in report["history"]]
    assert [h["phase"] for h in report["history"]] == ["block"] * 15
    assert losses[-1] < 0.5 * losses[0]  # relative MSE of the attention output falls
    t, s = load_checkpoint(teacher)["state_dict"], load_checkpoint(out)["state_dict"]
    # every copied tensor (weights and BatchNorm statistics) is still the teacher's
    for k, v in t.items():
        if ".attention." not in k:
            assert torch.equal(v, s[k]), k


def test_finetune_phase_trains_the_whole_model(tmp_path):
    import torch

    from edgevio.train.checkpoint import load_checkpoint
    from edgevio.train.distill import distill

    teacher = _teacher(tmp_path)
    out = tmp_path / "csa.pt"
    report = distill(teacher, out, epochs=1, finetune_epochs=2, threads=1)
    assert [h["phase"] for h in report["history"]] == ["block", "finetune", "finetune"] and report["steps"] == 3
    t, s = load_checkpoint(teacher)["state_dict"], load_checkpoint(out)["state_dict"]
    assert not torch.equal(t["embed.weight"], s["embed.weight"])
    assert torch.allclose(t["embed.weight"], s["embed.weight"], atol=0.01)  # lr 1e-4: small steps


@pytest.mark.slow
def test_csa_command_distills_and_compares(tmp_path):
    import torch

    from edgevio.train.checkpoint import load_checkpoint
    from helpers import run_cli

    teacher = _teacher(tmp_path)
    out = tmp_path / "csa.pt"
    code, text = run_cli("csa", teacher, "-o", out, "--max-steps", "2", "--threads", "1", "--json", tmp_path / "r.json")
    assert code == 0, text
    report = json.loads((tmp_path / "r.json").read_text())
    cmp = report["comparison"]
    assert cmp["before"]["model"] == "seed000_softmax_mcu" and cmp["after"]["model"] == "seed000_csa_mcu"
    # every MAC on the NPU but the int16 output head's (quantize --output-bits 16: the CPU's)
    assert cmp["after"]["npu_mac_share"] > 0.999 and cmp["after"]["unlowered_steps"] == 0
    t, s = load_checkpoint(teacher)["state_dict"], load_checkpoint(out)["state_dict"]
    assert "blocks.0.attention.score.weight" in s and "blocks.0.attention.key.weight" in t  # CSA replaced softmax
    assert torch.equal(t["embed.weight"], s["embed.weight"])  # copied and frozen by default
    assert "attention output match" in text
