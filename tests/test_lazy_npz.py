"""fileio.open_npz_lazy: a calibration member indexed by one sample reads that sample alone
(bias correction's subsets take samples one at a time; a view of the whole array per
sample held 2.2 GB for 655 samples of seed000_csa_mcu)."""

import numpy as np
import pytest

from edgevio import fileio
from edgevio.quant import layers


def test_one_row_is_read_alone(tmp_path):
    x = np.arange(5 * 3 * 4, dtype=np.float32).reshape(5, 3, 4)
    fileio.write_npz(tmp_path / "c.npz", {"x": x})
    m = fileio.open_npz_lazy(tmp_path / "c.npz")["x"]
    assert isinstance(m, fileio.LazyNpyMember)
    for i in (0, 3, -1):
        row = m[i]
        assert np.array_equal(row, x[i]) and row.base is None and row.nbytes == x[i].nbytes
    with pytest.raises(IndexError):
        m[5]
    sub = layers.spaced_subset({"x": m}, 5, 3)["x"]
    assert np.array_equal(sub, x[[0, 2, 4]])


def test_lazy_npz_member_indexed_by_a_python_bool_is_np_load(tmp_path):
    """True is an int, but numpy's arr[True] adds an axis (shape (1, ...)): not the one-row path."""
    from edgevio import fileio

    a = np.arange(12, dtype=np.float32).reshape(4, 3)
    np.savez(tmp_path / "a.npz", a=a)
    assert fileio.open_npz_lazy(tmp_path / "a.npz")["a"][True].shape == a[True].shape
