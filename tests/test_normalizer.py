"""LinearNormalizer: min-max to [-1, 1], identity dims, the range floor, state and gradients."""
import io

import pytest
import torch

from umiable_bench.baselines.dataset import ACTION_GROUPS, fit_normalizers, obs_groups, obs_shapes
from umiable_bench.baselines.normalizer import LinearNormalizer


def test_fit_maps_the_range_onto_minus_one_one_and_inverts():
    torch.manual_seed(0)
    x = torch.randn(500, 4) * torch.tensor([1.0, 0.1, 5.0, 2.0]) + torch.tensor([0.0, 3.0, -2.0, 1.0])
    n = LinearNormalizer.fit(x)
    y = n.normalize(x)
    assert torch.allclose(y.min(0).values, -torch.ones(4), atol=1e-6)
    assert torch.allclose(y.max(0).values, torch.ones(4), atol=1e-5)  # float32: 1 ulp at 1.0 is 1.2e-7
    assert torch.allclose(n.unnormalize(y), x, atol=1e-5)
    assert torch.equal(n(x), y)
    assert torch.allclose(n.input_min, x.min(0).values) and torch.allclose(n.input_max, x.max(0).values)


def test_identity_dimensions_are_left_as_they_are():
    x = torch.rand(100, 3) * 10
    n = LinearNormalizer.fit(x, identity=[1])
    assert torch.equal(n.normalize(x)[:, 1], x[:, 1])
    assert n.scale[1] == 1 and n.offset[1] == 0


def test_the_floor_keeps_a_near_constant_dimension_from_blowing_up():
    # a peg keypoint that moves 3 mm: without a floor, scale 2 / 0.003 = 667
    torch.manual_seed(0)
    x = torch.stack([0.1 + 0.003 * torch.rand(200), torch.rand(200)], dim=1)
    bare = LinearNormalizer.fit(x)
    floored = LinearNormalizer.fit(x, min_range=0.05)
    assert bare.scale[0] > 600
    assert floored.scale[0] == pytest.approx(2 / 0.05, rel=1e-5)
    assert floored.scale[1] == pytest.approx(bare.scale[1])  # wide dims are untouched by the floor
    centre = 0.5 * (x[:, 0].min() + x[:, 0].max())
    assert floored.normalize(x)[:, 0].abs().max() < 0.07
    assert floored.normalize(torch.stack([centre, torch.tensor(0.5)])[None])[0, 0].abs() < 1e-5
    # an exactly constant dimension without a floor maps to 0 with scale 1
    c = LinearNormalizer.fit(torch.full((10, 1), 3.0))
    assert c.scale[0] == 1 and c.normalize(torch.full((1, 1), 3.0))[0, 0] == 0


def test_state_roundtrip_through_weights_only_torch_load():
    n = LinearNormalizer.fit(torch.randn(50, 3), identity=[2], min_range=0.5)
    buf = io.BytesIO()
    torch.save(n.state_dict(), buf)
    buf.seek(0)
    m = LinearNormalizer.from_state_dict(torch.load(buf, weights_only=True))
    x = torch.randn(7, 3)
    assert torch.equal(m.normalize(x), n.normalize(x))
    with pytest.raises(ValueError, match="lacks"):
        LinearNormalizer.from_state_dict({"scale": torch.ones(3)})
    bad = {k: v.clone() for k, v in n.state_dict().items()}
    bad["scale"][0] = 0.0
    with pytest.raises(ValueError, match="scale > 0"):
        LinearNormalizer.from_state_dict(bad)


def test_gradients_flow_through_unnormalize():
    n = LinearNormalizer.fit(torch.randn(50, 3) * 4)
    z = torch.zeros(2, 3, requires_grad=True)
    n.unnormalize(z).sum().backward()
    assert torch.allclose(z.grad, (1 / n.scale).expand(2, 3))


def test_bad_input():
    with pytest.raises(ValueError, match="NaN"):
        LinearNormalizer.fit(torch.tensor([[0.0], [float("nan")]]))
    with pytest.raises(ValueError, match="shape"):
        LinearNormalizer.fit(torch.zeros(0, 3))
    n = LinearNormalizer.fit(torch.randn(5, 3))
    with pytest.raises(ValueError, match="last dimension 3"):
        n.normalize(torch.zeros(2, 4))


def test_dataset_groups_rot6d_unchanged_positions_and_widths_floored():
    shapes = obs_shapes(2)
    assert obs_groups(shapes) == ("position",) * 3 + ("rotation",) * 6 + ("width",) + ("position",) * 6
    assert ACTION_GROUPS == ("position",) * 3 + ("rotation",) * 6 + ("width",)
    torch.manual_seed(0)
    obs = torch.rand(100, 16)
    obs[:, 9] = 0.01  # a constant grip (PegInHole holds the peg throughout)
    act = torch.rand(100, 16, 10)
    n = fit_normalizers(obs, act, shapes)
    assert torch.equal(n["obs"].scale[3:9], torch.ones(6)) and torch.equal(n["action"].scale[3:9], torch.ones(6))
    assert n["obs"].scale[9] == pytest.approx(2 / 0.02)  # the width floor
    assert n["action"].normalize(act).flatten(0, 1)[:, :3].abs().max() <= 1 + 1e-6
