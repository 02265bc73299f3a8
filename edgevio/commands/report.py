"""`edgevio report PATH... -o REPORT.html|REPORT.md`: one page from the commands' JSON reports."""

from __future__ import annotations

import click

from edgevio.commands._common import emit_json, json_option


@click.command("report")
@click.argument("paths", nargs=-1, required=True, type=click.Path())
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="Page to write: .html (self-contained, with figures) or .md (Markdown).")
@click.option("--tolerance", default=0.25, show_default=True, type=float,
              help="Accuracy verdict: int8 passes when its ATE and ARE are at most (1 + this) times float's "
                   "(the evaluate reports labelled float and int8).")
@json_option
def command(paths, output, tolerance, json_path):
    """Render the JSON reports (each command's --json) found in PATHS (directories or files)
    as one page: model, rewrites, quantization SQNR, NPU/CPU placement and memory,
    firmware, byte-exactness runs (verify, validate), the firmware against the float model,
    odometry accuracy, and two verdicts: firmware bytes, and int8 accuracy against float."""
    from edgevio.report import report

    # report checks -o and --json against its inputs before any work (`report build -o
    # build/build.json`, `report r.json -o r.json` would lose the input)
    r = report(list(paths), output, json_path, tolerance)
    click.echo(f"report -> {output}: " + ", ".join(f"{k} x{len(v)}" for k, v in r["reports"].items()))
    for what, v in r["verdict"].items():
        click.echo(f"{what}: {'not judged' if v['ok'] is None else 'PASS' if v['ok'] else 'FAIL'}: {v['sentence']}")
    emit_json(json_path, r)
