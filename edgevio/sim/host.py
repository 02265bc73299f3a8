"""Run a host-built firmware binary, bounded."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from edgevio.sim import process


def run(binary: str | Path, args: Sequence[str] = (), timeout: float = 120.0,
        cwd: str | Path | None = None) -> process.Result:
    return process.run([str(Path(binary).resolve())] + list(args), timeout, cwd=cwd)
