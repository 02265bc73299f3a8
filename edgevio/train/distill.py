"""The convolutional self-attention swap (`edgevio csa`): a trained model's softmax attention
blocks replaced by seed 000's CSA block (depthwise conv, 1x1 convs, Mul, Sigmoid: all NPU
ops), then distilled from the original on its training data.

The student is the teacher with every weight but the attention's copied. Distillation is
blockwise: each CSA block learns to map the teacher's attention input to the teacher's
attention output on the training windows (relative MSE), while every copied weight stays
frozen, so the student is the teacher with one sub-function approximated. Training the
whole network on the task loss instead (the first version of this command) pulled the
copied weights off the teacher's minimum: on a tuning stream of 21 synthetic sequences
(neither training nor held-out data) its one-step position error was 10% above the
teacher's, where the frozen student's is 0.4% below it. An optional fine-tune phase
(finetune_epochs) then trains everything on the task loss plus the feature match.
The checkpoint is an ordinary `edgevio train` checkpoint of the zoo entry with the CSA
architecture, so export, evaluate and train --resume read it.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from edgevio.errors import UserError
from edgevio.train.checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint
from edgevio.train.loop import TrainConfig, _epoch_order


def student_spec(ckpt: dict[str, Any], path) -> tuple[str, dict[str, Any]]:
    """The zoo name and kwargs of the CSA twin of the checkpoint's model."""
    from edgevio import zoo

    kwargs = dict(ckpt["kwargs"])
    if kwargs.get("attention") != "softmax":
        raise UserError(f"{path} holds {ckpt['model']}, which has no softmax attention block to swap "
                        "(the swap takes seed000 models with attention 'softmax', e.g. seed000_softmax_mcu).")
    kwargs["attention"] = "csa"
    import json

    def same(a, b) -> bool:  # tuples and lists alike
        return json.dumps(a, sort_keys=True, default=str) == json.dumps(b, sort_keys=True, default=str)

    builder = zoo.entry(ckpt["model"]).builder
    for name in zoo.names():  # the registered twin, when there is one (seed000_csa_mcu)
        e = zoo.entry(name)
        if e.builder is builder and same({**e.kwargs, "attention": e.kwargs.get("attention", "csa")}, kwargs):
            return name, kwargs
    return ckpt["model"], kwargs


def _attention_modules(model) -> list:
    return [b.attention for b in model.blocks]


def _relative_mse(student_out: list, teacher_out: list):
    """Sum over blocks of MSE(student, teacher) / mean(teacher^2): scale-free, 1 = predicting zero."""
    import torch

    return sum(torch.mean((s - t) ** 2) / (torch.mean(t ** 2) + 1e-12) for s, t in zip(student_out, teacher_out))


def distill(teacher_path: str | Path, output: str | Path, data: str = "synthetic", epochs: int = 8, seed: int = 0,
            lr: float = 3e-3, threads: int = 2, max_steps: int | None = None, finetune_epochs: int = 0,
            finetune_lr: float = 1e-4, feature_weight: float = 1.0) -> dict:
    """Swap, distill, checkpoint to `output`; returns what was trained (see csa_report for scores).

    Phase "block" (epochs, peak lr): the CSA blocks alone, each on the teacher's attention
    input -> output pairs of the batch; nothing else changes. Phase "finetune"
    (finetune_epochs, finetune_lr): everything in train mode on eq. 5 + feature_weight *
    the feature match. Both phases use cosine decay to 0 and the previous-pose noise of
    training; max_steps caps the two together.
    """
    import torch

    from edgevio import zoo
    from edgevio.data.windows import StandardScaler
    from edgevio.train.tasks import TASKS

    ckpt = load_checkpoint(teacher_path)
    teacher = model_from_checkpoint(ckpt, teacher_path).eval()
    name, kwargs = student_spec(ckpt, teacher_path)
    task = TASKS[zoo.entry(name).task]
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    student = zoo.get(name, init_seed=seed, **kwargs)
    own = student.state_dict()
    copied = {k: v for k, v in teacher.state_dict().items() if k in own and own[k].shape == v.shape
              and ".attention." not in k}
    student.load_state_dict({**own, **copied})
    saved = ckpt.get("config", {})
    config = TrainConfig(**{k: v for k, v in saved.items() if k in TrainConfig.__dataclass_fields__})
    config.data, config.epochs, config.seed, config.lr, config.max_steps = data, epochs, seed, lr, max_steps
    loaded = task.load(data, student, config)
    scaler = StandardScaler(np.asarray(ckpt["scaler"]["mean"]), np.asarray(ckpt["scaler"]["scale"]))
    if hasattr(student, "set_input_scaler"):
        student.set_input_scaler(scaler.mean, scaler.scale)
    mean, scale = (torch.tensor(v, dtype=torch.float32) for v in (scaler.mean, scaler.scale))

    # The teacher's attention inputs and outputs; in the fine-tune phase, the student's outputs.
    seen: dict[str, list] = {"t_in": [], "t_out": [], "s_out": []}

    def record(who):
        def hook(_m, inputs, out):
            if who == "t":
                seen["t_in"].append(inputs[0])
            seen[f"{who}_out"].append(out)
        return hook

    hooks = [m.register_forward_hook(record("t")) for m in _attention_modules(teacher)]
    blocks = _attention_modules(student)
    train_x, train_y = torch.from_numpy(loaded.train_x), torch.from_numpy(loaded.train_y)
    n = len(train_x)
    per_epoch = math.ceil(n / config.batch_size)
    budget = max_steps if max_steps is not None else (epochs + finetune_epochs) * per_epoch
    step, t0, history = 0, time.time(), []

    def run_phase(phase: str, n_epochs: int, opt, peak_lr: float) -> None:
        nonlocal step
        planned = min(n_epochs * per_epoch, max(0, budget - step))
        first = step
        for _ in range(n_epochs if planned else 0):
            order = _epoch_order(seed, len(history), n)
            losses = []
            for b in range(per_epoch):
                k = step - first
                if k >= planned:
                    break
                for group in opt.param_groups:  # cosine to 0 over the phase, as train's default
                    group["lr"] = peak_lr * 0.5 * (1.0 + math.cos(math.pi * k / planned))
                idx = order[b * config.batch_size:(b + 1) * config.batch_size]
                g = torch.Generator().manual_seed(seed * 1_000_003 + step)
                x = task.prepare(train_x[idx], config, g, mean, scale)
                for v in seen.values():
                    v.clear()
                with torch.no_grad():
                    teacher.forward_raw(x)
                if phase == "block":
                    loss = _relative_mse([blk(i) for blk, i in zip(blocks, seen["t_in"])], seen["t_out"])
                else:
                    loss, _ = task.loss(student, x, train_y[idx], config)
                    loss = loss + feature_weight * _relative_mse(seen["s_out"], seen["t_out"])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                losses.append(float(loss.detach()))
                step += 1
            history.append({"phase": phase, "epoch": len(history), "step": step,
                            "train_loss": float(np.mean(losses))})
            if step - first >= planned:
                break

    new_params = [p for blk in blocks for p in blk.parameters()]
    opt = torch.optim.Adam(new_params, lr=lr)
    try:
        for p in student.parameters():  # phase "block": the copied weights stay the teacher's
            p.requires_grad_(False)
        for p in new_params:
            p.requires_grad_(True)
        student.eval()
        run_phase("block", epochs, opt, lr)
        for p in student.parameters():
            p.requires_grad_(True)
        if finetune_epochs and step < budget:
            hooks += [m.register_forward_hook(record("s")) for m in blocks]
            student.train()
            opt = torch.optim.Adam(student.parameters(), lr=finetune_lr, weight_decay=config.weight_decay)
            run_phase("finetune", finetune_epochs, opt, finetune_lr)
    finally:
        for h in hooks:
            h.remove()
    student.eval()
    save_checkpoint(output, {
        "model": name, "kwargs": kwargs, "state_dict": student.state_dict(), "optimizer": opt.state_dict(),
        "torch_rng": torch.get_rng_state(), "scaler": ckpt["scaler"], "config": asdict(config),
        "data": loaded.description, "task": task.name, "epoch": len(history), "batch": 0, "step": step,
        "history": history, "distilled_from": str(teacher_path)})
    return {"teacher": str(teacher_path), "teacher_model": ckpt["model"], "student_model": name, "output": str(output),
            "steps": step, "seconds": round(time.time() - t0, 1), "history": history, "data": loaded.description,
            "config": asdict(config)}


def deployment(ckpt_path: str | Path, work: Path, calib: np.ndarray) -> dict[str, Any]:
    """export -> rewrite -> quantize -> check on stm32n6-npu: MACs, NPU share, latency estimate."""
    from edgevio import fileio
    from edgevio.commands.check import check_model
    from edgevio.export import export
    from edgevio.graph.rewrite import rewrite_file
    from edgevio.quant.quantize import quantize

    stem = work / Path(ckpt_path).stem
    f, rw, q, cal = (stem.with_suffix(s) for s in (".onnx", ".rw.onnx", ".q.onnx", ".cal.npz"))
    export(ckpt_path, f)
    rewrite_file(f, rw)  # the softmax model's attention MatMuls need it; the CSA model passes through
    fileio.write_npz(cal, {"window": calib})
    quantize(rw, cal, q, sqnr=False, output_bits=8)  # the all-int8 deployment: its NPU share compares the attention forms
    s = check_model(str(q), "stm32n6-npu")["summary"]
    return {k: s[k] for k in ("macs", "npu_mac_share", "npu_steps", "steps", "estimated_us", "unlowered_steps")}


def csa_report(teacher_path: str | Path, student_path: str | Path, work: Path, n_calib: int = 256) -> dict[str, Any]:
    """Held-out ATE / ARE (the rollout train reports), parameters and check's figures of both."""
    import torch

    from edgevio.train.evaluate import evaluate_pose7
    from edgevio.train.heldout import synthetic_heldout
    from edgevio.zoo import model_stats

    out: dict[str, Any] = {}
    for role, path in (("before", teacher_path), ("after", student_path)):
        ckpt = load_checkpoint(path)
        net = model_from_checkpoint(ckpt, path).eval()
        cfg = ckpt.get("config", {})
        mean, scale = np.asarray(ckpt["scaler"]["mean"]), np.asarray(ckpt["scaler"]["scale"])
        held = synthetic_heldout(cfg.get("val_sequences", 7), cfg.get("seed", 0), net.seq_len, cfg.get("duration_s", 20.0))
        with torch.no_grad():
            ev = evaluate_pose7(net, held, mean, scale)
        calib = ((held["inputs"][:n_calib] - mean) / scale).astype(np.float32)
        out[role] = {"model": ckpt["model"], "checkpoint": str(path), "ate_rmse_m": ev["model"]["ate_rmse_m"],
                     "are_rmse_deg": ev["model"]["are_rmse_deg"], "dead_reckoning_ate_m": ev["dead_reckoning"]["ate_rmse_m"],
                     "params": model_stats(net)["params"], **deployment(path, work, calib)}
    b, a = out["before"]["ate_rmse_m"], out["after"]["ate_rmse_m"]
    out["ate_change"] = (a - b) / b if b else float("inf")
    return out
