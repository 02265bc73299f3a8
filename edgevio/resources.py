"""Where edgevio's non-Python files are: firmware/ (C kernels, boards) and target_profiles/.

In a checkout (and an editable install) they sit beside the package; a wheel carries copies
inside it, under edgevio/_share/ (setup.py puts them there).
"""

from __future__ import annotations

from pathlib import Path

from edgevio.errors import UserError

_PACKAGE = Path(__file__).resolve().parent


def share_dir(name: str) -> Path:
    """The directory `name` ("firmware" or "target_profiles")."""
    # the wheel's copy first: beside an installed package is site-packages, where another
    # distribution's directory of the same name could sit
    for candidate in (_PACKAGE / "_share" / name, _PACKAGE.parent / name):
        if candidate.is_dir():
            return candidate
    raise UserError(f"edgevio's {name}/ directory is missing: neither {_PACKAGE.parent / name} (a checkout) "
                    f"nor {_PACKAGE / '_share' / name} (an installed wheel) exists; reinstall edgevio.")
