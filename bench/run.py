"""`make bench`: run every benchmark section and print its results as markdown tables.

    python -m bench.run                 # all sections
    python -m bench.run --only codegen  # some sections
    python -m bench.run --json out.json # also write the raw numbers
    python -m bench.run --only cmsis --cmsis-nn ../shared/peers/cmsis-nn  # beside CMSIS-NN

A section is a function returning a list of `Table`s (or markdown strings); add yours to
_sections().
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from typing import Any, Callable

from bench.table import Table


def _quant_section() -> list[Table | str]:
    from bench import quant_bench

    rows = quant_bench.run()
    shared = {r["model"]: r["minmax_versus_ort"] for r in rows if "minmax_versus_ort" in r}
    return [quant_bench.format_rows(rows), quant_bench.format_methods(quant_bench.run_methods(minmax=shared))]


def _sections() -> dict[str, Callable[[], list[Table | str]]]:
    """Section name -> function returning Tables (or preformatted markdown strings)."""
    # bench.m55_kernels (one-layer S1-S4 and seed000_csa by op, `python -m bench.m55_kernels`)
    # is not a section: the cmsis section compiles and counts the same models
    from bench import attention_bench, cmsis_bench, codegen_bench

    return {"attention": attention_bench.run, "cmsis": cmsis_bench.run, "codegen": codegen_bench.run,
            "quant": _quant_section}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.run")
    sections = _sections()
    ap.add_argument("--only", nargs="*", choices=sorted(sections), default=None)
    ap.add_argument("--json", default=None, help="write the raw tables as JSON")
    ap.add_argument("--cmsis-nn", default=None, metavar="DIR",
                    help="a CMSIS-NN checkout: the cmsis section times its kernels beside edgevio's "
                         "(default: $EDGEVIO_CMSIS_NN; without either, edgevio's figures alone)")
    args = ap.parse_args(argv)
    if args.cmsis_nn:
        from bench import cmsis_nn

        os.environ[cmsis_nn.ENV] = args.cmsis_nn
    out: dict[str, Any] = {"machine": platform.platform(), "python": platform.python_version(), "sections": {}}
    print(f"edgevio benchmarks on {out['machine']} (python {out['python']})\n")
    for name in args.only or sorted(sections):
        tables = sections[name]()
        out["sections"][name] = [t.__dict__ if isinstance(t, Table) else t for t in tables]
        for t in tables:
            print(t.markdown() if isinstance(t, Table) else t)
            print()
    if args.json:
        from edgevio import fileio

        fileio.write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
