"""DiffusionPolicy: the loss, seeded DDIM sampling, valid env actions, the guidance hooks."""
import dataclasses

import numpy as np
import pytest
import torch

from umiable_bench.baselines.dataset import fit_normalizers, obs_shapes
from umiable_bench.baselines.diffusion import DiffusionPolicy, PolicyConfig, orthonormalize_rot6d
from umiable_bench.env import MAX_WIDTH, POSITION_BOUND, check_action_values

K = 3
SHAPES = obs_shapes(K)
D = 10 + 3 * K


def _obs_dict(batch=None, seed=0):
    rng = np.random.default_rng(seed)
    lead = () if batch is None else (batch,)
    return {"ee_pos": rng.normal(0, 0.1, lead + (2, 3)).astype(np.float32),
            "ee_rot6d": np.tile(np.array([1, 0, 0, 0, 1, 0], np.float32), lead + (2, 1)),
            "gripper_width": rng.uniform(0, 0.08, lead + (2, 1)).astype(np.float32),
            "keypoints": rng.normal(0, 0.2, lead + (2, K, 3)).astype(np.float32)}


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    obs = torch.randn(200, D) * 0.1
    act = torch.randn(200, 16, 10) * 0.1
    act[..., 9] = torch.rand(200, 16) * 0.08
    cfg = PolicyConfig(task="PickAndPlace", obs_shapes=SHAPES, down_dims=(8, 16), diffusion_step_embed_dim=16)
    return DiffusionPolicy(cfg, fit_normalizers(obs, act, SHAPES)).eval()


def test_config_roundtrips_as_plain_data():
    cfg = PolicyConfig(task="PegInHole", obs_shapes=obs_shapes(4))
    d = cfg.to_dict()
    assert d["obs_shapes"] == {"ee_pos": [3], "ee_rot6d": [6], "gripper_width": [1], "keypoints": [4, 3]}
    assert PolicyConfig.from_dict(d) == cfg
    assert cfg.obs_keys == ("ee_pos", "ee_rot6d", "gripper_width", "keypoints") and cfg.obs_dim == 22
    assert (cfg.num_train_timesteps, cfg.num_inference_steps, cfg.beta_schedule, cfg.clip_sample) == \
        (50, 16, "squaredcos_cap_v2", True)
    with pytest.raises(ValueError, match="unknown policy config"):
        PolicyConfig.from_dict({**d, "bogus": 1})
    with pytest.raises(ValueError, match="unknown observation keys"):
        PolicyConfig(task="x", obs_shapes={"joint_pos": (6,)})
    with pytest.raises(ValueError):
        dataclasses.replace(cfg, horizon=8)


def test_schedulers_are_the_issue_s(policy):
    tr, sa = policy.train_scheduler, policy.sample_scheduler
    assert type(tr).__name__ == "DDPMScheduler" and type(sa).__name__ == "DDIMScheduler"
    for s in (tr, sa):
        assert s.config.num_train_timesteps == 50 and s.config.beta_schedule == "squaredcos_cap_v2"
        assert s.config.clip_sample and s.config.prediction_type == "epsilon"


@pytest.mark.parametrize("steps,clip", [(16, True), (16, False), (7, True)])
def test_the_ddim_update_is_the_scheduler_s_step_bit_for_bit(policy, steps, clip):
    """The sampler's DDIM update (its own arithmetic, coefficients kept per step) against
    diffusers' ``DDIMScheduler.step`` on every step of a schedule, clipped or not: the same
    float32 operations, the same bits."""
    dp = DiffusionPolicy(dataclasses.replace(policy.config, clip_sample=clip), policy.normalizers())
    sched = dp.sample_scheduler
    sched.set_timesteps(steps)
    assert sched.config.clip_sample == clip
    g = torch.Generator().manual_seed(4)
    for t in sched.timesteps:
        x, eps = 3.0 * torch.randn((2, 16, 10), generator=g), torch.randn((2, 16, 10), generator=g)
        want = sched.step(eps, t, x).prev_sample
        assert torch.equal(dp._ddim_update(eps, int(t), x, sched), want)
        assert torch.equal(dp._ddim_update(eps, int(t), x, sched), want)  # from the kept coefficients


def test_loss_is_seeded_and_trains(policy):
    obs, act = torch.randn(8, 2, D) * 0.1, torch.randn(8, 16, 10) * 0.1
    a = policy.compute_loss(obs, act, generator=torch.Generator().manual_seed(1))
    b = policy.compute_loss(obs, act, generator=torch.Generator().manual_seed(1))
    c = policy.compute_loss(obs, act, generator=torch.Generator().manual_seed(2))
    assert a.ndim == 0 and torch.isfinite(a) and torch.equal(a, b) and not torch.equal(a, c)
    a.backward()
    assert all(p.grad is not None for p in policy.unet.parameters())
    policy.unet.zero_grad(set_to_none=True)
    with pytest.raises(ValueError, match="observations must be"):
        policy.compute_loss(torch.randn(8, 2, D + 1), act)


def test_sampling_is_fixed_by_the_seed(policy):
    obs = policy.flatten_obs(_obs_dict(4))
    a = policy.sample(obs, torch.Generator().manual_seed(0))
    b = policy.sample(obs, torch.Generator().manual_seed(0))
    c = policy.sample(obs, torch.Generator().manual_seed(1))
    assert a.shape == (4, 16, 10) and torch.equal(a, b) and not torch.equal(a, c)
    assert a.abs().max() <= 1.0 + 1e-6  # clip_sample keeps the normalised sample in range


def test_predict_action_gives_actions_the_env_accepts(policy):
    a = policy.predict_action(_obs_dict(5), torch.Generator().manual_seed(0))
    assert a.shape == (5, 16, 10) and a.dtype == torch.float32
    check_action_values(a.double().numpy())
    c0, c1 = a[..., 3:6], a[..., 6:9]
    assert torch.allclose(c0.norm(dim=-1), torch.ones(5, 16), atol=1e-5)
    assert torch.allclose(c1.norm(dim=-1), torch.ones(5, 16), atol=1e-5)
    assert (c0 * c1).sum(-1).abs().max() < 1e-5
    assert a[..., 9].min() >= 0 and a[..., 9].max() <= MAX_WIDTH
    # one env's observation -> one action, the same as the first of a batch of it
    one = _obs_dict(None, seed=3)
    single = policy.predict_action(one, torch.Generator().manual_seed(7))
    batch = policy.predict_action({k: v[None] for k, v in one.items()}, torch.Generator().manual_seed(7))
    assert single.shape == (16, 10) and torch.equal(single, batch[0])


def test_bad_observations_are_clear_errors(policy):
    obs = _obs_dict(2)
    with pytest.raises(ValueError, match="lacks key 'keypoints'"):
        policy.predict_action({k: v for k, v in obs.items() if k != "keypoints"})
    with pytest.raises(ValueError, match="'keypoints' has shape"):
        policy.predict_action({**obs, "keypoints": np.zeros((2, 2, K + 1, 3), np.float32)})


def test_postprocess_orthonormalises_clips_and_refuses_nan(policy):
    raw = torch.randn(3, 16, 10)
    raw[..., :3] *= 5
    raw[..., 9] = torch.linspace(-0.2, 0.3, 16)
    out = policy.postprocess(raw)
    assert out[..., :3].abs().max() <= POSITION_BOUND and out[..., 9].min() >= 0 and out[..., 9].max() <= MAX_WIDTH
    check_action_values(out.double().numpy())
    raw[0, 0, 0] = float("nan")
    with pytest.raises(RuntimeError, match="non-finite"):
        policy.postprocess(raw)


def test_orthonormalize_rot6d():
    R = torch.linalg.qr(torch.randn(4, 3, 3)).Q
    d6 = torch.cat([R[..., 0], R[..., 1]], -1)
    out, bad = orthonormalize_rot6d(d6 * 3.0 + 0.01 * torch.randn(4, 6))
    assert not bad.any() and torch.allclose(out, d6, atol=0.05)
    exact, _ = orthonormalize_rot6d(d6)
    assert torch.allclose(exact, d6, atol=1e-6)
    degenerate = torch.tensor([[0.0, 0, 0, 0, 1, 0], [1.0, 0, 0, 2, 0, 0]])
    out, bad = orthonormalize_rot6d(degenerate)
    assert bad.tolist() == [True, True] and torch.equal(out, torch.tensor([[1.0, 0, 0, 0, 1, 0]] * 2))


def test_guidance_hooks(policy):
    obs = _obs_dict(3)
    seed = 5
    plain = policy.predict_action(obs, torch.Generator().manual_seed(seed))
    calls = []

    def identity(k, alpha_bar, x, unnormalize):
        calls.append((k, alpha_bar, x.requires_grad))
        return x

    same = policy.predict_action(obs, torch.Generator().manual_seed(seed), guidance=identity)
    assert torch.equal(same, plain)  # a guidance that does nothing is exactly DP
    sched = policy.sample_scheduler
    assert [k for k, _, _ in calls] == [int(t) for t in sched.timesteps] and len(calls) == 16
    assert all(a == pytest.approx(float(sched.alphas_cumprod[k])) for k, a, _ in calls)
    assert not any(g for _, _, g in calls)  # detached
    assert torch.equal(policy.predict_action(obs, torch.Generator().manual_seed(seed),
                                             x0_guidance=lambda k, a, x0, u: x0), plain)

    # a hook can take gradients through unnormalize although the network runs without them
    grads = []

    def push_up(k, alpha_bar, x, unnormalize):
        x = x.clone().requires_grad_(True)
        cost = -unnormalize(x)[..., 2].sum()  # wants higher z
        (g,) = torch.autograd.grad(cost, x)
        grads.append(g)
        g[..., 9] = 0.0  # the gripper width is not guided
        return x.detach() - 0.5 * alpha_bar * g

    up = policy.predict_action(obs, torch.Generator().manual_seed(seed), guidance=push_up)
    assert len(grads) == 16
    assert torch.allclose(grads[0][..., 2], -1 / policy.action_normalizer.scale[2].expand(3, 16))
    assert (up[..., 2] - plain[..., 2]).mean() > 0
    x0_up = policy.predict_action(obs, torch.Generator().manual_seed(seed),
                                  x0_guidance=lambda k, a, x0, u: x0 + torch.tensor([0, 0, 0.3] + [0] * 7))
    assert (x0_up[..., 2] - plain[..., 2]).mean() > 0

    with pytest.raises(ValueError, match="guidance must return a tensor of shape"):
        policy.predict_action(obs, guidance=lambda k, a, x, u: x[:1])
