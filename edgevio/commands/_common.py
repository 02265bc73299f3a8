"""Options and output helpers shared by the command modules."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import click

from edgevio import fileio
from edgevio.errors import UserError


def json_option(f):
    return click.option("--json", "json_path", type=click.Path(dir_okay=False),
                        default=None, help="Also write the report as JSON to this path.")(f)


def target_option(f):
    """--target for the verbs that place and build a model on a target profile (check, compile)."""
    from edgevio.codegen import targets

    return click.option("--target", "target", default=targets.DEFAULT_TARGET, show_default=True,
                        help=f"Target profile ({', '.join(targets.available())}, or a .toml file). "
                             f"{targets.TARGET_NOTE}")(f)


def model_inputs(model: str, target: str) -> list:
    """The files check and compile read: MODEL (a QDQ file, or an integer program directory
    and every file in it) and the target's profile file."""
    from edgevio.codegen import targets

    program_files = sorted(Path(model).iterdir()) if Path(model).is_dir() else []
    return [model, targets.profile_path(target), *program_files]


def inputs_option(f):
    """--inputs for the verbs that run a build's firmware (verify, validate)."""
    return click.option("--inputs", type=click.Path(dir_okay=False), default=None,
                        help="Test inputs (.npz, calibration format) instead of the build's own vectors.")(f)


def float_option(whose: str):
    """--float for verify and validate: `whose` outputs are compared with the float model's."""
    return click.option("--float", "float_model", type=click.Path(dir_okay=False), default=None,
                        help=f"Float ONNX model the build was quantized from: also report {whose} outputs against "
                             "it (RMSE, MAE, max error, cosine, L2 relative error per output).")


def table_options(f):
    """--top N / --quiet for a command's per-layer (per-step) table; the command gets `top`:
    None for the whole table, 0 for none, N for the N rows that matter most."""
    f = click.option("--quiet", is_flag=True, help="No per-layer table: only the summary lines.")(f)
    return click.option("--top", type=click.IntRange(min=0), default=None,
                        help="Show only the N rows of the per-layer table that matter most (lowest SQNR for "
                             "quantize, longest estimated time for check).")(f)


def table_rows(top: int | None, quiet: bool) -> int | None:
    return 0 if quiet else top


def check_outputs(inputs=(), outputs=(), dirs=()) -> None:
    """The one output rule, applied before any work (one sentence and exit 2 where a run
    would lose something). Inputs are files or directories (a directory stands for every
    file in it); None entries are skipped.

    - a file output must be writable, and must not be a directory, FIFO or device, the same
      file as an input (also through a symbolic or hard link; a command passes the files it
      reads from an input directory), or the same file as another output;
    - an output directory (`dirs`, swapped into place whole) must not hold an input (also
      through links) nor the current directory, and is replaced only if it is empty or an
      edgevio build.
    """
    seen: dict = {}
    in_dirs: list[tuple[Path, str]] = []
    in_files: list[tuple[Path, str]] = []
    for path in inputs:
        if path is None or not os.path.exists(path):
            continue
        seen[_identity(path)] = f"input {path}"
        (in_dirs if os.path.isdir(path) else in_files).append((Path(path).resolve(), str(path)))
    for path in outputs:
        if path is None:
            continue
        fileio.check_writable(path)
        key = _identity(path)
        if key in seen:
            raise UserError(f"output {path} is the same file as {seen[key]}: name another file.")
        seen[key] = f"output {path}"
    for path in dirs:
        if path is None:
            continue
        fileio.check_writable(path, is_dir=True)
        real = Path(path).resolve()
        for p, name in in_files + in_dirs:
            if p == real or real in p.parents:
                raise UserError(f"input {name} is inside output directory {path}, which is replaced whole: "
                                "name another directory.")
        if os.path.isdir(path):
            ids = _tree_identities(Path(path))
            for key, label in seen.items():
                if key in ids and label.startswith("input"):
                    raise UserError(f"{label} is a file of output directory {path} (a link to it), which is "
                                    "replaced whole: name another directory.")
            fileio.check_replaceable_dir(path)


def _tree_identities(root: Path, limit: int = 20000) -> set:
    """(device, inode) of the files under root (an edgevio build has a few hundred)."""
    out = set()
    for n, p in enumerate(root.rglob("*")):
        if n >= limit:
            break
        try:
            st = p.stat()
        except OSError:
            continue
        out.add((st.st_dev, st.st_ino))
    return out


def _identity(path):
    """The file a path names: its device and inode when it exists (so a hard link or a
    symbolic link to an input is that input), else the path resolved through '..'."""
    try:
        st = os.stat(path)
        return (st.st_dev, st.st_ino)
    except OSError:
        return str(Path(path).resolve())


def data_inputs(data: str) -> list[str]:
    """The files a `--data` directory contributes as inputs (train.npz, val.npz); none for 'synthetic'."""
    return [] if data == "synthetic" else [os.path.join(data, f) for f in ("train.npz", "val.npz")]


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
