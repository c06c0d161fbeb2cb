"""load_policy and the dp/eadp agents: checkpoints (shipped, given, other task), bad
observations, the registry, per-episode seeding, batched calls, the leaderboard's names."""
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

from umiable_bench import agent as agent_mod
from umiable_bench.agent import make_agent, run_episode
from umiable_bench.baselines import load_policy
from umiable_bench.baselines import policy as policy_mod
from umiable_bench.baselines.checkpoint import FORMAT, FORMAT_VERSION, CheckpointError, save_checkpoint
from umiable_bench.baselines.dataset import fit_normalizers, obs_shapes
from umiable_bench.baselines.diffusion import DiffusionPolicy, PolicyConfig

torch.set_num_threads(1)
TASK = "PegInHole"  # 4 keypoints


def tiny_policy(task: str = TASK, n_keypoints: int = 4, seed: int = 0) -> DiffusionPolicy:
    """Random weights, normalisers fitted on plausible synthetic data."""
    torch.manual_seed(seed)
    shapes = obs_shapes(n_keypoints)
    D = 10 + 3 * n_keypoints
    obs = torch.randn(200, D) * 0.1
    act = torch.randn(200, 16, 10) * 0.05
    act[..., 9] = torch.rand(200, 16) * 0.08
    cfg = PolicyConfig(task=task, obs_shapes=shapes, down_dims=(8, 16), diffusion_step_embed_dim=16)
    return DiffusionPolicy(cfg, fit_normalizers(obs, act, shapes)).eval()


def write_checkpoint(path, policy: DiffusionPolicy):
    """An exported ("policy" kind) checkpoint of ``policy``, as ``export_checkpoint`` writes."""
    return save_checkpoint(path, {
        "format": FORMAT, "format_version": FORMAT_VERSION, "kind": "policy",
        "config": policy.config.to_dict(),
        "normalizer": {k: {n: t.clone() for n, t in v.state_dict().items()} for k, v in policy.normalizers().items()},
        "ema": {k: v.clone() for k, v in policy.unet.state_dict().items()},
        "step": 0, "code_version": {"version": "test"}, "dataset": {"path": "synthetic"}})


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return write_checkpoint(tmp_path_factory.mktemp("ckpt") / "peg.pt", tiny_policy())


@pytest.fixture(scope="module")
def oracle():
    return gym.make(f"umiable/{TASK}-Oracle-v0")


def test_importing_the_package_is_light():
    code = "import sys, umiable_bench, umiable_bench.baselines as b; b.load_policy; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_load_policy_acts_with_the_given_checkpoint(ckpt, oracle):
    obs, _ = oracle.reset(seed=0)
    for method in ("dp", "eadp"):
        p = load_policy(TASK, method, checkpoint=ckpt)
        assert isinstance(p, policy_mod.Policy) and p.task == TASK and p.method == method
        a = p.act(obs, oracle, generator=torch.Generator().manual_seed(0))
        assert isinstance(a, np.ndarray) and a.shape == (16, 10) and np.isfinite(a).all()
        oracle.unwrapped.validate_action(a)
    assert load_policy(TASK, "eadp", checkpoint=ckpt).guidance_scale == 1.5  # the paper's lambda
    assert load_policy(TASK, "dp", checkpoint=ckpt).guidance_scale == 0.0
    p = load_policy(TASK, "eadp", 0.5, "frozen", ckpt, mode="x0")
    assert (p.guidance_scale, p.gradient, p.mode) == (0.5, "frozen", "x0")


def test_the_package_s_load_policy_is_the_agents_defaults_and_all(ckpt):
    """``umiable_bench.baselines.load_policy`` is the policy module's, its defaults included:
    its own copy of the signature once defaulted to the exact gradient where the agent takes
    ``auto`` (frozen on the UR10e), so the README's API block differed from ``--agent eadp``."""
    import umiable_bench.baselines as pkg

    a, b = pkg.load_policy(TASK, "eadp", checkpoint=ckpt), load_policy(TASK, "eadp", checkpoint=ckpt)
    assert (a.gradient, a.mode, a.guidance_scale) == (b.gradient, b.mode, b.guidance_scale) == ("auto", b.mode, 1.5)
    assert pkg.load_policy(TASK, "eadp", 0.5, "frozen", ckpt, mode="x0").mode == "x0"


def test_bad_checkpoints_tasks_and_methods_are_clear_errors(ckpt, tmp_path, monkeypatch):
    with pytest.raises(CheckpointError, match="trained for task 'PegInHole', not 'PickAndPlace'"):
        load_policy("PickAndPlace", checkpoint=ckpt)
    with pytest.raises(ValueError, match="unknown task 'Nope'"):
        load_policy("Nope", checkpoint=ckpt)
    with pytest.raises(ValueError, match="method 'ddim' is not one of"):
        load_policy(TASK, "ddim", checkpoint=ckpt)
    with pytest.raises(ValueError, match=r"guidance gradient 'fast' is not one of \('auto', 'exact', 'frozen'\)"):
        load_policy(TASK, "eadp", gradient="fast", checkpoint=ckpt)
    with pytest.raises(ValueError, match="guidance mode 'noise'"):
        load_policy(TASK, "eadp", mode="noise", checkpoint=ckpt)
    with pytest.raises(ValueError, match="guidance_scale must be"):
        load_policy(TASK, "eadp", guidance_scale=-1.0, checkpoint=ckpt)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_policy(TASK, checkpoint=tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_policy(TASK, checkpoint=tmp_path / "junk.pt")
    # no checkpoint given: the shipped one, and a clear error where there is none
    monkeypatch.setattr(policy_mod, "CHECKPOINT_DIR", tmp_path / "none")
    with pytest.raises(FileNotFoundError, match="no shipped checkpoint for PegInHole .*umiable train"):
        load_policy(TASK)
    shipped = tmp_path / "none"
    shipped.mkdir()
    write_checkpoint(shipped / "PegInHole.pt", tiny_policy())
    assert load_policy(TASK).source == str(shipped / "PegInHole.pt")


def test_an_env_of_another_task_and_bad_observations_are_clear_errors(ckpt, oracle):
    p = load_policy(TASK, checkpoint=ckpt)
    other = gym.make("umiable/RotateValve-Oracle-v0")
    o2, _ = other.reset(seed=0)
    with pytest.raises(ValueError, match="trained for task 'PegInHole'.*the env runs 'RotateValve'"):
        p.act(o2, other)
    obs, _ = oracle.reset(seed=0)
    with pytest.raises(ValueError, match="lacks key 'keypoints'"):
        p.act({k: v for k, v in obs.items() if k != "keypoints"}, oracle)
    with pytest.raises(ValueError, match=r"'ee_pos' has shape \(2, 4\)"):
        p.act({**obs, "ee_pos": np.zeros((2, 4), np.float32)}, oracle)
    with pytest.raises(ValueError, match="'keypoints' has shape"):
        p.act({**obs, "keypoints": np.zeros((2, 3, 3), np.float32)}, oracle)  # another task's keypoints
    with pytest.raises(ValueError, match="holds NaN"):
        p.act({**obs, "gripper_width": np.full((2, 1), np.nan, np.float32)}, oracle)
    with pytest.raises(ValueError, match="dict of arrays"):
        p.act(np.zeros(3), oracle)
    with pytest.raises(ValueError, match="2 observations for 1 envs"):
        p.act_batch([obs, obs], [oracle])


def test_agents_are_registered_and_made_by_name(ckpt):
    names = agent_mod.agent_names()
    assert names[0] == "replay" and {"dp", "eadp"} <= set(names)
    dp = make_agent("dp", checkpoint=ckpt)
    assert isinstance(dp, policy_mod.DPAgent) and dp.name == "dp"
    ea = make_agent("eadp", guidance_scale=0.7, gradient="frozen", checkpoint=str(ckpt))
    assert isinstance(ea, policy_mod.EADPAgent) and (ea.guidance_scale, ea.gradient) == (0.7, "frozen")
    with pytest.raises(ValueError, match="guidance gradient .approximate. is not one of"):
        make_agent("eadp", gradient="approximate")
    # another task's env: the given checkpoint is refused when the episode starts
    env = gym.make("umiable/RotateValve-Oracle-v0")
    env.reset(seed=0)
    with pytest.raises(CheckpointError, match="not 'RotateValve'"):
        dp.reset(env, 0)


def test_an_episode_is_a_function_of_its_seed(ckpt, oracle):
    def actions(agent, seed):
        out = []
        act = agent.act

        def spy(obs, env):
            a = act(obs, env)
            out.append(a)
            return a
        agent.act = spy
        r = run_episode(oracle, agent, seed=seed, max_steps=3)
        return r, np.stack(out)

    agent = make_agent("dp", checkpoint=ckpt)
    r1, a1 = actions(agent, 5)
    r2, a2 = actions(make_agent("dp", checkpoint=ckpt), 5)
    _, a3 = actions(agent, 6)
    assert r1.steps == 3 and np.array_equal(a1, a2) and not np.allclose(a1, a3)
    import hashlib

    sha = hashlib.sha256(open(ckpt, "rb").read()).hexdigest()[:12]
    assert r1.extras == {"method": "dp", "guidance_scale": 0.0, "checkpoint_sha": sha}  # which weights, in the record
    _, again = actions(agent, 5)  # the same agent, reset again: the same episode
    assert np.array_equal(a1, again)
    fresh = make_agent("dp", checkpoint=ckpt)
    with pytest.raises(RuntimeError, match="before reset"):
        fresh.act(oracle.reset(seed=0)[0], oracle)


def test_load_policy_seeded_as_the_readme_says_gives_the_agents_episode(ckpt, oracle):
    """README: a generator per episode, seeded with its seed after reset, passed to every
    call: the dp agent's actions of that episode (the same code path, so bit for bit)."""
    agent = make_agent("dp", checkpoint=ckpt)
    obs, _ = oracle.reset(seed=7)
    agent.reset(oracle, 7)
    ours = agent.act(obs, oracle)
    policy = load_policy(TASK, "dp", checkpoint=ckpt)
    obs, _ = oracle.reset(seed=7)
    g = torch.Generator().manual_seed(7)
    first = policy.act(obs, oracle, generator=g)
    assert np.array_equal(first, ours)
    assert not np.array_equal(policy.act(obs, oracle, generator=g), first)  # the episode's next draw


def test_act_batch_is_one_network_call_and_each_env_keeps_its_seed(ckpt, monkeypatch):
    envs = [gym.make(f"umiable/{TASK}-Oracle-v0") for _ in range(3)]
    obs = [e.reset(seed=s)[0] for s, e in enumerate(envs)]
    agent = make_agent("dp", checkpoint=ckpt)
    for s, e in enumerate(envs):
        agent.reset(e, s)
    policy = agent.policy_for(envs[0])
    calls = []
    net = type(policy.dp.denoiser())  # the sampler's network (compiled by default)
    real = net.__call__
    monkeypatch.setattr(net, "__call__", lambda self, x, *a: calls.append(x.shape[0]) or real(self, x, *a))
    batch = agent.act_batch(obs, envs)
    monkeypatch.undo()
    assert batch.shape == (3, 16, 10) and calls == [3] * policy.dp.config.num_inference_steps
    single = make_agent("dp", checkpoint=ckpt)
    for s, e in enumerate(envs):
        single.reset(e, s)
    one_by_one = np.stack([single.act(o, e) for o, e in zip(obs, envs)])
    # the same noise per env; float32 convolutions round differently at another batch size, and
    # 16 DDIM steps carry it (7e-5 measured here); noise crossed between envs moves actions by 0.1
    np.testing.assert_allclose(batch, one_by_one, atol=1e-2)


def test_eadp_agent_reports_its_settings_and_guidance_counters(ckpt):
    env = gym.make(f"umiable/{TASK}-UAM-v0")
    agent = make_agent("eadp", guidance_scale=1.0, checkpoint=ckpt)
    r = run_episode(env, agent, seed=0, max_steps=1)
    ex = r.extras
    assert ex["method"] == "eadp" and ex["guidance_scale"] == 1.0 and ex["guidance_gradient"] == "exact"
    assert ex["guidance_mode"] == "clipped" and ex["guidance_steps"] == 16
    assert (ex["guidance_clip_pos"], ex["guidance_clip_rot"]) == (0.05, 0.005) and "guided_steps" not in ex
    assert ex["guidance_skipped_nonfinite"] == 0 and ex["guidance_skipped_error"] == 0
    # lambda 0: the agent's episode is exactly the dp agent's
    dp_agent, zero = make_agent("dp", checkpoint=ckpt), make_agent("eadp", guidance_scale=0.0, checkpoint=ckpt)
    obs, _ = env.reset(seed=1)
    dp_agent.reset(env, 1)
    zero.reset(env, 1)
    assert np.array_equal(dp_agent.act(obs, env), zero.act(obs, env))
    assert zero.describe()["guidance_steps"] == 0
    # the refinement agent's lambda-0 control is not DP, and says so in its record
    control = make_agent("eadp_refine", guidance_scale=0.0, checkpoint=ckpt)
    dp_agent.reset(env, 1)
    control.reset(env, 1)
    assert not np.array_equal(dp_agent.act(obs, env), control.act(obs, env))
    assert control.describe()["guidance_mode"] == "refine" and control.describe()["guidance_steps"] == 0


def test_the_ranked_sampler_executes_its_cheapest_sample_and_is_dp_with_one(ckpt):
    """``dp_ranked``: with one sample, DP's actions bit for bit over an episode's first steps;
    with four, the sample of the four (drawn from the episode's generator, as a replay of the
    noise shows) that the env's tracking cost predicts cheapest; its record names its samples."""
    env = gym.make(f"umiable/{TASK}-UR10e-v0")
    dp, one = agent_mod.make_agent("dp", checkpoint=ckpt), agent_mod.make_agent("dp_ranked", samples=1, checkpoint=ckpt)
    for agent in (dp, one):
        obs, _ = env.reset(seed=3)
        agent.reset(env, 3)
        agent.acts = [agent.act(obs, env)]
        agent.acts.append(agent.act(env.step(agent.acts[0])[0], env))
    np.testing.assert_array_equal(np.array(dp.acts), np.array(one.acts))
    four = agent_mod.make_agent("dp_ranked", samples=4, checkpoint=ckpt)
    obs, _ = env.reset(seed=3)
    four.reset(env, 3)
    policy = four.policy_for(env)
    noise = torch.randn((4, 16, 10), generator=torch.Generator().manual_seed(3))
    rows = {k: np.repeat(np.asarray(v)[None], 4, axis=0) for k, v in obs.items()}
    cand = policy.sample(rows, [env], rows_per_env=4, initial_noise=noise).cpu().numpy()
    cost = env.unwrapped.tracking_cost_knots(cand.astype(np.float64)).sum(axis=1)
    assert np.ptp(cost) > 0
    np.testing.assert_array_equal(four.act(obs, env), cand[int(np.argmin(cost))])
    assert four.describe(env)["ranked_samples"] == 4 and four.describe(env)["method"] == "dp_ranked"
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match=f"samples must be an integer >= 1, got {bad!r}"):
            agent_mod.make_agent("dp_ranked", samples=bad)
