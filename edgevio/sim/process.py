"""Run one child process with a hard time bound, killing it (and only it) by PID on expiry."""

from __future__ import annotations

import os
import signal
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence


@dataclass
class Result:
    argv: list[str]
    returncode: int
    stdout: bytes
    stderr: bytes
    timed_out: bool = False


def run(argv: Sequence[str | os.PathLike], timeout: float, cwd: str | Path | None = None,
        stdin: bytes | None = None) -> Result:
    """Run argv; on timeout kill its process group (started here, so only our children)."""
    args = [str(a) for a in argv]
    proc = subprocess.Popen(args, cwd=cwd, stdin=subprocess.PIPE if stdin is not None else subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        out, err = proc.communicate(stdin, timeout=timeout)
        return Result(args, proc.returncode, out, err)
    except subprocess.TimeoutExpired:
        _kill_group(proc.pid)
        out, err = proc.communicate()
        return Result(args, -9, out, err, timed_out=True)


def _kill_group(pid: int) -> None:
    try:
        os.killpg(pid, signal.SIGKILL)  # the group led by our own child, nothing broader
    except ProcessLookupError:
        pass
