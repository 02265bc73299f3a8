"""Wheels carry firmware/ and target_profiles/ (beside the package in a checkout) under
edgevio/_share/, where edgevio.resources finds them. Everything else is in pyproject.toml."""

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
SHARED = ("firmware", "target_profiles")


class BuildPyWithShare(build_py):
    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):  # an editable install reads the checkout
            return
        for name in SHARED:
            dst = Path(self.build_lib) / "edgevio" / "_share" / name
            if dst.exists():
                shutil.rmtree(dst)
            shutil.copytree(ROOT / name, dst, ignore=shutil.ignore_patterns("build", "*.o", "*.elf", "__pycache__"))


setup(cmdclass={"build_py": BuildPyWithShare})
