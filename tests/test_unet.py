"""ConditionalUnet1D: shapes, conditioning, parameter counts of the CPU widths, bad input; and
the sampler's compiled inference export of it (``baselines/fast_unet.py``) against the module.

Tolerances: the compiled network sums in another order than torch, so its outputs differ in
float32 rounding (measured 2-4e-6 on outputs of magnitude 3-9); the bound here is 1e-4
relative, 25x that, and far below anything a trained policy's sample notices.
"""
import pytest
import torch

from umiable_bench.baselines.diffusion import DiffusionPolicy, PolicyConfig
from umiable_bench.baselines.fast_unet import CompiledUnet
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


# ---------------------------------------------------------------- the inference export
SHAPES = {"ee_pos": (3,), "ee_rot6d": (6,), "gripper_width": (1,), "keypoints": (4, 3)}


def _close(got: torch.Tensor, ref: torch.Tensor) -> None:
    scale = float(ref.abs().max()) + 1.0
    err = float((got - ref).abs().max())
    assert got.shape == ref.shape and got.dtype == torch.float32
    assert err <= 1e-4 * scale, f"compiled U-Net off by {err:.3g} (outputs up to {scale - 1:.3g})"


def _trained_like(unet: ConditionalUnet1D) -> ConditionalUnet1D:
    """Random weights at a trained network's scale (the default init leaves GroupNorm's
    affine at 1 and 0, which would hide a mistake in it)."""
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in unet.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=g))
    return unet.eval()


@pytest.mark.parametrize("down_dims, horizon", [((32, 64, 128), 16), ((16, 32), 8), ((24,), 4)])
@pytest.mark.parametrize("batch", [1, 3])
def test_compiled_unet_is_the_module_within_float32_rounding(down_dims, horizon, batch):
    torch.manual_seed(0)
    unet = _trained_like(ConditionalUnet1D(10, 44, down_dims=down_dims, n_groups=8))
    fast = CompiledUnet(unet)
    g = torch.Generator().manual_seed(1)
    for k in (0, 17, 49):
        x = 2.0 * torch.randn((batch, horizon, 10), generator=g)
        cond = torch.randn((batch, 44), generator=g)
        with torch.no_grad():
            _close(fast(x, torch.tensor(k), cond), unet(x, torch.tensor(k), cond))
            # the observations' FiLM part is kept between calls: new observations are seen
            cond2 = cond + 0.5
            _close(fast(x, k, cond2), unet(x, k, cond2))
    # a timestep per row
    ks = torch.arange(batch) * 7 + 1
    with torch.no_grad():
        _close(fast(x, ks, cond), unet(x, ks, cond))


def test_compiled_unet_s_buffers_are_its_own_between_calls():
    """The program's buffers are kept per input shape: an output handed back is the caller's
    (a later call, of any shape, leaves it as it was) and shapes do not share buffers."""
    torch.manual_seed(0)
    unet = _trained_like(ConditionalUnet1D(10, 44, down_dims=(16, 32), n_groups=8))
    fast = CompiledUnet(unet)
    g = torch.Generator().manual_seed(2)
    xs = [torch.randn((b, t, 10), generator=g) for b, t in ((1, 16), (2, 16), (1, 8))]
    cs = [torch.randn((x.shape[0], 44), generator=g) for x in xs]
    first = [fast(x, 5, c) for x, c in zip(xs, cs)]
    kept = [y.clone() for y in first]
    again = [fast(x, 5, c) for x, c in zip(xs, cs)]
    for y, k, z in zip(first, kept, again):
        assert torch.equal(y, k) and torch.equal(z, k)  # untouched, and a function of the input
    with torch.no_grad():
        _close(again[2], unet(xs[2], 5, cs[2]))


def test_compiled_unet_refuses_bad_shapes_as_the_module_does():
    fast = CompiledUnet(ConditionalUnet1D(10, 44).eval())
    for x, cond, match in ((torch.zeros(1, 16, 9), torch.zeros(1, 44), "sample must be"),
                           (torch.zeros(1, 10, 10), torch.zeros(1, 44), "divisible"),
                           (torch.zeros(2, 16, 10), torch.zeros(1, 44), "global_cond")):
        with pytest.raises(ValueError, match=match):
            fast(x, 3, cond)
    with pytest.raises(ValueError, match="timestep"):
        fast(torch.zeros(2, 16, 10), torch.tensor([1, 2, 3]), torch.zeros(2, 44))


def _policy() -> DiffusionPolicy:
    torch.manual_seed(0)
    cfg = PolicyConfig(task="PegInHole", obs_shapes=SHAPES, down_dims=(16, 32, 64))
    dp = DiffusionPolicy(cfg).eval()
    _trained_like(dp.unet)
    return dp


def _module_sample(dp: DiffusionPolicy, obs: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """DDIM with the torch module itself and diffusers' scheduler, nothing else: the sampler's
    twin."""
    sched = dp.sample_scheduler
    sched.set_timesteps(dp.config.num_inference_steps)
    cond, x = dp.condition(obs), noise
    for t in sched.timesteps:
        with torch.no_grad():
            x = sched.step(dp.unet(x, t, cond), t, x).prev_sample
    return x


def test_sampling_with_the_export_follows_the_module_and_its_weights():
    """The sampler's network on the CPU is the inference export of the module's current
    weights: its samples are the module's within float32 rounding, and a change of the weights
    (training, the EMA, ``load_state_dict``) is seen by the next call."""
    dp = _policy()
    obs = torch.randn((2, dp.config.n_obs_steps, dp.config.obs_dim), generator=torch.Generator().manual_seed(5))
    noise = torch.randn((2, 16, 10), generator=torch.Generator().manual_seed(6))
    assert isinstance(dp.denoiser(), CompiledUnet)
    fast = dp.sample(obs, initial_noise=noise)
    assert torch.equal(fast, dp.sample(obs, initial_noise=noise))  # a function of its inputs
    assert float((fast - _module_sample(dp, obs, noise)).abs().max()) <= 1e-4
    first = dp.denoiser()
    assert dp.denoiser() is first
    with torch.no_grad():
        dp.unet.head[1].bias.add_(0.25)
    assert dp.denoiser() is not first
    assert float((dp.sample(obs, initial_noise=noise) - _module_sample(dp, obs, noise)).abs().max()) <= 1e-4
    state = {k: v + 0.01 for k, v in dp.unet.state_dict().items()}
    before = dp.denoiser()
    dp.unet.load_state_dict(state)
    assert dp.denoiser() is not before
