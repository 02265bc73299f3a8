"""The training loop: epochs of shuffled mini-batches, periodic atomic checkpoints, resume.

Everything random is derived from the run seed: model init (zoo init_seed), the batch order
of epoch e (a generator seeded with (seed, e)), the previous-pose noise of each batch and,
through the saved torch RNG state, dropout. A resumed run therefore continues the same
sequence of batches from the checkpoint's (epoch, batch) position.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from edgevio.errors import UserError
from edgevio.train.checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint


@dataclass
class TrainConfig:
    data: str = "synthetic"
    epochs: int = 20
    seed: int = 0
    batch_size: int = 128          # seed 000 Table V
    lr: float = 1e-3               # initial; Table V tested 5e-4 / 1e-3 / 5e-3 (Adam)
    schedule: str = "cosine"       # "cosine" decay to 0 over the planned epochs, or "constant"
    weight_decay: float = 1e-5     # Table V
    optimizer: str = "adam"        # Table V: Adam (best), AdamW, SGD (momentum 0.9); Lion is not in torch
    l2_reg: float = 0.0            # Table V l2_reg: l2_reg * sum of squared weights added to the loss (Keras style)
    alpha: float = 3.0             # eq. 5 weights, from Table V's tested ranges: position MSE in
    beta: float = 1.0              # m^2 is tiny next to the angle in rad, so alpha at its maximum
    noise_pos_m: float = 0.05      # previous-pose noise (Table V tested 0.01 / 0.05 / 0.1 m)
    noise_angle_deg: float = 2.0   # and 0.5 / 2 / 4 / 6 deg
    num_sequences: int = 28        # synthetic training sequences (20 s each, 4 of each shape)
    val_sequences: int = 7
    duration_s: float = 20.0       # length of each synthetic sequence
    checkpoint_every: int = 200    # steps
    max_steps: int | None = None   # stop early (smoke runs, tests)
    threads: int = 2
    extra: dict[str, Any] = field(default_factory=dict)


def _epoch_order(seed: int, epoch: int, n: int):
    import torch

    g = torch.Generator().manual_seed(int(np.random.default_rng([seed, epoch]).integers(2**62)))
    return torch.randperm(n, generator=g)


MAX_PARAMS = 100_000_000  # the zoo's models have at most a few million; a typo must not ask for terabytes


def _check_model_size(model_name: str, kwargs: dict[str, Any]) -> None:
    """Build the model on PyTorch's meta device (no memory) and refuse one past MAX_PARAMS,
    before --model-arg overrides allocate it for real."""
    import torch

    from edgevio import zoo

    try:
        with torch.device("meta"):
            probe = zoo.get(model_name, init_seed=0, **kwargs)
        n = sum(p.numel() for p in probe.parameters())
    except UserError:
        raise
    except Exception:  # a model the meta device cannot build: the real build reports its own errors
        return
    if n > MAX_PARAMS:
        raise UserError(f"{model_name} with these --model-arg values has {n} parameters (at most {MAX_PARAMS}); "
                        "check the sizes given.")


OPTIMIZERS = ("adam", "adamw", "sgd")


def make_optimizer(name: str, params, lr: float, weight_decay: float):
    import torch

    if name == "adam":
        return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)
    if name == "adamw":
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)
    if name == "sgd":
        return torch.optim.SGD(params, lr=lr, momentum=0.9, weight_decay=weight_decay)
    raise UserError(f"optimizer {name!r} is not one of {', '.join(OPTIMIZERS)}.")


def _l2_penalty(model):
    """Sum of squared weights of the Conv/Linear layers (not biases, norms or encodings)."""
    return sum((p * p).sum() for name, p in model.named_parameters() if name.endswith("weight") and p.dim() > 1)


def train(model_name: str, output: str | Path, config: TrainConfig, resume: bool = False,
          progress: bool = True, model_kwargs: dict[str, Any] | None = None,
          on_epoch: Callable[[dict[str, Any]], bool | None] | None = None,
          on_step: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Train zoo model `model_name` on its task (edgevio.train.tasks); checkpoints to `output`.

    model_kwargs override the zoo entry's constructor arguments; the checkpoint records the
    merged set, so export rebuilds the same architecture. on_epoch, if given, is called
    with each epoch's history entry after its checkpoint: a true return stops training
    there (a time budget); an exception it raises (a pruned search trial) propagates.
    on_step, if given, is called with the progress ({"epoch", "batch", "step"}) after each
    optimizer step; an exception it raises (a search's deadline) stops training there.
    """
    import torch

    from edgevio import zoo
    from edgevio.data.windows import StandardScaler
    from edgevio.train.tasks import TASKS

    output = Path(output)
    e = zoo.entry(model_name)
    if e.task not in TASKS:
        trainable = ", ".join(n for n in zoo.names() if zoo.entry(n).task in TASKS)
        raise UserError(f"{model_name} has no training task in edgevio train (trainable: {trainable}).")
    task = TASKS[e.task]
    torch.set_num_threads(config.threads)
    state: dict[str, Any] = {"epoch": 0, "batch": 0, "step": 0, "history": []}
    ckpt = None
    if resume:
        if not output.is_file():
            raise UserError(f"--resume given but checkpoint {output} does not exist.")
        ckpt = load_checkpoint(output)
        if ckpt["model"] != model_name:
            raise UserError(f"checkpoint {output} holds {ckpt['model']}, not {model_name}.")
        known = {f for f in TrainConfig.__dataclass_fields__}
        saved = TrainConfig(**{k: v for k, v in dict(ckpt.get("config", {})).items() if k in known})
        # Data and optimisation settings come from the checkpoint; only the horizon moves.
        saved.epochs, saved.max_steps, saved.threads = config.epochs, config.max_steps, config.threads
        config = saved
        state = {k: ckpt[k] for k in ("epoch", "batch", "step", "history")}
        model = model_from_checkpoint(ckpt, output)
        kwargs = dict(ckpt["kwargs"])
    else:
        kwargs = {**e.kwargs, **(model_kwargs or {})}
        if model_kwargs:
            _check_model_size(model_name, kwargs)
        try:
            model = zoo.get(model_name, init_seed=config.seed, **kwargs)
        except (TypeError, ValueError, RuntimeError) as exc:  # the constructor refuses a --model-arg value
            if not model_kwargs:
                raise
            raise UserError(f"{model_name} cannot be built with --model-arg {model_kwargs}: "
                            f"{' '.join(str(exc).split())[:200]}.") from None
    data = task.load(config.data, model, config)
    if ckpt is not None:
        scaler = StandardScaler(np.asarray(ckpt["scaler"]["mean"]), np.asarray(ckpt["scaler"]["scale"]))
    else:
        scaler = task.fit_scaler(data.train_x)
    if hasattr(model, "set_input_scaler"):
        model.set_input_scaler(scaler.mean, scaler.scale)
    mean = torch.tensor(scaler.mean, dtype=torch.float32)
    scale = torch.tensor(scaler.scale, dtype=torch.float32)
    opt = make_optimizer(config.optimizer, model.parameters(), config.lr, config.weight_decay)
    if ckpt is not None:
        opt.load_state_dict(ckpt["optimizer"])
        torch.set_rng_state(ckpt["torch_rng"])
    else:
        torch.manual_seed(config.seed)

    train_x, train_y = torch.from_numpy(data.train_x), torch.from_numpy(data.train_y)
    val_x = task.scale(torch.from_numpy(data.val_x), mean, scale)
    val_y = torch.from_numpy(data.val_y)
    n = len(train_x)
    per_epoch = math.ceil(n / config.batch_size)
    total = config.epochs * per_epoch
    if config.max_steps is not None:
        total = min(total, config.max_steps)

    def save() -> None:
        save_checkpoint(output, {
            "model": model_name, "kwargs": kwargs, "state_dict": model.state_dict(),
            "optimizer": opt.state_dict(), "torch_rng": torch.get_rng_state(),
            "scaler": {"mean": [float(v) for v in scaler.mean], "scale": [float(v) for v in scaler.scale]},
            "config": asdict(config), "data": data.description, "task": task.name, **state})

    def val_loss() -> tuple[float, dict]:
        model.eval()
        with torch.no_grad():
            loss, parts = task.loss(model, val_x, val_y, config)
        model.train()
        return float(loss), parts

    from tqdm import tqdm

    bar = tqdm(total=total, initial=min(state["step"], total), disable=not progress, unit="step",
               desc=f"train {model_name}", dynamic_ncols=True)
    t0 = time.time()
    model.train()
    last_loss = float("nan")
    while state["step"] < total and state["epoch"] < config.epochs:
        order = _epoch_order(config.seed, state["epoch"], n)
        epoch_losses = []
        while state["batch"] < per_epoch and state["step"] < total:
            idx = order[state["batch"] * config.batch_size:(state["batch"] + 1) * config.batch_size]
            if config.schedule == "cosine":
                # A function of the step alone, so a resumed run needs no scheduler state.
                planned = config.epochs * per_epoch
                for group in opt.param_groups:
                    group["lr"] = config.lr * 0.5 * (1.0 + math.cos(math.pi * min(state["step"], planned) / planned))
            g = torch.Generator().manual_seed(config.seed * 1_000_003 + state["step"])
            x = task.prepare(train_x[idx], config, g, mean, scale)
            loss, _ = task.loss(model, x, train_y[idx], config)
            if config.l2_reg:
                loss = loss + config.l2_reg * _l2_penalty(model)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            last_loss = float(loss.detach())
            epoch_losses.append(last_loss)
            state["batch"] += 1
            state["step"] += 1
            bar.update(1)
            bar.set_postfix(epoch=state["epoch"], loss=f"{last_loss:.4f}")
            if state["step"] % config.checkpoint_every == 0:
                save()
            if on_step is not None:
                on_step({k: state[k] for k in ("epoch", "batch", "step")})
        if state["batch"] >= per_epoch:
            vl, parts = val_loss()
            state["history"].append({"epoch": state["epoch"], "step": state["step"],
                                     "train_loss": float(np.mean(epoch_losses)) if epoch_losses else None,
                                     "val_loss": vl, "val_parts": parts})
            state["epoch"] += 1
            state["batch"] = 0
            save()
            if on_epoch is not None and on_epoch(state["history"][-1]):
                break
    bar.close()
    save()
    vl, parts = val_loss()
    return {"model": model_name, "output": str(output), "data": data.description, "steps": state["step"],
            "epochs_done": state["epoch"], "seconds": round(time.time() - t0, 1), "last_batch_loss": last_loss,
            "task": task.name, "val_loss": vl, "val_parts": parts, "history": state["history"], "config": asdict(config)}
