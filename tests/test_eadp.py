"""EADP (paper Algorithm 1): the guidance step, lambda 0 is DP bit for bit, the width is never
guided, the env's reading of a candidate, the gradient modes, skipped and counted bad
gradients, and lower tracking costs than DP's from the same noise on UR10e and UAMDisturbed.

The cost-reduction tests need a policy whose samples look like actions: a U-Net trained for
the seconds a test may take samples noise-like trajectories, so they use the exact denoiser
of a Gaussian mixture centred on demonstration action chunks collected in the test (the
optimum a trained DP approaches as it fits those chunks). Everything else uses a U-Net with
random weights.
"""
import math
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

from conftest import hold_action, line_actions
from oracles.guidance_step import cost_and_grad as autograd_cost_and_grad
from oracles.guidance_step import env_action, guidance_step
from oracles.uam_cost import uam_tracking_cost
from umiable_bench.baselines import eadp
from umiable_bench.baselines.dataset import SequenceDataset, fit_normalizers
from umiable_bench.baselines.diffusion import DiffusionPolicy, PolicyConfig
from umiable_bench.baselines.eadp import TrackingGuidance, clip_per_waypoint
from umiable_bench.cost_gradient import autograd_to_numpy
from umiable_bench.baselines.policy import Policy
from umiable_bench.collect import collect
from umiable_bench.embodiments.oracle import Oracle
from umiable_bench.embodiments.uam import UAM
from umiable_bench.embodiments.ur10e import UR10e
from umiable_bench.env import UmiEnv, check_action_values

torch.set_num_threads(1)
TASK = "PegInHole"


class MixtureDenoiser(nn.Module):
    """The exact epsilon of a mixture of Gaussians ``N(mu_i, sigma^2 I)`` (normalised chunks)
    under the DDPM noise schedule ``alpha_bar``; ignores the observation."""

    def __init__(self, means: torch.Tensor, sigma: float, alphas_cumprod: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("means", means.to(torch.float32))
        self.register_buffer("alpha_bar", alphas_cumprod.to(torch.float32))
        self.sigma = sigma
        self.anchor = nn.Parameter(torch.zeros(()))  # DiffusionPolicy reads its device from a parameter

    def forward(self, x, t, cond):
        ab = self.alpha_bar[t.long()].reshape(-1, 1, 1, 1)
        mu, xs = self.means[None], x[:, None]
        var = ab * self.sigma ** 2 + (1 - ab)  # x_t | component i ~ N(sqrt(ab) mu_i, var I)
        w = torch.softmax(-0.5 * ((xs - ab.sqrt() * mu) ** 2 / var).sum((2, 3)), dim=1)
        post = mu + (self.sigma ** 2 * ab.sqrt() / var) * (xs - ab.sqrt() * mu)  # E[x0 | x_t, i]
        x0 = (w[..., None, None] * post).sum(1)
        ab = ab[:, 0]
        return (x - ab.sqrt() * x0) / (1 - ab).sqrt()


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos") / "peg.zarr"
    collect(TASK, 2, path, progress=False)
    return SequenceDataset.from_path(path, task=TASK)


def _config(shapes):
    return PolicyConfig(task=TASK, obs_shapes=shapes, down_dims=(8, 16), diffusion_step_embed_dim=16)


@pytest.fixture(scope="module")
def unet_dp(demos):
    torch.manual_seed(0)
    return DiffusionPolicy(_config(demos.shapes), fit_normalizers(demos.obs_frames, demos.actions, demos.shapes)).eval()


@pytest.fixture(scope="module")
def mixture_dp(demos):
    norms = fit_normalizers(demos.obs_frames, demos.actions, demos.shapes)
    dp = DiffusionPolicy(_config(demos.shapes), norms).eval()
    dp.unet = MixtureDenoiser(norms["action"].normalize(demos.actions), 0.05, dp.sample_scheduler.alphas_cumprod)
    return dp


def _state(embodiment: str, holds: int, seed: int = 0):
    """An env of ``embodiment`` after ``holds`` steps holding still, and its observation."""
    env = gym.make(f"umiable/{TASK}-{embodiment}-v0")
    obs, _ = env.reset(seed=seed)
    for _ in range(holds):
        obs, *_ = env.step(hold_action(float(obs["gripper_width"][-1, 0])))
    return env, obs


def _repeat(obs, n):
    return {k: np.repeat(np.asarray(v)[None], n, 0) for k, v in obs.items()}


class StubEnv:
    """An env whose tracking cost is ``sum a^2`` per row, except: rows in ``nan_grad`` have a
    finite cost with a NaN gradient, rows in ``nan_cost`` a NaN cost; ``raises`` makes every
    call raise. Records the gradient modes it was asked for."""

    class _Named:
        def __init__(self, name):
            self.name = name

    def __init__(self, nan_grad=(), nan_cost=(), raises=False, embodiment="UAM", weights=None):
        self.weights = weights  # per-row multipliers of the cost
        self.embodiment, self.task = self._Named(embodiment), self._Named(TASK)
        self.nan_grad, self.nan_cost, self.raises = set(nan_grad), set(nan_cost), raises
        self.modes = []

    @property
    def unwrapped(self):
        return self

    def tracking_cost(self, actions, gradient="exact"):
        self.modes.append(gradient)
        if self.raises:
            raise ValueError("the controller refused")
        check_action_values(actions.detach().numpy())  # env_action made it valid
        c = (actions[..., :9] ** 2).sum((1, 2))
        if self.weights is not None:
            c = c * torch.as_tensor(self.weights, dtype=c.dtype)
        rows = []
        for i in range(actions.shape[0]):
            if i in self.nan_grad:
                rows.append(c[i] + torch.sqrt(actions[i, 0, 0] * 0.0))  # d sqrt(0) = inf, times 0: NaN
            elif i in self.nan_cost:
                rows.append(c[i] * float("nan"))
            else:
                rows.append(c[i])
        return torch.stack(rows)

    def tracking_cost_grad(self, actions, gradient="exact"):
        return autograd_to_numpy(lambda a: self.tracking_cost(a, gradient), actions)


def test_env_action_is_what_the_env_accepts_and_differentiable():
    a = torch.randn(4, 16, 10, dtype=torch.float64) * 3
    a[0, 0, 3:9] = 0.0  # no rotation at all
    a[1, 0, 3:9] = torch.tensor([1.0, 0, 0, 2.0, 1e-9, 0])  # parallel columns
    a[2, :, :3] = 5.0  # far outside the action space
    a[3, 0, 9] = -1.0  # a width in the wrong units
    a.requires_grad_(True)
    out = env_action(a)
    check_action_values(out.detach().numpy())  # passes: the env reads it
    assert torch.equal(out[0, 0, 3:9].detach(), torch.tensor([1.0, 0, 0, 0, 1, 0], dtype=torch.float64))
    (g,) = torch.autograd.grad(out[..., :9].sum() + out[..., 9].sum(), a)
    assert torch.isfinite(g).all() and torch.equal(g[..., 9], torch.zeros_like(g[..., 9]))
    assert torch.equal(g[2, :, :3], torch.zeros(16, 3, dtype=torch.float64))  # clamped: no gradient
    assert torch.equal(g[0, 0, 3:9], torch.zeros(6, dtype=torch.float64))  # the identity fallback
    # near-parallel columns the env still accepts: its rotation, with a bounded gradient (the
    # exact Gram-Schmidt Jacobian is about 1 / |perpendicular part|: 283 here, 5.7 capped)
    near = torch.tensor([[1.0, 0, 0, 1.0, 0.005, 0]], dtype=torch.float64, requires_grad=True)
    full = torch.cat([torch.zeros(1, 3, dtype=torch.float64), near, torch.zeros(1, 1, dtype=torch.float64)], -1)
    rot = env_action(full.expand(16, 10))[0, 3:9]
    assert torch.allclose(rot.detach(), torch.tensor([1.0, 0, 0, 0, 1, 0], dtype=torch.float64))
    (gn,) = torch.autograd.grad(rot[5], near)  # the second column's z
    assert 0 < gn.norm() <= 1 / eadp.ROT6D_GRADIENT_FLOOR ** 2
    ok = torch.tensor([0.3, -0.2, 0.1, 0.6, 0.0, 0.8, 0.0, 1.0, 0.0, 0.05], dtype=torch.float64)
    ok[3:6] /= ok[3:6].norm()
    ok[6:9] -= ok[3:6] * (ok[3:6] @ ok[6:9])
    ok[6:9] /= ok[6:9].norm()
    assert torch.allclose(env_action(ok.expand(16, 10)), ok.expand(16, 10))  # a valid action is kept


def test_guidance_step_is_algorithm_1_and_never_touches_the_width(unet_dp):
    env, _ = _state("UAMDisturbed", 1)
    x = torch.randn(3, 16, 10, generator=torch.Generator().manual_seed(0)) * 0.3
    x[..., 3:9] = torch.tensor([1.0, 0, 0, 0, 1, 0]) + 0.05 * x[..., 3:9]
    g = TrackingGuidance([env], guidance_scale=1.5, rows_per_env=3, record=True, mode="sample")
    s = eadp.cost_scale_for(env.unwrapped.embodiment, "sample")
    assert g.cost_scales == [s] and s == eadp.COST_SCALE["sample"]["exact"]["UAMDisturbed"]
    out = g(30, 0.4, x.clone(), unet_dp.unnormalize_action)
    # the reference: autograd through the un-normalisation and the env's reading of x
    xr = x.clone().requires_grad_(True)
    cost = env.unwrapped.tracking_cost(env_action(unet_dp.unnormalize_action(xr).double()))
    (grad,) = torch.autograd.grad(s * cost.sum(), xr)
    torch.testing.assert_close(out, x - 1.5 * 0.4 * grad, rtol=1e-5, atol=1e-7)
    assert torch.equal(out[..., 9], x[..., 9]) and not torch.equal(out[..., :9], x[..., :9])
    assert g.stats.steps == 3 and g.stats.skipped == 0 and g.stats.cost_calls == 1 and len(g.trace) == 1
    # a small step along it lowers the cost
    small = TrackingGuidance([env], guidance_scale=1e-3 / s, rows_per_env=3, mode="sample")(
        30, 1.0, x, unet_dp.unnormalize_action)
    with torch.no_grad():
        after = env.unwrapped.tracking_cost(env_action(unet_dp.unnormalize_action(small).double()))
    assert (after < cost.detach()).all()


def test_gradient_and_mode_options_pass_through(unet_dp):
    stub = StubEnv()
    x = torch.randn(2, 16, 10, generator=torch.Generator().manual_seed(1))
    for gradient in ("exact", "frozen", "auto"):
        TrackingGuidance([stub], guidance_scale=1.0, gradient=gradient, rows_per_env=2)(0, 1.0, x, unet_dp.unnormalize_action)
    assert stub.modes == ["exact", "frozen", "exact"]  # auto: an embodiment not in DEFAULT_GRADIENT is exact
    hooks = TrackingGuidance([stub], guidance_scale=1.0, mode="x0").hooks()
    assert hooks["guidance"] is None and hooks["x0_guidance"] is not None
    for mode in ("sample", "clipped"):
        hooks = TrackingGuidance([stub], guidance_scale=1.0, mode=mode).hooks()
        assert hooks["guidance"] is not None and hooks["x0_guidance"] is None and hooks["refine"] is None
    hooks = TrackingGuidance([stub], guidance_scale=1.0, mode="refine").hooks()
    assert hooks["guidance"] is None and hooks["x0_guidance"] is None and hooks["refine"] is not None
    for mode in ("clipped", "sample", "x0"):
        hooks = TrackingGuidance([stub], guidance_scale=0.0, mode=mode).hooks()
        assert hooks["guidance"] is None and hooks["x0_guidance"] is None and hooks["refine"] is None
    # the refinement's lambda-0 control still refines
    assert TrackingGuidance([stub], guidance_scale=0.0, mode="refine").hooks()["refine"] is not None
    for bad in ({"mode": "eps"}, {"gradient": "approx"}, {"guidance_scale": -1.0}, {"guidance_scale": math.inf}):
        with pytest.raises(ValueError):
            TrackingGuidance([stub], **{"guidance_scale": 1.0, **bad})
    # auto: the UR10e's default is frozen (and its frozen cost scale), an embodiment's own wins
    assert eadp.resolve_gradient("auto", type("E", (), {"name": "UR10e"})) == "frozen"
    assert eadp.resolve_gradient("auto", type("E", (), {"name": "UR10e", "guidance_gradient": "exact"})) == "exact"
    assert eadp.resolve_gradient("exact", type("E", (), {"name": "UR10e"})) == "exact"
    with pytest.raises(ValueError, match="not one of"):
        eadp.resolve_gradient("auto", type("E", (), {"guidance_gradient": "smooth"}))
    # a real env: the two modes give different gradients on the UR10e (rolled-out vs held prediction)
    env, _ = _state("UR10e", 0)
    xs = torch.randn(2, 16, 10, generator=torch.Generator().manual_seed(2)) * 0.2
    xs[..., 3:9] += torch.tensor([1.0, 0, 0, 0, 1, 0])
    ge = TrackingGuidance([env], guidance_scale=1.0, gradient="exact", rows_per_env=2).cost_and_grad(
        xs, unet_dp.unnormalize_action)[1]
    gf = TrackingGuidance([env], guidance_scale=1.0, gradient="frozen", rows_per_env=2).cost_and_grad(
        xs, unet_dp.unnormalize_action)[1]
    assert not torch.allclose(ge, gf)


@pytest.mark.parametrize("mode", ["sample", "x0"])
def test_lambda_zero_is_dp_bit_for_bit(unet_dp, mode):
    env, obs = _state("UAMDisturbed", 1)
    batched = _repeat(obs, 4)
    dp = Policy(unet_dp)
    zero = Policy(unet_dp, method="eadp", guidance_scale=0.0, mode=mode)
    some = Policy(unet_dp, method="eadp", guidance_scale=1.5, mode=mode)
    for seed in (0, 1):
        a = dp.sample(batched, [env], rows_per_env=4, generator=torch.Generator().manual_seed(seed))
        b = zero.sample(batched, [env], rows_per_env=4, generator=torch.Generator().manual_seed(seed))
        c = some.sample(batched, [env], rows_per_env=4, generator=torch.Generator().manual_seed(seed))
        assert torch.equal(a, b) and not torch.equal(a, c)
    assert zero.stats.cost_calls == 0 and some.stats.steps == 2 * 4 * unet_dp.config.num_inference_steps
    # and one env's act: the same numbers
    assert np.array_equal(dp.act(obs, env, generator=torch.Generator().manual_seed(3)),
                          zero.act(obs, env, generator=torch.Generator().manual_seed(3)))


def test_nonfinite_gradients_are_skipped_counted_and_reported(unet_dp):
    x = torch.randn(4, 16, 10, generator=torch.Generator().manual_seed(0))
    stub = StubEnv(nan_grad={1}, nan_cost={2})
    g = TrackingGuidance([stub], guidance_scale=1.0, rows_per_env=4)
    with pytest.warns(RuntimeWarning, match="non-finite tracking cost or gradient"):
        out = g(10, 0.9, x, unet_dp.unnormalize_action)
    assert torch.isfinite(out).all()
    assert torch.equal(out[1], x[1]) and torch.equal(out[2], x[2])  # skipped: left as they were
    assert not torch.equal(out[0], x[0]) and not torch.equal(out[3], x[3])
    assert (g.stats.steps, g.stats.skipped_nonfinite, g.stats.skipped_error) == (2, 2, 0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once per guidance object, then counted
        g(5, 0.95, x, unet_dp.unnormalize_action)
    assert g.stats.skipped_nonfinite == 4
    # a cost that raises: unguided, counted, the message kept
    g = TrackingGuidance([StubEnv(raises=True), StubEnv()], guidance_scale=1.0, rows_per_env=2)
    with pytest.warns(RuntimeWarning, match="the controller refused"):
        out = g(10, 0.9, x, unet_dp.unnormalize_action)
    assert torch.equal(out[:2], x[:2]) and not torch.equal(out[2:], x[2:])
    assert [s.skipped_error for s in g.env_stats] == [2, 0] and "refused" in g.env_stats[0].last_error
    # through a whole sample: finite actions, the skips in the policy's counters
    pol = Policy(unet_dp, method="eadp", guidance_scale=1.0)
    with pytest.warns(RuntimeWarning):
        a = pol.sample(_repeat(_obs_like(unet_dp), 4), [StubEnv(nan_grad={0, 3})], rows_per_env=4,
                       generator=torch.Generator().manual_seed(0))
    n = unet_dp.config.num_inference_steps
    assert torch.isfinite(a).all() and pol.stats.skipped_nonfinite == 2 * n and pol.stats.steps == 2 * n


def _obs_like(dp):
    return {k: np.zeros((dp.config.n_obs_steps, *s), np.float32) + (1.0 if k == "ee_rot6d" else 0.0)
            for k, s in dp.config.obs_shapes.items()}


# (embodiment, hold steps before the observation, mode, gradient): where EADP at the paper's
# lambda 1.5 with the embodiment's cost scale is documented to lower the tracking cost
CASES = [("UAMDisturbed", 2, "clipped", "exact"), ("UAMDisturbed", 2, "sample", "exact"),
         ("UAMDisturbed", 2, "x0", "exact"), ("UR10e", 1, "clipped", "frozen"),
         ("UR10e", 1, "sample", "frozen"), ("UR10e", 1, "x0", "frozen")]


@pytest.mark.parametrize("embodiment, holds, mode, gradient", CASES)
def test_eadp_samples_track_better_than_dp_s_from_the_same_noise(mixture_dp, embodiment, holds, mode, gradient):
    B = 16
    env, obs = _state(embodiment, holds)
    batched = _repeat(obs, B)
    noise = torch.randn((B, 16, 10), generator=torch.Generator().manual_seed(0))
    dp = Policy(mixture_dp).sample(batched, [env], rows_per_env=B, initial_noise=noise)
    pol = Policy(mixture_dp, method="eadp", guidance_scale=1.5, mode=mode, gradient=gradient)
    ea = pol.sample(batched, [env], rows_per_env=B, initial_noise=noise)
    with torch.no_grad():
        c_dp = env.unwrapped.tracking_cost(dp.double()).mean().item()
        c_ea = env.unwrapped.tracking_cost(ea.double()).mean().item()
    assert c_ea < 0.9 * c_dp, (c_ea, c_dp)
    assert pol.stats.skipped == 0
    # the width is the demonstrations' (the network's), never pushed by the gradient
    assert ea[..., 9].min() >= 0 and ea[..., 9].max() <= 0.08


# ---------------------------------------------------------------- the release's bounded step

def test_the_clip_bounds_every_waypoint_s_step_and_keeps_its_direction(unet_dp):
    x = torch.randn(3, 16, 10, generator=torch.Generator().manual_seed(4))
    x[..., 9] = 0.3
    lam, ab = 1.5, 0.6
    w = [1e-6, 1.0, 1.0]  # row 0's cost is tiny: its gradient stays under the clip
    g = TrackingGuidance([StubEnv(weights=w)], guidance_scale=lam, rows_per_env=3, record=True)  # default: clipped
    assert g.mode == "clipped" and g.clip == eadp.CLIP == (0.05, 0.005) and g.cost_scales == [1.0]
    out = g(20, ab, x.clone(), unet_dp.unnormalize_action)
    step = (x - out) / (lam * ab)
    raw = TrackingGuidance([StubEnv(weights=w)], guidance_scale=1.0, rows_per_env=3).cost_and_grad(
        x, unet_dp.unnormalize_action)[1]
    for sl, bound in ((slice(0, 3), 0.05), (slice(3, 9), 0.005)):
        n = step[..., sl].norm(dim=-1)
        assert (n <= bound * (1 + 1e-5)).all()  # every waypoint, both parts
        over = raw[..., sl].norm(dim=-1) > bound
        assert over[1:].any() and not over[0].any()
        # where the clip acts the step is the bound along the gradient's direction ...
        torch.testing.assert_close(n[over], torch.full_like(n[over], bound), rtol=1e-5, atol=0)
        cos = torch.nn.functional.cosine_similarity(step[..., sl][over], raw[..., sl][over], dim=-1)
        assert (cos > 1 - 1e-5).all()
        # ... and elsewhere the gradient itself
        torch.testing.assert_close(step[..., sl][~over], raw[..., sl][~over], rtol=1e-4, atol=1e-7)
    assert torch.equal(out[..., 9], x[..., 9])
    assert 0 < g.trace[0]["clipped"][1] <= 1 and g.trace[0]["clipped"][0] == 0.0
    # the unclipped mode takes the whole (scaled) gradient
    big = TrackingGuidance([StubEnv(weights=w)], guidance_scale=lam, rows_per_env=3, mode="sample", cost_scale=1.0)(
        20, ab, x.clone(), unet_dp.unnormalize_action)
    assert (x - big)[..., :3].norm(dim=-1).max() > 2 * lam * ab * 0.05


@pytest.mark.parametrize("mode, steps", [("clipped", 1), ("clipped", 3), ("sample", 2), ("x0", 1)])
def test_lambda_zero_is_dp_bit_for_bit_in_every_mode_that_claims_it(unet_dp, mode, steps):
    env, obs = _state("UAMDisturbed", 1)
    batched = _repeat(obs, 3)
    dp = Policy(unet_dp)
    zero = Policy(unet_dp, method="eadp", guidance_scale=0.0, mode=mode, guided_steps=steps)
    some = Policy(unet_dp, method="eadp", guidance_scale=1.5, mode=mode, guided_steps=steps)
    gen = torch.Generator().manual_seed(7)
    a = dp.sample(batched, [env], rows_per_env=3, generator=torch.Generator().manual_seed(5))
    b = zero.sample(batched, [env], rows_per_env=3, generator=torch.Generator().manual_seed(5), generators=[gen])
    c = some.sample(batched, [env], rows_per_env=3, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert zero.stats.cost_calls == 0
    assert gen.initial_seed() == 7 and torch.equal(gen.get_state(), torch.Generator().manual_seed(7).get_state())
    assert some.stats.steps == 3 * steps * unet_dp.config.num_inference_steps


def test_refinement_is_the_release_s_and_its_lambda_zero_control_is_not_dp(unet_dp):
    env, obs = _state("UAMDisturbed", 1)
    batched = _repeat(obs, 2)
    noise0 = torch.randn((2, 16, 10), generator=torch.Generator().manual_seed(0))
    dp = Policy(unet_dp).sample(batched, [env], rows_per_env=2, initial_noise=noise0)
    control = Policy(unet_dp, method="eadp", guidance_scale=0.0, mode="refine")
    gen = torch.Generator().manual_seed(11)
    got = control.sample(batched, [env], rows_per_env=2, initial_noise=noise0, generators=[gen])
    assert control.stats.cost_calls == 0 and not torch.equal(got, dp)
    # by hand: DP's sample, re-noised to step 1 with noise / 4, one DDIM step from step 3 to clean
    d = unet_dp
    x = d.sample(d.flatten_obs(batched), initial_noise=noise0)
    n = torch.randn((2, 16, 10), generator=torch.Generator().manual_seed(11)) / 4
    ac = d.sample_scheduler.alphas_cumprod
    assert [int(t) for t in d.sample_scheduler.timesteps][-2:] == [3, 0]
    noisy = math.sqrt(ac[1]) * x + math.sqrt(1 - ac[1]) * n
    with torch.no_grad():
        eps = d.denoiser()(noisy, torch.tensor(3), d.condition(d.flatten_obs(batched)))  # the sampler's network
    ref = ((noisy - math.sqrt(1 - ac[3]) * eps) / math.sqrt(ac[3])).clamp(-1, 1)
    torch.testing.assert_close(got, d.postprocess(d.unnormalize_action(ref)), rtol=1e-5, atol=1e-6)
    # with a gradient: one clipped step (no alpha_bar) before the re-noise, counted
    guided = Policy(unet_dp, method="eadp", guidance_scale=1.5, mode="refine", guided_steps=2)
    out = guided.sample(batched, [env], rows_per_env=2, initial_noise=noise0,
                        generators=[torch.Generator().manual_seed(11)])
    assert guided.stats.steps == 2 * 2 and guided.stats.cost_calls == 2 and not torch.equal(out, got)


@pytest.mark.parametrize("mode, steps, renoise", [("clipped", 3, "release"), ("clipped", 3, "forward"),
                                                  ("refine", 2, "release")])
def test_guided_samples_are_a_function_of_the_seed(unet_dp, mode, steps, renoise):
    env, obs = _state("UAMDisturbed", 1)
    batched = _repeat(obs, 2)

    def run(seed):
        pol = Policy(unet_dp, method="eadp", guidance_scale=1.5, mode=mode, guided_steps=steps, renoise=renoise)
        g = torch.Generator().manual_seed(seed)
        return pol.sample(batched, [env], rows_per_env=2, generator=g, generators=[g])

    a, b, c = run(0), run(0), run(1)
    assert torch.equal(a, b) and not torch.equal(a, c)
    if mode == "clipped":  # the re-noising matters: G = 3 is not G = 1 from the same noise
        one = Policy(unet_dp, method="eadp", guidance_scale=1.5, mode=mode).sample(
            batched, [env], rows_per_env=2, generator=torch.Generator().manual_seed(0))
        assert not torch.equal(a, one)


def test_the_two_renoisings_differ_as_documented(unet_dp):
    """"release" re-noises x_{k-1} as if it were clean (add_noise at k); "forward" takes the
    one-step forward process k-1 -> k. A hook that records what it is handed sees both."""
    seen = []

    def hook(k, ab, x, unnormalize):
        seen.append((k, x.clone()))
        return x

    d = unet_dp
    obs = d.flatten_obs(_repeat(_obs_like(d), 1))
    noise0 = torch.randn((1, 16, 10), generator=torch.Generator().manual_seed(2))
    ac = d.sample_scheduler.alphas_cumprod
    for renoise in ("release", "forward"):
        seen.clear()
        n = torch.randn((1, 16, 10), generator=torch.Generator().manual_seed(9))
        d.sample(obs, guidance=hook, guided_steps=2, renoise=renoise, initial_noise=noise0,
                 noise=lambda shape, n=n: n)
        (k0, x0), (k1, x1) = seen[0], seen[1]
        assert k0 == k1 == 45
        with torch.no_grad():
            eps = d.denoiser()(x0, torch.tensor(45), d.condition(obs))
            prev = d.sample_scheduler.step(eps, torch.tensor(45), x0).prev_sample
        r = float(ac[45]) / (1.0 if renoise == "release" else float(ac[42]))
        torch.testing.assert_close(x1, math.sqrt(r) * prev + math.sqrt(1 - r) * n, rtol=1e-5, atol=1e-6)


def test_bad_guidance_settings_are_clear_errors(unet_dp):
    stub = StubEnv()
    for bad, match in (({"clip": (0.0, 0.005)}, "clip"), ({"clip": (0.05, math.nan)}, "clip"),
                       ({"clip": (-1, 0.005)}, "clip"), ({"clip": (0.05,)}, "clip"), ({"clip": "big"}, "clip"),
                       ({"guided_steps": 0}, "guided_steps"), ({"guided_steps": 1.5}, "guided_steps"),
                       ({"guided_steps": True}, "guided_steps"),
                       ({"mode": "x0", "guided_steps": 2}, "guided_steps"), ({"renoise": "ddpm"}, "renoise")):
        with pytest.raises(ValueError, match=match):
            TrackingGuidance([stub], guidance_scale=1.0, **bad)
        with pytest.raises(ValueError, match=match):
            Policy(unet_dp, method="eadp", guidance_scale=1.0, **bad)
    from umiable_bench.baselines.policy import EADPAgent, RefineAgent

    with pytest.raises(ValueError, match="clip"):
        EADPAgent(clip=(0.05, math.inf))
    with pytest.raises(ValueError, match="guided_steps"):
        RefineAgent(guided_steps=0)
    assert RefineAgent().mode == "refine" and EADPAgent().mode == "clipped"


def _hard_samples(n: int, generator: torch.Generator) -> torch.Tensor:
    """Normalised samples of several scales, with the cases the env-action rules treat apart:
    positions past the bound, a rot6d column under the gradient floor, a parallel pair."""
    x = torch.cat([s * torch.randn(n, 16, 10, generator=generator, dtype=torch.float64)
                   for s in (0.05, 0.5, 2.0, 20.0)])
    x[1, 3:6, :3] = 80.0  # positions far past POSITION_BOUND (clamped: no gradient)
    return x


@pytest.mark.parametrize("gradient", ["exact", "frozen"])
def test_the_guidance_gradient_is_autograd_s_through_the_whole_chain(unet_dp, gradient):
    """The UAMs' guidance step (each env's numpy adjoint, the compiled env action's pull-back
    and the normaliser's) against torch's autograd through the un-normaliser, the env action
    and the UAM's torch cost twin (``tests/oracles``), on both UAMs side by side: the costs,
    the gradients and the masks, on samples with degenerate rot6d and clamped positions."""
    envs = [_state("UAM", 2)[0], _state("UAMDisturbed", 3, seed=1)[0]]
    g = TrackingGuidance(envs, guidance_scale=1.5, gradient=gradient, rows_per_env=4)
    x = _hard_samples(2, torch.Generator().manual_seed(3))
    un = unet_dp.unnormalize_action
    u = un(x)
    u[2, 4, 3:6] = 0.1 * u[2, 4, 3:6] / u[2, 4, 3:6].norm()  # under ROT6D_GRADIENT_FLOOR
    u[3, 6, 6:9] = -2.0 * u[3, 6, 3:6]  # parallel to the first column: the identity
    x = unet_dp.action_normalizer.normalize(u).to(torch.float64)
    got = g.cost_and_grad(x, un)
    want = autograd_cost_and_grad(g, x, un, lambda env, a, gr: uam_tracking_cost(env.embodiment, env.model, env.data,
                                                                                  a, gr))
    for a, b in zip(got[2:], want[2:]):
        assert torch.equal(a, b)
    assert got[2].all()
    torch.testing.assert_close(got[0], want[0], rtol=1e-10, atol=0)
    scale = want[1].abs().amax(dim=(1, 2), keepdim=True)
    assert (scale > 0).all()
    torch.testing.assert_close(got[1] / scale, want[1] / scale, rtol=0, atol=1e-9)
    assert (got[1][1, 3:6, :3] == 0).all() and (got[1][3, 6, 3:9] == 0).all() and (got[1][..., 9] == 0).all()
    # any other un-normaliser goes through autograd, to the same gradient
    other = g.cost_and_grad(x, lambda t: un(t))
    torch.testing.assert_close(other[1] / scale, got[1] / scale, rtol=0, atol=1e-12)


def test_the_numpy_cost_refuses_what_the_torch_one_does():
    env = _state("UAM", 1)[0]
    with pytest.raises(TypeError, match="float64"):
        env.unwrapped.tracking_cost_grad(np.zeros((1, 16, 10), np.float32))
    with pytest.raises(ValueError, match=r"shape \[B, 16, 10\]"):
        env.unwrapped.tracking_cost_grad(np.zeros((1, 8, 10)))
    with pytest.raises(ValueError, match="gradient mode 'implicit'"):
        env.unwrapped.tracking_cost_grad(np.zeros((1, 16, 10)), gradient="implicit")


def test_the_oracle_s_guidance_step_is_zero(unet_dp):
    """The Oracle's cost is zero: the guidance step leaves the sample bit for bit as it is and
    counts its steps, and autograd through the chain finds a zero gradient too."""
    envs = [_state("Oracle", 2)[0]]
    x = _hard_samples(1, torch.Generator().manual_seed(6)).to(torch.float32)
    g = TrackingGuidance(envs, guidance_scale=1.5, rows_per_env=4)
    assert torch.equal(g(4, 0.6, x, unet_dp.unnormalize_action), x)
    assert g.stats.steps == 4 and g.stats.cost_calls == 1
    assert (autograd_cost_and_grad(g, x, unet_dp.unnormalize_action)[1] == 0).all()


@pytest.mark.parametrize("mode", ["clipped", "sample"])
def test_recording_a_trace_leaves_the_guidance_step_as_it_is(unet_dp, mode):
    """The gradient's norm and the clip's mask are computed only for ``record``: the step, the
    counters and the clipped gradient are the same either way, and the trace says what it says."""
    envs = [_state("UAM", 2)[0], _state("UAMDisturbed", 3, seed=1)[0]]
    x = _hard_samples(2, torch.Generator().manual_seed(5)).to(torch.float32)
    un = unet_dp.unnormalize_action
    plain, traced = (TrackingGuidance(envs, guidance_scale=1.5, mode=mode, rows_per_env=4, record=r)
                     for r in (False, True))
    assert torch.equal(plain(4, 0.6, x, un), traced(4, 0.6, x, un))
    assert plain.stats.as_dict() == traced.stats.as_dict() and not plain.trace
    (entry,) = traced.trace
    assert len(entry["grad_norm"]) == 8 and ("clipped" in entry) == (mode == "clipped")
    g = traced.cost_and_grad(x, un)[1]
    clipped, mask = clip_per_waypoint(g)
    assert torch.equal(clip_per_waypoint(g, mask=False)[0], clipped) and clip_per_waypoint(g, mask=False)[1] is None
    assert mask.shape == (8, 16, 2)


@pytest.mark.parametrize("mode", ["clipped", "sample"])
def test_the_compiled_guidance_step_is_torch_s_to_float_rounding(mode):
    """``TrackingGuidance._step`` compiled (``guidance_kernels.guidance_step``) against its
    torch twin (``tests/oracles/guidance_step.py``): the clip, the step, the rows left alone (not ``ok``) and a row whose step
    overflows float32 (dropped from ``ok``, left as it was)."""
    gen = torch.Generator().manual_seed(7)
    x = torch.randn(6, 16, 10, generator=gen)
    grad = torch.cat([s * torch.randn(1, 16, 10, generator=gen) for s in (1e-4, 1e-2, 1.0, 50.0, 1.0, 1.0)])
    grad[..., 9] = 0.0
    grad[5, 2, 1] = 3e38  # overflows x - 10 * grad in float32 (unclipped)
    ok = torch.tensor([True, True, True, True, False, True])
    guide = TrackingGuidance([StubEnv()], guidance_scale=1.0, mode=mode)
    fast_out, fast_ok = guide._step(x, grad, ok.clone(), 10.0)
    slow_out, slow_ok = guidance_step(x, grad, ok.clone(), 10.0, guide.clip if mode == "clipped" else None)
    assert torch.equal(fast_ok, slow_ok)
    assert fast_ok.tolist() == [True, True, True, True, False, mode == "clipped"]
    assert torch.equal(fast_out[~fast_ok], x[~fast_ok])
    # clipped, row 5's float32 norm overflows in torch (its waypoint is then not moved); the
    # compiled clip's float64 norm does not: it moves it by the clip, as every clipped part
    same = slice(0, 5) if mode == "clipped" else slice(None)
    torch.testing.assert_close(fast_out[same], slow_out[same], rtol=2e-6, atol=2e-6)
    if mode == "clipped":  # the clip bound reached: the step moved the big rows by the clip
        for row, wp in ((3, slice(None)), (5, slice(2, 3))):
            moved = (fast_out - x)[row, wp, :3].norm(dim=-1)
            torch.testing.assert_close(moved, torch.full_like(moved, 10.0 * guide.clip[0]), rtol=1e-5, atol=0)


# ---------------------------------------------------------------- a robot of the user's own

class LazyUR10e(UR10e):
    """A user's UR10e whose own torch cost adds a pull toward the current tcp position: it
    overrides ``tracking_cost`` and declares it, so guidance takes its autograd."""

    name = "LazyUR10e"
    gradient_by = "autograd"

    def tracking_cost(self, model, data, actions, gradient="exact"):
        return super().tracking_cost(model, data, actions, gradient) + 10.0 * (actions[..., :3] ** 2).sum((-2, -1))


class LazyUAM(UAM):
    """The same for the UAM."""

    name = "LazyUAM"
    gradient_by = "autograd"

    def tracking_cost(self, model, data, actions, gradient="exact"):
        return super().tracking_cost(model, data, actions, gradient) + 10.0 * (actions[..., :3] ** 2).sum((-2, -1))


@pytest.fixture
def slow_gantry():
    from umiable_bench import agent as agent_mod
    from umiable_bench import cli, registry

    cli.load_plugin(str(Path(__file__).resolve().parents[1] / "examples" / "plugin.py"))
    yield sys.modules["plugin"].SlowGantry
    registry.EMBODIMENTS.pop("SlowGantry", None)
    agent_mod.AGENTS.pop("dp_zero_noise", None)


def _own_state(embodiment, holds: int = 1, seed: int = 0):
    env = UmiEnv(TASK, embodiment)
    obs, _ = env.reset(seed=seed)
    for _ in range(holds):
        obs, *_ = env.step(hold_action(float(obs["gripper_width"][-1, 0])))
    return env, obs


def test_a_cost_written_in_the_form_its_declaration_does_not_name_is_refused():
    """A robot that subclasses the UR10e (its gradient by adjoint) and writes its own torch
    ``tracking_cost`` without declaring it is refused when the class is made, naming the fix
    (guiding it by the parent's adjoint, another cost, once switched the plug-in robot's EADP
    off without a word); declared, its numpy cost is autograd's of its own."""
    with pytest.raises(TypeError, match="writes tracking_cost but its gradient_by is 'adjoint' \\(from UR10e\\)"):
        class Undeclared(UR10e):  # noqa: F841
            def tracking_cost(self, model, data, actions, gradient="exact"):
                return (actions ** 2).sum((-2, -1))
    with pytest.raises(TypeError, match="writes tracking_cost_grad but its gradient_by is 'autograd'"):
        class Wrong(Oracle):  # noqa: F841
            gradient_by = "autograd"

            def tracking_cost_grad(self, model, data, actions, gradient="exact"):
                return np.zeros(len(actions)), np.zeros_like(actions)
    with pytest.raises(TypeError, match="gradient_by is 'numeric'; expected one of"):
        class Unknown(Oracle):  # noqa: F841
            gradient_by = "numeric"
    env, _ = _own_state(LazyUR10e())
    a = line_actions(np.random.default_rng(2), 2, speed=0.3).detach().numpy()
    c, grad = env.tracking_cost_grad(a)
    c_parent, _ = UR10e.tracking_cost_grad(env.embodiment, env.model, env.data, a)  # the parent's, same state
    assert np.all(c > c_parent + 1e-3)  # its own cost: the parent's plus its pull


@pytest.mark.parametrize("which", ["SlowGantry", "LazyUR10e", "LazyUAM"])
def test_eadp_guides_a_user_s_robot_by_its_own_cost(mixture_dp, slow_gantry, which):
    """EADP's samples differ from DP's from the same noise and have a lower cost by the
    robot's own ``tracking_cost``, on a robot that overrides only the torch cost."""
    cls = {"SlowGantry": slow_gantry, "LazyUR10e": LazyUR10e, "LazyUAM": LazyUAM}[which]
    B = 8
    env, obs = _own_state(cls())
    batched = _repeat(obs, B)
    noise = torch.randn((B, 16, 10), generator=torch.Generator().manual_seed(0))
    dp = Policy(mixture_dp).sample(batched, [env], rows_per_env=B, initial_noise=noise)
    pol = Policy(mixture_dp, method="eadp", guidance_scale=3.0)
    ea = pol.sample(batched, [env], rows_per_env=B, initial_noise=noise)
    assert (ea - dp).abs().max() > 1e-3
    with torch.no_grad():
        c_dp = env.tracking_cost(dp.double()).mean().item()
        c_ea = env.tracking_cost(ea.double()).mean().item()
    assert c_dp > 0 and c_ea < 0.9 * c_dp, (c_ea, c_dp)
    assert pol.stats.skipped == 0 and pol.stats.cost_calls > 0


@pytest.mark.parametrize("name", ["Oracle", "UR10e", "UAM", "UAMDisturbed", "LaggyOracle", "SlowGantry"])
@pytest.mark.parametrize("gradient", ["exact", "frozen"])
def test_both_forms_of_every_cost_are_one_cost(slow_gantry, name, gradient):
    """Every embodiment's torch ``tracking_cost`` and numpy ``tracking_cost_grad`` (one of them
    written, the other its adapter: ``Embodiment.gradient_by``) give the same costs and the
    same gradient, through the env (the anchor's re-expression included)."""
    from umiable_bench import registry
    from umiable_bench.embodiments import validation  # noqa: F401  (registers LaggyOracle)

    env, _ = _own_state(registry.load(registry.EMBODIMENTS[name])(), holds=1, seed=4)
    assert env.embodiment.gradient_by == ("autograd" if name == "SlowGantry" else "adjoint")
    A = line_actions(np.random.default_rng(5), 3, speed=0.4)
    cost = env.tracking_cost(A, gradient=gradient)
    (g,) = torch.autograd.grad(cost.sum(), A)
    c2, g2 = env.tracking_cost_grad(A.detach().numpy().copy(), gradient=gradient)
    np.testing.assert_allclose(c2, cost.detach().numpy(), rtol=1e-12, atol=1e-15)
    assert np.abs(g2 - g.numpy()).max() <= 1e-12 * np.abs(g.numpy()).max() + 1e-15
