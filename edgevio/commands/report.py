"""`edgevio report PATH... -o REPORT.md`: one page from the commands' JSON reports."""

from __future__ import annotations

import click

from edgevio.commands._common import emit_json, json_option


@click.command("report")
@click.argument("paths", nargs=-1, required=True, type=click.Path())
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Markdown file to write.")
@json_option
def command(paths, output, json_path):
    """Render the JSON reports (each command's --json) found in PATHS (directories or files)
    as one Markdown page: model, rewrites, quantization SQNR, NPU/CPU placement and memory,
    firmware, byte-exactness runs (verify, validate) and odometry accuracy."""
    from edgevio.report import report

    r = report(list(paths), output)
    click.echo(f"report -> {output}: " + ", ".join(f"{k} x{len(v)}" for k, v in r["reports"].items()))
    emit_json(json_path, r)
