"""Shared fixtures; tool-dependent tests skip with the reason printed."""

import shutil

import pytest


def pytest_collection_modifyitems(config, items):
    have_arm = shutil.which("arm-none-eabi-gcc") is not None
    have_qemu = shutil.which("qemu-system-arm") is not None
    for item in items:
        if "arm" in item.keywords and not have_arm:
            item.add_marker(pytest.mark.skip(reason="arm-none-eabi-gcc not installed (apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi)"))
        if "qemu" in item.keywords and not have_qemu:
            item.add_marker(pytest.mark.skip(reason="qemu-system-arm not installed (apt-get install qemu-system-arm)"))
