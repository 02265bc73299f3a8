"""Benchmarks run by `make bench` (python -m bench.run): one module per section."""
