"""`edgevio verify BUILD/`: run the firmware on test vectors, compare every byte with the reference."""

from __future__ import annotations

import click

from edgevio.accuracy import summary_lines
from edgevio.commands._common import check_outputs, emit_json, float_option, inputs_option, json_option, timing_line
from edgevio.errors import CheckFailed
from edgevio.verify import SIMS, build_files, verify_build


def _mismatch_sentence(w: dict) -> str:
    head = f"step {w['step']} {w['op']} {w['name']!r}" + (f" (ONNX {w['source']})" if w.get("source") else "")
    if "flat_index" not in w:
        return f"first differing step: {head}, tensor {w['tensor']!r} (firmware output missing or of wrong size)"
    return (f"first differing step: {head}, tensor {w['tensor']!r} at index {tuple(w['index'])} of vector "
            f"{w['vector']}: firmware {w['firmware']}, reference {w['reference']} "
            f"({w['differing']} of {w['elements']} {w['dtype']} values differ)")


@click.command("verify")
@click.argument("build_dir", type=click.Path(exists=True, file_okay=False))
@inputs_option
@click.option("--sim", type=click.Choice(SIMS), default="host", show_default=True,
              help="host: gcc binary; qemu: Cortex-M55 ELF in QEMU mps3-an547.")
@click.option("--sanitize", is_flag=True, help="Host only: run the ASan/UBSan build.")
@click.option("--profile", is_flag=True, help="Also time every step (QEMU: instructions per inference).")
@click.option("--placement/--no-placement", default=True, show_default=True,
              help="Print the arena placement of every tensor.")
@float_option("the firmware's")
@json_option
def command(build_dir, inputs, sim, sanitize, profile, placement, float_model, json_path):
    """Run BUILD_DIR's firmware and compare every output byte with the reference interpreter."""
    check_outputs(inputs=(inputs, float_model) + build_files(build_dir), outputs=(json_path,))
    r = verify_build(build_dir, inputs, sim, sanitize, profile, float_model)
    mem = r["memory"]
    click.echo(f"verify {build_dir} --sim {sim}: {r['vectors']} vectors, {r['bytes_compared']} bytes compared, "
               f"{r['bytes_differing']} bytes differing")
    line = timing_line(r["timing"], "the host")
    if line:
        click.echo(line)
    click.echo(f"memory: weights {mem['weights_bytes']} B, arena {mem['arena_bytes']} B, liveness lower bound "
               f"{mem['liveness_lower_bound']} B (x{mem['arena_over_bound']}), I/O {sum(mem['io_bytes'].values())} B")
    if r["profile"]:
        key = "instructions" if sim == "qemu" else "seconds"
        total = sum(p[key] for p in r["profile"]) or 1.0
        click.echo(f"per step ({'instructions' if sim == 'qemu' else 'us'} per inference):")
        for p in r["profile"]:
            v = p[key] if sim == "qemu" else p[key] * 1e6
            click.echo(f"  {p['step']:>4} {p['op']:<10} {v:>12.0f} {100 * p[key] / total:5.1f}%  {p['name']}")
    if placement:
        for p in mem["placement"]:
            reuse = f" reuses {p['reuses']}" if p["reuses"] else ""
            click.echo(f"  {p['offset']:>8} +{p['bytes']:<7} steps {p['first_step']}..{p['last_step']}  {p['tensor']}{reuse}")
    if r["float"]:
        for line in summary_lines(r["float"]):
            click.echo(line)
    emit_json(json_path, r)
    if not r["ok"]:
        where = r["first_mismatch"]
        raise CheckFailed(f"{r['bytes_differing']} of {r['bytes_compared']} output bytes differ"
                          + (f"; {_mismatch_sentence(where)}." if where else "."))
