"""The model zoo: every model builds and runs, the seed papers' sizes are reproduced."""

import numpy as np
import pytest
import torch

from edgevio import zoo
from edgevio.errors import UserError
from edgevio.zoo.backbones import MobileNetV3, ResNet18
from edgevio.zoo.blocks import ConvSelfAttention

# Paper-size image models take seconds to allocate and run: kept for the slow suite.
BIG = {"seed001_vsvio", "seed003_resnet18", "seed003_mobilenetv3", "seed003_mobilenetv3_large"}
SMALL = [n for n in zoo.names() if n not in BIG]

EXPECTED_OUTPUTS = {  # output shapes at batch 1
    "seed000": [(1, 7)], "seed001": [(1, 6), None, (1, 1)], "seed002_io": [(1, 6)],
    "seed002_vio": [(1, 6)], "seed002_vo": [(1, 4, 6)], "seed003": [(1, 1), (1, 1)], "seed004": [(1, 7)],
}


def _expected(name):
    for prefix in sorted(EXPECTED_OUTPUTS, key=len, reverse=True):
        if name.startswith(prefix):
            return EXPECTED_OUTPUTS[prefix]
    raise KeyError(name)


def _forward(name):
    model = zoo.get(name).eval()
    inputs = [torch.randn(shape) for _, shape in model.input_spec]
    with torch.no_grad():
        out = model(*inputs)
    return model, out if isinstance(out, tuple) else (out,)


def _check_forward(name):
    model, outs = _forward(name)
    assert len(outs) == len(model.output_names)
    for o, shape in zip(outs, _expected(name)):
        if shape is not None:
            assert tuple(o.shape) == shape
        assert torch.isfinite(o).all()
    return model, outs


@pytest.mark.parametrize("name", SMALL)
def test_small_models_build_and_run(name):
    _check_forward(name)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(BIG))
def test_paper_size_models_build_and_run(name):
    _check_forward(name)


@pytest.mark.parametrize("name", zoo.names())
def test_describe_reports_sizes_and_io(name):
    d = zoo.describe(name)
    assert d["params"] > 0 and d["float_bytes"] >= 4 * d["params"]
    assert 0 < d["int8_bytes"] < d["float_bytes"]
    assert [i["name"] for i in d["inputs"]] == list(zoo.entry(name).builder.input_names)
    assert all(i["shape"][0] in (1, 2) for i in d["inputs"])  # batch 1 (GRU hidden is layers-first)


def test_seed000_reproduces_the_papers_memory_figures():
    d = zoo.describe("seed000_csa")
    # Table IV: ~468 KiB of float32 weights, 120.61 KiB of int8 weights.
    assert d["float_bytes"] / 1024 == pytest.approx(468, rel=1e-3)
    assert d["int8_bytes"] / 1024 == pytest.approx(120.61, rel=5e-3)
    # section 7 of REFERENCE.md: the MLP head alone is 102,919 parameters
    head = sum(p.numel() for p in zoo.get("seed000_csa").head.parameters())
    assert head == 102_919


def test_seed001_reproduces_table1_parameter_count():
    assert zoo.describe("seed001_vsvio")["params"] == 44_728_732


@pytest.mark.parametrize("factory,count", [
    (lambda: MobileNetV3("small", num_classes=1000), 2_542_856),
    (lambda: MobileNetV3("large", num_classes=1000), 5_483_032),
    (lambda: ResNet18(num_classes=1000), 11_689_512),
])
def test_backbones_match_the_published_architectures(factory, count):
    with torch.device("meta"):
        m = factory()
    assert sum(p.numel() for p in m.parameters()) == count


def test_seed000_output_quaternion_is_unit_and_raw_is_not():
    model = zoo.get("seed000_csa_mcu").eval()
    x = torch.randn(4, 50, 17)
    with torch.no_grad():
        raw, pose = model.forward_raw(x), model(x)
    assert torch.allclose(pose[:, :3], raw[:, :3])
    assert torch.allclose(pose[:, 3:].norm(dim=-1), torch.ones(4), atol=1e-5)
    assert not torch.allclose(raw[:, 3:].norm(dim=-1), torch.ones(4), atol=1e-3)


def test_csa_mixes_the_whole_window():
    """A change at the first time step reaches the last one: attention, not just the dw conv."""
    torch.manual_seed(0)
    csa = ConvSelfAttention(dim=8, seq_len=20, kernel_size=5).eval()
    x = torch.randn(1, 8, 20)
    y = x.clone()
    y[:, :, 0] += 1.0
    with torch.no_grad():
        d = (csa(x) - csa(y)).abs()
    assert d[:, :, -1].max() > 1e-4
    # the depthwise conv alone has a 2-sample reach
    with torch.no_grad():
        assert (csa.value(x) - csa.value(y))[:, :, 3:].abs().max() == 0


@pytest.mark.parametrize("mode", ["world", "body"])
def test_residual_pose_reads_back_the_previous_pose(mode):
    # random accelerometer rows: no complementary-filter term here ("world" ignores it anyway)
    model = zoo.get("seed000_csa_mcu", residual_pose=mode, tilt_gain=0.0).eval()
    assert model.gyro_prior == (mode == "body")
    last = [model.head[-1]] if mode == "world" else [model.pos_out, model.rot_out]
    for layer in last:
        for p in layer.parameters():
            torch.nn.init.zeros_(p)  # zero correction: the model returns the previous pose
    mean, scale = torch.randn(17), torch.rand(17) + 0.5
    model.set_input_scaler(mean, scale)
    prev = torch.tensor([1.0, -2.0, 0.5, 0.0, 0.0, 0.6, 0.8])
    x = torch.randn(1, 50, 17)
    x[:, :, -7:] = prev
    x[:, :, 4:7] = 0.0  # no rotation rate: the gyro prior's increment is the identity
    with torch.no_grad():
        out = model.forward_raw((x - mean) / scale)
    assert torch.allclose(out[0], prev, atol=1e-5)


def test_body_residual_composes_the_rotation_increment():
    """q = q_prev * r: a body-frame increment about z turns the previous attitude about body z."""
    model = zoo.get("seed000_csa_mcu", tilt_gain=0.0).eval()
    assert model.residual_pose == "body"
    torch.nn.init.zeros_(model.rot_out.weight)
    with torch.no_grad():
        model.rot_out.bias.copy_(torch.tensor([0.0, 0.0, 0.1, 0.0]))   # r = (0, 0, 0.1, 1)
    x = torch.randn(1, 50, 17)
    x[:, :, 4:7] = 0.0                                                   # gyro prior: identity
    q_prev = torch.tensor([0.5, 0.5, 0.5, 0.5])                          # 120 deg about (1,1,1)
    x[:, :, -4:] = q_prev
    with torch.no_grad():
        q = model.forward_raw(x)[0, 3:]
    from edgevio.train.noise import _quat_mul

    expected = _quat_mul(q_prev[None], torch.tensor([[0.0, 0.0, 0.1, 1.0]]))[0]
    assert torch.allclose(q, expected, atol=1e-6)


def test_gyro_prior_is_the_first_order_increment_of_the_last_stride():
    """Zero correction: q = q_prev * [0.5 dt integral of w over the last stride, 1] through any scaler."""
    from edgevio.train.noise import _quat_mul

    assert zoo.get("seed000_csa_mcu").gyro_prior
    model = zoo.get("seed000_csa_mcu", tilt_gain=0.0).eval()
    assert model.gyro_prior and (model.stride, model.rate_hz) == (10, 200.0)
    torch.manual_seed(0)
    mean, scale = torch.randn(17), torch.rand(17) + 0.5
    model.set_input_scaler(mean, scale)
    x = torch.randn(1, 50, 17)
    x[:, :, 4:7] = 5.0 * torch.randn(1, 50, 3)     # rows before the last stride must not count
    x[:, -11:, 4:7] = torch.tensor([0.3, -0.5, 0.8])
    x[:, -1, 4:7] = torch.tensor([0.5, -0.3, 0.4])   # trapezoid: the end rows count half
    x[:, -11, 4:7] = torch.tensor([0.1, -0.7, 1.2])
    q_prev = torch.nn.functional.normalize(torch.tensor([0.1, -0.4, 0.3, 0.8]), dim=0)
    x[:, :, -4:] = q_prev
    with torch.no_grad():
        q = model.forward_raw((x - mean) / scale)[0, 3:]
    integral = (torch.tensor([0.3, -0.5, 0.8]) * 9 + 0.5 * (torch.tensor([0.5, -0.3, 0.4])
                                                           + torch.tensor([0.1, -0.7, 1.2]))) / 200.0
    expected = _quat_mul(q_prev[None], torch.cat([0.5 * integral, torch.ones(1)])[None])[0]
    assert torch.allclose(q, expected, atol=1e-6)
    # the contract's spacing is a constructor argument: stride 5 at 100 Hz
    other = zoo.get("seed000_csa_mcu", stride=5, rate_hz=100.0)
    taps = other.gyro_taps[0, 0]
    assert torch.allclose(taps[-6:], torch.tensor([0.5, 1, 1, 1, 1, 0.5]) * 0.005) and taps[:-6].abs().sum() == 0


def test_gyro_prior_follows_noiseless_synthetic_rotation():
    """On exact gyro readings the prior alone turns the true previous attitude into the target's."""
    from edgevio.data import geometry
    from edgevio.data.windows import StandardScaler, seed000_dataset

    d = seed000_dataset(1, seed=3, duration_s=3.0, imu_noise=None)
    model = zoo.get("seed000_csa_mcu", tilt_gain=0.0).eval()
    torch.nn.init.zeros_(model.rot_out.weight)
    scaler = StandardScaler().fit(d["inputs"])
    model.set_input_scaler(scaler.mean, scaler.scale)
    with torch.no_grad():
        raw = model.forward_raw(torch.from_numpy(scaler.transform(d["inputs"]))).double().numpy()
    q = geometry.quat_normalize(raw[:, 3:])
    dot = np.abs((q * d["targets"][:, 3:].astype(np.float64)).sum(-1)).clip(max=1.0)
    err_deg = np.degrees(2 * np.arccos(dot))
    step_deg = np.degrees(2 * np.arccos(np.abs((d["prev_pose"][:, 3:] * d["targets"][:, 3:]).sum(-1)).clip(max=1.0)))
    assert step_deg.max() > 0.5 and err_deg.max() < 0.02 * step_deg.max()


def test_imu_rotation_correction_does_not_see_the_previous_pose():
    """The MCU variant's rotation correction branch reads the IMU and event channels only."""
    model = zoo.get("seed000_csa_mcu", rot_correction="imu").eval()
    torch.manual_seed(0)
    for p in model.rot_out.parameters():
        torch.nn.init.normal_(p)
    x = torch.randn(2, 50, 17)
    y = x.clone()
    y[:, :, -7:] += torch.randn(2, 1, 7)

    def correction(w):
        return model.rot_out(model.rot_branch(torch.nn.functional.conv1d(w.transpose(1, 2), model.imu_pick_weight)))

    with torch.no_grad():
        assert torch.equal(correction(x), correction(y))
        z = x.clone()
        z[:, :, 4] += 1.0
        assert not torch.equal(correction(x), correction(z))


def test_bilinear_forms_are_the_cross_product_and_the_body_up_axis():
    from edgevio.data import geometry
    from edgevio.zoo.blocks import BODY_UP_TERMS, CROSS_TERMS, BilinearForm

    torch.manual_seed(0)
    a, b = torch.randn(5, 3), torch.randn(5, 3)
    assert torch.allclose(BilinearForm(3, 3, 3, CROSS_TERMS)(a, b), torch.linalg.cross(a, b), atol=1e-6)
    q = torch.nn.functional.normalize(torch.randn(5, 4), dim=1)
    up = geometry.quat_rotate(geometry.quat_conj(q.double().numpy()), np.tile([0.0, 0.0, 1.0], (5, 1)))
    assert np.allclose(BilinearForm(4, 4, 3, BODY_UP_TERMS)(q, q).numpy(), up, atol=1e-6)


def test_tilt_term_turns_the_up_axis_toward_the_measured_specific_force():
    """tilt_gain adds 0.5 * gain * (mean f / g) x (R(q_prev)^T e_z) to the increment's vector part."""
    from edgevio.data import geometry

    model = zoo.get("seed000_csa_mcu", tilt_gain=0.01).eval()
    torch.manual_seed(1)
    mean, scale = torch.randn(17), torch.rand(17) + 0.5
    model.set_input_scaler(mean, scale)
    x = torch.randn(3, 50, 17)
    q = torch.nn.functional.normalize(torch.randn(3, 4), dim=1)
    x[:, :, -4:] = q[:, None]
    with torch.no_grad():
        t = model._tilt_increment(((x - mean) / scale).transpose(1, 2), q).double().numpy()
    f = x[:, :, 7:10].double().mean(1).numpy() / 9.81
    up = geometry.quat_rotate(geometry.quat_conj(q.double().numpy()), np.tile([0.0, 0.0, 1.0], (3, 1)))
    assert np.allclose(t[:, :3], 0.005 * np.cross(f, up), atol=1e-7) and np.all(t[:, 3] == 0)
    # at rest and level the measured and predicted up axes agree: no tilt correction
    x[:, :, 7:10] = torch.tensor([0.0, 0.0, 9.81])
    x[:, :, -4:] = torch.tensor([0.0, 0.0, 0.6, 0.8])  # a yaw only
    with torch.no_grad():
        t = model._tilt_increment(((x - mean) / scale).transpose(1, 2), x[:, 0, -4:])
    assert t.abs().max() < 1e-6


def test_rotation_increment_options_are_checked():
    with pytest.raises(ValueError, match="tilt_gain needs gyro_prior"):
        zoo.get("seed000_csa_mcu", gyro_prior=False)
    with pytest.raises(ValueError, match="stride"):
        zoo.get("seed000_csa_mcu", stride=50)
    with pytest.raises(ValueError, match="rot_correction"):
        zoo.get("seed000_csa_mcu", rot_correction="gyro")
    world = zoo.get("seed000_csa_mcu", residual_pose="world")  # no body increment: options unused
    assert not world.gyro_prior and world.tilt_gain == 0.0 and not hasattr(world, "rot_branch")


def test_seed001_decision_skips_the_visual_encoder():
    model = zoo.get("seed001_vsvio_mcu").eval()
    imu, hidden = torch.randn(1, 11, 6), torch.zeros(2, 1, 64)
    last = model.policy.net[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([-5.0, 5.0]))  # always "skip vision"
        a = model(torch.randn(1, 6, 64, 128), imu, hidden)
        b = model(torch.randn(1, 6, 64, 128), imu, hidden)
        assert a[2].item() == 0.0 and torch.equal(a[0], b[0])
        last.bias.copy_(torch.tensor([5.0, -5.0]))  # always "use vision"
        c = model(torch.randn(1, 6, 64, 128), imu, hidden)
        d = model(torch.randn(1, 6, 64, 128), imu, hidden)
        assert c[2].item() == 1.0 and not torch.equal(c[0], d[0])


def test_seed001_training_decisions_are_hard_and_differentiable():
    torch.manual_seed(0)
    model = zoo.get("seed001_vsvio_mcu").train()
    poses, decisions, logits = model.forward_sequence(torch.randn(2, 3, 6, 64, 128), torch.randn(2, 3, 11, 6))
    assert poses.shape == (2, 3, 6) and decisions.shape == (2, 3) and logits.shape == (2, 3, 2)
    assert torch.all(decisions[:, 0] == 1)  # first frame always uses vision
    assert set(decisions.flatten().tolist()) <= {0.0, 1.0}
    decisions[:, 1:].sum().backward()  # straight-through Gumbel: the policy gets a gradient
    assert model.policy.net[0].weight.grad.abs().sum() > 0


def test_zoo_models_are_reproducible_and_seedable():
    a, b = zoo.get("seed000_csa_mcu"), zoo.get("seed000_csa_mcu")
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    c = zoo.get("seed000_csa_mcu", init_seed=1)
    assert not torch.equal(a.embed.weight, c.embed.weight)


def test_unknown_model_is_a_user_error_with_a_suggestion():
    with pytest.raises(UserError, match="did you mean seed000_csa"):
        zoo.get("seed000_csaa")
    with pytest.raises(UserError, match="does not accept"):
        zoo.get("seed000_csa", no_such_option=1)


@pytest.mark.parametrize("mode", ["body", "world"])
def test_forward_raw_is_the_increment_composed_with_the_previous_pose(mode):
    """forward_raw (training, float rollouts) = compose(previous pose, forward_increment (the deployed graph))."""
    from edgevio.zoo.postprocess import compose_pose, compose_pose_np

    model = zoo.get("seed000_csa_mcu", residual_pose=mode).eval()
    assert model.output_kind == "pose_increment" and model.deploy_output_names == ("pose_increment",)
    torch.manual_seed(2)
    for p in (model.rot_out if mode == "body" else model.head[-1]).parameters():
        torch.nn.init.normal_(p, std=0.05)
    mean, scale = torch.randn(17), torch.rand(17) + 0.5
    model.set_input_scaler(mean, scale)
    prev = torch.cat([5 * torch.randn(4, 3), torch.nn.functional.normalize(torch.randn(4, 4), dim=1)], 1)
    x = torch.randn(4, 50, 17)
    x[:, :, -7:] = prev[:, None]
    xs = (x - mean) / scale
    with torch.no_grad():
        raw, inc = model.forward_raw(xs), model.forward_increment(xs)
        assert torch.allclose(model.previous_pose(xs), prev, atol=1e-5)
        assert torch.allclose(model.compose(prev, inc), raw, atol=1e-5)
        assert torch.allclose(compose_pose(prev, inc, mode), raw, atol=1e-5)  # elementwise product, same value
    assert np.allclose(compose_pose_np(prev.numpy(), inc.numpy(), mode), raw.numpy(), atol=1e-5)


def test_host_composed_rollout_equals_the_in_model_one():
    from edgevio.data.windows import StandardScaler, seed000_dataset
    from edgevio.train.evaluate import rollout

    d = seed000_dataset(2, seed=4, duration_s=3.0)
    model = zoo.get("seed000_csa_mcu").eval()
    scaler = StandardScaler().fit(d["inputs"])
    model.set_input_scaler(scaler.mean, scaler.scale)
    args = (d["inputs"], d["sequence_ids"], scaler.mean, scaler.scale)
    a, b = rollout(model, *args), rollout(model, *args, host_compose=True)
    assert np.abs(a - b).max() < 1e-3


def test_absolute_pose_model_has_no_increment():
    model = zoo.get("seed000_csa")
    assert model.output_kind == "pose" and model.deploy_output_names == ("pose",)
    with pytest.raises(ValueError, match="absolute pose"):
        model.forward_increment(torch.randn(1, 50, 17))
