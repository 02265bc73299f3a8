"""Rewrite the golden firmware outputs after an intended numerics change, printing what changed.

    python tests/golden/update.py            # every golden model
    python tests/golden/update.py NAME ...   # some of them
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import golden  # noqa: E402


def main(argv: list[str]) -> int:
    from edgevio import fileio

    names = argv or golden.names()
    unknown = sorted(set(names) - set(golden.names()))
    if unknown:
        print(f"unknown golden model(s) {unknown}; known: {golden.names()}")
        return 2
    changed = 0
    with tempfile.TemporaryDirectory(prefix="edgevio-golden-") as tmp:
        for name in names:
            new = golden.compute(name, Path(tmp))
            p = golden.path(name)
            old = json.loads(p.read_text()) if p.is_file() else None
            lines = golden.diff(old, new) or (["record layout changed (same outputs)"] if old != new else [])
            if lines:
                changed += 1
                print(f"{name}:")
                for ln in lines:
                    print(f"  {ln}")
                fileio.write_text(p, golden.dumps(new))
            else:
                print(f"{name}: unchanged")
    print(f"{changed} golden file(s) rewritten")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
