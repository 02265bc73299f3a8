"""Synthetic sequences, dataset loaders and model-input windows (see each module's docstring).

Quaternions are xyzw (TUM order) in every in-memory API here; loaders convert on read.
"""
