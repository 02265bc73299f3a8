"""`edgevio check MODEL --target T`: operator placement, memory fit and cost on a target."""

from __future__ import annotations

import click

from edgevio import check as checker
from edgevio.codegen import targets
from edgevio.commands._common import (check_outputs, emit_json, json_option, model_inputs, table_options, table_rows,
                                      target_option)
from edgevio.commands.compile import load_program
from edgevio.errors import CheckFailed


def check_model(model: str, target: str = "stm32n6-npu", rounding: str | None = None) -> dict:
    """Library form of the command; returns the report."""
    profile = targets.load(target)
    program = load_program(model, rounding or profile.rounding, partial=True)
    report = checker.check(program, profile)
    report["model"] = str(model)
    return report


@click.command("check")
@click.argument("model", type=click.Path())
@target_option
@click.option("--fail-on-cpu", is_flag=True, help="Exit 1 if any step falls back to the CPU (on an NPU target).")
@table_options
@json_option
def command(model, target, fail_on_cpu, top, quiet, json_path):
    """Where each step of MODEL.q.onnx (or an integer program directory) runs on TARGET, why,
    the memory it needs there and a first-order latency estimate. Exit 1 if the weights or
    the activation arena do not fit the target's regions (or, with --fail-on-cpu, if a step
    falls back to the CPU)."""
    # before any work: a --json path that cannot be written, or that names the model or the
    # profile file, fails here rather than after the check
    check_outputs(inputs=model_inputs(model, target), outputs=(json_path,))
    report = check_model(model, target)
    click.echo(checker.render(report, str(model), table_rows(top, quiet)))
    emit_json(json_path, report)
    s = report["summary"]
    if not s["fits"]:
        kind, r = next((k, r) for k, r in report["memory"]["regions"].items() if not r["fits"])
        raise CheckFailed(f"{model} does not fit {target}'s memory regions: {kind} need {r['bytes']} B"
                          f"{' + ' + str(r['reserve']) + ' B kept for code/data' if r.get('reserve') else ''} "
                          f"in {r['region']}, which holds {r['capacity']} B (see above).")
    if fail_on_cpu and s["npu_target"] and s["cpu_steps"]:
        raise CheckFailed(f"{s['cpu_steps']} of {s['steps']} steps fall back to the CPU on {target} (--fail-on-cpu).")
