"""Golden firmware outputs (tests/golden/*.json): recompile, run, compare byte for byte.
After an intended numerics change: `python tests/golden/update.py` (prints what changed)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "golden"))

import golden  # noqa: E402


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("golden")


@pytest.mark.parametrize("name", golden.names())
def test_golden(name, work):
    p = golden.path(name)
    assert p.is_file(), f"{p} missing: run python tests/golden/update.py {name}"
    new = golden.compute(name, work)
    old = json.loads(p.read_text())
    assert new == old, (f"{name} differs from its golden file ({'; '.join(golden.diff(old, new))}); if the change "
                        f"is intended run: python tests/golden/update.py {name}")


def test_diff_reports_changes():
    old = json.loads(golden.path("prog_mlp").read_text())
    new = json.loads(json.dumps(old))
    out = next(iter(new["outputs"].values()))
    out["sha256"] = "0" * 64
    row = out["sample"][0].split()
    row[0] = str(int(row[0]) ^ 1)
    out["sample"][0] = " ".join(row)
    new["arena_bytes"] += 16
    lines = golden.diff(old, new)
    assert any(ln.startswith("arena_bytes:") for ln in lines)
    assert any("1 of" in ln and "sampled values changed" in ln for ln in lines)
    assert golden.diff(old, old) == []
