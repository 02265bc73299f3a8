"""Runners for generated firmware: build with make, run on the host or in QEMU, bounded."""
