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
    # two small steps from the teacher's weights: close to them, not equal
    assert not torch.equal(t["embed.weight"], s["embed.weight"])
    assert torch.allclose(t["embed.weight"], s["embed.weight"], atol=0.05)
