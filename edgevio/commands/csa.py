"""`edgevio csa MODEL.pt --data ... -o CSA.pt`: swap softmax attention for convolutional
self-attention, distill, and compare before and after."""

from __future__ import annotations


import tempfile
from pathlib import Path

import click

from edgevio.commands._common import check_outputs, data_inputs, emit_json, json_option


@click.command("csa")
@click.argument("model", type=click.Path(dir_okay=False))
@click.option("--data", default="synthetic", show_default=True,
              help="'synthetic' or a directory with train.npz [val.npz], as edgevio train takes.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Checkpoint (.pt) to write.")
@click.option("--epochs", default=8, show_default=True, type=click.IntRange(min=1),
              help="Epochs of blockwise distillation: the CSA blocks alone learn the original attention's outputs.")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--lr", default=3e-3, show_default=True, type=click.FloatRange(min=0, min_open=True),
              help="Peak learning rate of the blockwise distillation (cosine decay to 0).")
@click.option("--finetune-epochs", default=0, show_default=True, type=click.IntRange(min=0),
              help="Then epochs of training the whole model on the task loss plus the block-output match.")
@click.option("--finetune-lr", default=1e-4, show_default=True, type=click.FloatRange(min=0, min_open=True),
              help="Peak learning rate of the fine-tune phase.")
@click.option("--feature-weight", default=1.0, show_default=True, type=click.FloatRange(min=0),
              help="Weight of the block-output match in the fine-tune phase.")
@click.option("--threads", default=2, show_default=True, type=click.IntRange(min=1), help="torch CPU threads.")
@click.option("--max-steps", default=None, type=click.IntRange(min=1), help="Stop after this many steps (both phases).")
@json_option
def command(model, data, output, epochs, seed, lr, finetune_epochs, finetune_lr, feature_weight, threads, max_steps,
            json_path):
    """Replace each softmax attention block of the trained MODEL.pt (seed000 models with
    attention 'softmax') by seed 000's convolutional self-attention (depthwise conv, 1x1
    convs, Mul, Sigmoid: NPU ops), distill each new block from the original's attention on
    the training data with every copied weight frozen (optionally fine-tune the whole model), and report
    held-out ATE / ARE, parameters, MACs, check's NPU share and latency estimate on
    stm32n6-npu, before and after."""
    from edgevio.train.distill import csa_report, distill

    # the training data directory's files are read too: -o and --json must not replace them
    check_outputs(inputs=[model, *data_inputs(data)], outputs=[output, json_path])
    report = distill(model, output, data, epochs, seed, lr, threads, max_steps, finetune_epochs, finetune_lr,
                     feature_weight)
    click.echo(f"distilled {report['student_model']} from {report['teacher_model']}: {report['steps']} steps "
               f"in {report['seconds']} s -> {output}")
    block = [h for h in report["history"] if h["phase"] == "block"]
    if block:
        click.echo(f"attention output match (last block epoch, training windows): relative MSE {block[-1]['train_loss']:.4f}")
    with tempfile.TemporaryDirectory() as tmp:
        report["comparison"] = cmp = csa_report(model, output, Path(tmp))
    click.echo(f"{'':8s} {'model':22s} {'ATE m':>7s} {'ARE deg':>8s} {'params':>8s} {'MACs':>10s} {'NPU MACs':>9s} "
               f"{'NPU steps':>10s} {'est. us':>8s}")
    for role in ("before", "after"):
        r = cmp[role]
        click.echo(f"{role:8s} {r['model']:22s} {r['ate_rmse_m']:7.3f} {r['are_rmse_deg']:8.2f} {r['params']:8,} "
                   f"{r['macs']:10,} {r['npu_mac_share']:9.1%} {r['npu_steps']:>4}/{r['steps']:<5} {r['estimated_us']:8.1f}")
    click.echo(f"held-out ATE {cmp['ate_change']:+.1%} against the original (IMU dead reckoning: "
               f"{cmp['before']['dead_reckoning_ate_m']:.3f} m)")
    emit_json(json_path, report)
