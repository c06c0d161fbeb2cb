"""ConditionalUnet1D: shapes, conditioning, parameter counts of the CPU widths, bad input."""
import pytest
import torch

from umiable_bench.baselines.unet import ConditionalUnet1D, SinusoidalEmbedding, count_parameters

COND = 44  # 2 frames x (3 + 6 + 1 + 4 x 3): PegInHole's flattened observation


def _net(**kw):
    torch.manual_seed(0)
    return ConditionalUnet1D(10, COND, **{"down_dims": (8, 16), "diffusion_step_embed_dim": 16, **kw})


@pytest.mark.parametrize("down_dims", [(8,), (8, 16), (8, 16, 32)])
def test_output_has_the_input_shape(down_dims):
    net = _net(down_dims=down_dims)
    x = torch.randn(3, 16, 10)
    y = net(x, torch.tensor([0, 10, 49]), torch.randn(3, COND))
    assert y.shape == x.shape and torch.isfinite(y).all()


def test_parameter_counts_of_the_cpu_widths():
    # DESIGN's measurements: (32, 64, 128) about 1.3-1.4 M, (64, 128, 256) about 4.5 M
    small = ConditionalUnet1D(10, COND, down_dims=(32, 64, 128))
    wide = ConditionalUnet1D(10, COND, down_dims=(64, 128, 256))
    assert 1.3e6 < count_parameters(small) < 1.5e6
    assert 4.4e6 < count_parameters(wide) < 4.7e6


def test_condition_and_step_change_the_output_and_a_scalar_step_broadcasts():
    net = _net().eval()
    x, c = torch.randn(2, 16, 10), torch.randn(2, COND)
    with torch.no_grad():
        base = net(x, torch.tensor([5, 5]), c)
        assert torch.equal(net(x, 5, c), base)
        assert not torch.allclose(net(x, torch.tensor([6, 6]), c), base)
        assert not torch.allclose(net(x, 5, c + 1.0), base)
        # samples in a batch are independent (GroupNorm normalises per sample); float32 convolutions
        # pick their kernel by batch size and CPU (measured 1.9e-6 here), while a leak between
        # samples moves outputs by 0.1-1
        assert torch.allclose(net(x[:1], 5, c[:1]), base[:1], atol=1e-4, rtol=1e-4)


def test_every_parameter_gets_a_gradient():
    net = _net()
    y = net(torch.randn(4, 16, 10), torch.randint(0, 50, (4,)), torch.randn(4, COND))
    y.square().mean().backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing


def test_sinusoidal_embedding():
    emb = SinusoidalEmbedding(16)
    e = emb(torch.arange(50))
    assert e.shape == (50, 16) and e.abs().max() <= 1.0
    assert torch.cdist(e, e).add(torch.eye(50)).min() > 1e-3  # distinct steps, distinct codes
    with pytest.raises(ValueError):
        SinusoidalEmbedding(7)


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match="multiple of n_groups"):
        ConditionalUnet1D(10, COND, down_dims=(12, 16))
    with pytest.raises(ValueError, match="kernel_size"):
        ConditionalUnet1D(10, COND, down_dims=(8,), kernel_size=4)
    net = _net(down_dims=(8, 16, 32))
    with pytest.raises(ValueError, match="divisible"):
        net(torch.randn(1, 6, 10), 0, torch.randn(1, COND))
    with pytest.raises(ValueError, match="global_cond"):
        net(torch.randn(1, 16, 10), 0, torch.randn(1, COND + 1))
    with pytest.raises(ValueError, match="sample"):
        net(torch.randn(1, 16, 9), 0, torch.randn(1, COND))
