"""Options and output helpers shared by the command modules."""

from __future__ import annotations

from typing import Any

import click

from edgevio import fileio


def json_option(f):
    return click.option("--json", "json_path", type=click.Path(dir_okay=False),
                        default=None, help="Also write the report as JSON to this path.")(f)


def emit_json(json_path: str | None, report: dict[str, Any]) -> None:
    if json_path:
        fileio.write_json(json_path, report)


def timing_line(timing: dict[str, Any], where: str) -> str | None:
    """The per-inference time a firmware run reports: QEMU instructions, or seconds on `where`."""
    if "instructions_per_inference" in timing:
        return f"~{timing['instructions_per_inference']:.0f} instructions per inference (QEMU icount)"
    if "seconds_per_inference" in timing:
        return f"{timing['seconds_per_inference'] * 1e6:.1f} us per inference on {where}"
    return None
