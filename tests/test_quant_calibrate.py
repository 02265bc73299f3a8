"""Range selection from the streaming histograms: percentile keeps p% of the values in all."""

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from edgevio.quant import calibrate
from edgevio.quant.calibrate import BINS, PERCENTILE_BINS, TensorStats, range_for


def _stats(a: np.ndarray, bins: int = PERCENTILE_BINS, batches: int = 4) -> TensorStats:
    s = TensorStats()
    for part in np.array_split(a, batches):
        s.update_minmax(part)
    s.start_histogram(bins)
    for part in np.array_split(a, batches):
        s.update_histogram(part)
    return s


def _clipped(a, lo, hi):
    return float(np.mean(a < lo)), float(np.mean(a > hi))


@pytest.mark.parametrize("p", [99.0, 99.9, 99.99])
def test_signed_tensor_loses_100_minus_p_percent_in_all_half_per_tail(p):
    a = np.random.default_rng(0).standard_normal(400_000).astype(np.float32)
    lo, hi = range_for(_stats(a), "percentile", p)
    below, above = _clipped(a, lo, hi)
    tail = (100.0 - p) / 100.0
    # at most half the tail each side (the old rule clipped the whole tail on each), and not
    # much less: thresholds are the bin edges just outside the quantiles
    assert below <= tail / 2 + 1e-9 and above <= tail / 2 + 1e-9
    assert below + above >= 0.7 * tail
    width = (a.max() - a.min()) / PERCENTILE_BINS
    v, m = np.sort(a), round(tail / 2 * a.size)  # the m-th value from each end, give or take one
    assert v[m - 1] - 2 * width <= lo <= v[m + 1]
    assert v[-m - 2] <= hi <= v[-m] + 2 * width


def test_one_signed_tensor_after_relu_loses_the_whole_tail_on_top():
    a = np.maximum(np.random.default_rng(1).standard_normal(400_000), 0).astype(np.float32)
    lo, hi = range_for(_stats(a), "percentile", 99.9)
    assert lo == 0.0
    above = float(np.mean(a > hi))
    assert 0.7e-3 <= above <= 1e-3
    neg = -a  # and the mirror image: all of it at the bottom
    lo, hi = range_for(_stats(neg), "percentile", 99.9)
    assert hi == 0.0 and 0.7e-3 <= float(np.mean(neg < lo)) <= 1e-3


def test_percentile_never_leaves_the_observed_range_and_small_sets_give_minmax():
    a = np.random.default_rng(2).standard_normal(500).astype(np.float32)  # tail < one value
    lo, hi = range_for(_stats(a), "percentile", 99.99)
    assert (lo, hi) == (float(a.min()), float(a.max()))
    c = np.full(100, 3.0, np.float32)
    lo, hi = range_for(_stats(c), "percentile", 99.0)
    assert lo == hi == 3.0


def test_minmax_ignores_the_histogram():
    a = np.random.default_rng(3).standard_normal(10_000).astype(np.float32)
    assert range_for(_stats(a), "minmax", 99.0) == (float(a.min()), float(a.max()))


def test_collect_uses_fine_bins_for_percentile_only():
    g = helper.make_graph([helper.make_node("Relu", ["x"], ["y"], name="r")], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 8])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 8])])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    calib = {"x": np.random.default_rng(4).standard_normal((300, 8)).astype(np.float32)}
    for method, bins in (("percentile", PERCENTILE_BINS), ("entropy", BINS), ("mse", BINS)):
        stats = calibrate.collect(m, ["x", "y"], calib, method)
        assert {len(s.hist) for s in stats.values()} == {bins}
        assert all(int(s.hist.sum()) == 300 * 8 for s in stats.values())
    assert all(s.hist is None for s in calibrate.collect(m, ["x", "y"], calib, "minmax").values())


def test_an_input_without_a_leading_batch_of_1_is_one_whole_sample(tmp_path):
    """A recurrent state shaped (layers, 1, H): each sample in the .npz is the whole tensor,
    fed one at a time; a file holding it batch-sliced is refused in one sentence."""
    from edgevio.errors import UserError

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3])
    h = helper.make_tensor_value_info("h", TensorProto.FLOAT, [2, 1, 3])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [2, 1, 3])
    graph = helper.make_graph([helper.make_node("Add", ["x", "h"], ["y"])], "g", [x, h], [y])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    rng = np.random.default_rng(0)
    data = {"x": rng.standard_normal((5, 3)).astype(np.float32), "h": rng.standard_normal((5, 2, 1, 3)).astype(np.float32)}
    assert calibrate.check_calibration(model, data, "c.npz") == 5
    runner = calibrate.BatchRunner(model, ["y"], batch=64)
    got = np.concatenate([b["y"][None] for b in runner.run(data)])
    assert np.allclose(got, data["x"][:, None, None, :] + data["h"])
    with pytest.raises(UserError, match=r"'h'.*per-sample shape \(1, 3\).*expects \(2, 1, 3\)"):
        calibrate.check_calibration(model, {"x": data["x"], "h": data["h"][:, 0]}, "c.npz")
