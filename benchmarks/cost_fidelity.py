"""How well each embodiment's tracking cost predicts what the robot then does.

States along DP episodes (``--episodes`` per task from ``--seed``; the state before every
``--every``-th env step, at most ``--states`` per episode), per embodiment, task and anchor. At
each state ``--samples`` DP samples and as many EADP samples (Algorithm 1 with the release's
clip, lambda ``--scale``) from the same initial noise; each sample's predicted cost per knot
(``UmiEnv.tracking_cost_knots``: the knots are the waypoints, 0.1 s apart), then the sample
executed for one env step (8 waypoints, 0.8 s) from a copy of the env, the tcp recorded at
each waypoint. The realized cost is the cost's own weights (``Embodiment.knot_weights``) on
the executed tcp's error to the reference at those waypoints; the realized error is that
error's mean position norm. Both are compared with the predicted cost of the same knots.

Each state has a phase, read from MuJoCo's contacts: ``contact`` (the robot, or an object it
holds, touches the scene), ``carrying`` (it holds an object between two of its bodies that
touches nothing else), or ``free`` (no contact).

Printed per embodiment, anchor and phase (and all phases together): the states; the median
over states of the within-state Spearman rank correlation of the predicted cost against the
realized cost and against the realized error (over the state's 2 x ``--samples`` samples);
the realized / predicted cost (median over samples); EADP / DP (ratio of the state means,
geometric mean over states) of the predicted cost, the realized cost and the realized error;
and the share of the predicted reduction that survives execution, ``(1 - realized ratio) /
(1 - predicted ratio)``, in cost and in error.

The default seeds (3000-) are ones no choice of the suite's and no test uses (validation
2000-2099, the leaderboard's 1000-1029)::

    python benchmarks/cost_fidelity.py [--embodiments UR10e,UAM,UAMDisturbed] [--tasks PegInHole,PickAndPlace]
        [--anchors measured,commanded] [--episodes 2] [--every 3] [--states 4] [--samples 8] [--scale 1.5]
        [--seed 3000] [--cost-config horizon=16,dt=0.1,input_block=2] [--json FILE]

``--cost-config`` builds the UAMs with that cost configuration (``MPCConfig`` fields; the rest
the default's), to measure what a change of the cost's MPC buys. ``--predictor closed-loop``
(UAMs only; a measurement, with no gradient) replaces the predicted cost by the one of the
50 Hz controller itself run in closed loop on the UAM's model over the executed step: the
compiled tick (``mpc_kernels.tick``, the stage-wise solve from the last active set) on the
model's state, its command rounded and clipped as ``UAM.control`` does, the model stepped by
RK4 (``model_kernels.rk4``), and the cost's weights on the modelled tcp's error at the
waypoints. EADP's samples are guided by the embodiment's own cost either way.

``--model-error`` (UAMs only) also measures the model itself on each state's DP samples: the
commands the controller sent in the executed step replayed open loop on the UAM's model from
the same state, and the 50 Hz controller run in closed loop on the model; printed, the median
over states of the modelled tcp's distance from the executed one at 0.1, 0.4 and 0.8 s, beside
the executed tcp's distance from the reference; and the same open-loop replay for a step that
holds the pose (every waypoint the current one; the whole-body MPC may still move the arm).
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import time
import warnings

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from scipy.stats import spearmanr  # noqa: E402

import umiable_bench  # noqa: E402,F401
from umiable_bench import geometry as geo  # noqa: E402
from umiable_bench.baselines.policy import load_policy  # noqa: E402

PHASES = ("free", "contact", "carrying")


def phase(env) -> str:
    """The state's phase from MuJoCo's contacts (module doc). The robot is every body under the
    tcp's root body; an object is held when two of the robot's bodies touch it."""
    u = env.unwrapped
    m, d = u.model, u.data
    root = m.body_rootid[m.site_bodyid[u.gripper.tcp_site]]
    robot = m.body_rootid == root
    touched: dict[int, set[int]] = {}
    pairs = []
    for c in d.contact[:d.ncon]:
        b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
        if robot[b1] != robot[b2]:
            mine, other = (b1, b2) if robot[b1] else (b2, b1)
            touched.setdefault(int(m.body_rootid[other]), set()).add(int(mine))
        pairs.append((int(b1), int(b2)))
    held = {o for o, bodies in touched.items() if len(bodies) >= 2 and o != 0}
    ours = robot.copy()
    for o in held:
        ours |= m.body_rootid == o
    if any(ours[b1] != ours[b2] for b1, b2 in pairs):
        return "contact"
    return "carrying" if held else "free"


def closed_loop_knots(env, actions: np.ndarray, waypoints: int = 8, commands: list | None = None,
                      poses: list | None = None, states: list | None = None) -> np.ndarray:
    """The cost per waypoint ``(B, waypoints)`` of the UAM's 50 Hz controller run in closed loop
    on its own model (module doc) over each action's reference, as ``step`` builds it. With
    ``commands`` (per action, the commands of each tick) those are replayed open loop instead;
    ``poses`` (a list) collects each action's modelled tcp positions at the waypoints, ``states``
    its modelled states there."""
    from umiable_bench.embodiments.kinematics_kernels import chain_fk_jacobian, compose
    from umiable_bench.embodiments.uam import model_kernels, mpc_kernels
    from umiable_bench.reference import CONTROL_DT, POLICY_DT, Reference

    u = env.unwrapped
    emb, d = u.embodiment, u.data
    cfg = emb.control_config
    s0 = emb.measured_state(d).flat()[0]
    T_now = u.anchor_pose()
    w = emb.knot_weights
    ticks = int(round(POLICY_DT / CONTROL_DT))
    nth = len(emb.theta_ref)
    a_, Ra, Ja, p_ee, R_ee, R = np.empty(3), np.empty((3, 3)), np.empty((6, nth)), np.empty(3), np.empty((3, 3)), \
        np.empty((3, 3))
    # the controller's own tick and command (mpc_kernels.tick_command, as UAM.control runs it),
    # written to a scratch control vector: the wrench's six inputs, then the arm's
    cmd_out, act_wrench, act_arm = np.empty(10), np.arange(6), np.arange(6, 10)
    p_buf, R_buf = np.empty((cfg.horizon, 3)), np.empty((cfg.horizon, 3, 3))
    out = np.empty((actions.shape[0], waypoints))
    for b, act in enumerate(actions):
        ref = Reference.from_action(T_now, u.validate_action(act), emb.gripper.width(d))
        s, nxt = s0.copy(), np.empty_like(s0)
        active = np.zeros((cfg.n_inputs, 10), np.int64)
        u_bar, du, u_seq = np.empty(10), np.empty((cfg.n_inputs, 10)), np.empty((cfg.n_inputs, 10))
        u_prev = None
        tcp, at = [], []
        for i in range(waypoints * ticks):
            emb.dyn.set_configuration(s[18:18 + nth])
            dyn = emb.dyn.kernel_params()
            if commands is not None:
                if i >= len(commands[b]):
                    break
                cmd = commands[b][i]
            elif mpc_kernels.tick_command(s, emb.theta_ref, emb.arm.chain, dyn, emb._tick_config, ref.grid_positions,
                                          ref.grid_rotations, *ref.grid_knots(i * CONTROL_DT, cfg.dt), p_buf, R_buf,
                                          active, u_bar, du, u_seq, cmd_out, act_wrench, act_arm) == 0:
                cmd = cmd_out.copy()
            else:  # no solution: hold the last command (UAM.control shifts its last plan)
                active[:] = 0
                cmd = u_prev if u_prev is not None else np.clip(u_bar, emb.u_lb, emb.u_ub)
            u_prev = cmd
            model_kernels.rk4(s, cmd, CONTROL_DT, emb.dyn.substeps(CONTROL_DT), dyn, nxt)
            s[:] = nxt
            if (i + 1) % ticks == 0:
                k = (i + 1) // ticks - 1
                chain_fk_jacobian(s[18:18 + nth], emb.arm.chain, a_, Ra, Ja)
                R[:] = s[3:12].reshape(3, 3)
                compose(R, s[:3], Ra, a_, R_ee, p_ee)
                pr, Rr = ref.pose_at((k + 1) * POLICY_DT)
                e_p, e_r = p_ee - pr, geo.rotation_error(R_ee, Rr)
                out[b, k] = np.sum(w[:3] * e_p ** 2) + np.sum(w[3:] * e_r ** 2)
                tcp.append(p_ee.copy())
                at.append(s.copy())
        if poses is not None:
            poses.append(np.array(tcp))
        if states is not None:
            states.append(np.array(at))
    return out


def model_errors(env, actions: np.ndarray) -> dict:
    """The model's tcp against the executed one (``--model-error``, module doc), per action:
    distances (m) at each executed waypoint, open loop under the executed commands and in
    closed loop, the executed tcp's distance from the reference, and, open loop, the airframe's
    attitude error (rad) and the arm's largest joint error (rad) there."""
    from umiable_bench.reference import CONTROL_DT, POLICY_DT

    ticks = int(round(POLICY_DT / CONTROL_DT))
    commands, executed, to_ref, plant = [], [], [], []
    for a in actions:
        e = copy.deepcopy(env)
        e.unwrapped.record_frames = True
        emb = e.unwrapped.embodiment
        sent, after, control, physics = [], [], emb.control, emb.physics_step

        def recording(model, data, ref, t, control=control, sent=sent, emb=emb):
            status = control(model, data, ref, t)
            sent.append(np.concatenate([data.ctrl[emb.act_wrench], data.ctrl[emb.act_arm]]))
            return status

        def stepping(model, data, nstep, physics=physics, after=after, emb=emb):
            physics(model, data, nstep)
            after.append(emb.measured_state(data).flat()[0])

        emb.control, emb.physics_step = recording, stepping
        *_, info = e.step(a)
        frames = info.get("frames", [])
        commands.append(sent)
        executed.append(np.array([f["ee_pose_world"][:3, 3] for f in frames]))
        to_ref.append(np.linalg.norm(knot_errors(frames)[0], axis=1) if frames else np.zeros(0))
        plant.append(np.array(after[ticks - 1::ticks][:len(frames)]))
    open_loop, closed, modelled = [], [], []
    closed_loop_knots(env, actions, commands=commands, poses=open_loop, states=modelled)
    closed_loop_knots(env, actions, poses=closed)

    def dist(model_tcp):
        return [np.linalg.norm(m[:len(x)] - x[:len(m)], axis=1) for m, x in zip(model_tcp, executed)]

    attitude, joints = [], []
    for m, x in zip(modelled, plant):
        k = min(len(m), len(x))
        R_m, R_x = m[:k, 3:12].reshape(k, 3, 3), x[:k, 3:12].reshape(k, 3, 3)
        attitude.append(np.linalg.norm(geo.so3_log(np.swapaxes(R_x, 1, 2) @ R_m), axis=1))
        joints.append(np.abs(m[:k, 18:22] - x[:k, 18:22]).max(axis=1))
    return {"open_loop": dist(open_loop), "closed_loop": dist(closed), "to_reference": to_ref,
            "attitude": attitude, "joints": joints}


def knot_errors(frames: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Per executed waypoint: the tcp's position error to the reference ``(K, 3)`` and its
    rotation error ``e_R(R, R_ref)`` ``(K, 3)`` (the costs' own rotation error)."""
    T = np.array([f["ee_pose_world"] for f in frames])
    T_ref = np.array([f["ref_pose_world"] for f in frames])
    return T[:, :3, 3] - T_ref[:, :3, 3], geo.rotation_error(T[:, :3, :3], T_ref[:, :3, :3])


def state_figures(env, obs, dp, eadp, samples: int, noise_seed: int, predictor: str = "cost",
                  model_error: bool = False) -> dict | None:
    """One state's samples: predicted and realized cost and error per sample, DP then EADP."""
    u = env.unwrapped
    w = u.embodiment.knot_weights
    batched = {k: np.repeat(np.asarray(v)[None], samples, 0) for k, v in obs.items()}
    noise = torch.randn((samples, 16, 10), generator=torch.Generator().manual_seed(noise_seed))
    rows = []
    for policy in (dp, eadp):
        a = policy.sample(batched, [env], rows_per_env=samples, initial_noise=noise,
                          generators=[torch.Generator().manual_seed(noise_seed + 1)])
        a = a.detach().to(torch.float64).numpy()
        predicted = u.tracking_cost_knots(a) if predictor == "cost" else closed_loop_knots(env, a)
        for b in range(samples):
            e = copy.deepcopy(env)
            e.unwrapped.record_frames = True
            *_, info = e.step(a[b])
            frames = info.get("frames", [])
            if not frames:
                return None  # the step ended before its first waypoint (a failure)
            dp_err, dr_err = knot_errors(frames)
            k = len(frames)
            realized = float(np.sum(w[:3] * dp_err ** 2) + np.sum(w[3:] * dr_err ** 2))
            rows.append((float(predicted[b, :k].sum()), realized, float(np.linalg.norm(dp_err, axis=1).mean())))
        if model_error and policy is dp:
            hold = np.zeros((1, 16, 10))
            hold[0, :, 3] = hold[0, :, 7] = 1.0
            hold[0, :, 9] = u.gripper.width(u.data)
            model = {}
            for name, acts in (("", a), ("hold_", hold)):  # the DP samples, then a step that holds the pose (waypoints)
                me = model_errors(env, acts)
                model.update({name + k: [float(np.mean([v[j] for v in me[k] if len(v) > j] or [np.nan]))
                                         for j in (0, 3, 7)] for k in me})
    r = np.array(rows)
    out = {"predicted": r[:, 0].tolist(), "realized": r[:, 1].tolist(), "error": r[:, 2].tolist()}
    if model_error:
        out["model"] = model
    return out


def cost_config(text: str | None):
    """``--cost-config``'s ``MPCConfig`` (None: the default)."""
    if not text:
        return None
    import dataclasses

    from umiable_bench.embodiments.uam.robot import COST_CONFIG

    types = {f.name: f.type for f in dataclasses.fields(COST_CONFIG)}
    fields = {}
    for item in text.split(","):
        name, _, value = item.partition("=")
        if name not in types:
            raise ValueError(f"--cost-config: {name!r} is not an MPCConfig field ({', '.join(types)})")
        try:
            fields[name] = int(value) if types[name] in ("int", int) else float(value)
        except ValueError:
            raise ValueError(f"--cost-config: {name}={value!r} is not a number") from None
    return dataclasses.replace(COST_CONFIG, **fields)


def make_env(task: str, embodiment: str, anchor: str, config):
    """The env, its UAM built with the cost configuration ``config`` where one is given."""
    if config is None or not embodiment.startswith("UAM"):
        return gym.make(f"umiable/{task}-{embodiment}-v0", anchor=anchor)
    from umiable_bench.env import UmiEnv
    from umiable_bench.registry import make_embodiment

    return UmiEnv(task, make_embodiment(embodiment, cost_config=config), anchor=anchor)


def collect(task: str, embodiment: str, anchor: str, args, dp, eadp) -> list[dict]:
    """Every state's figures for one task x embodiment x anchor."""
    out = []
    for seed in range(args.seed, args.seed + args.episodes):
        env = make_env(task, embodiment, anchor, args.config)
        obs, _ = env.reset(seed=seed)
        g = torch.Generator().manual_seed(seed)
        n = 0
        for step in range(env.unwrapped.max_episode_steps):
            if step % args.every == args.every - 1 and n < args.states:
                fig = state_figures(env, obs, dp, eadp, args.samples, 100 * seed + step, args.predictor,
                                    args.model_error)
                if fig is not None:
                    out.append({"task": task, "seed": seed, "step": step, "phase": phase(env), **fig})
                    n += 1
            if n >= args.states:
                break
            obs, _, term, trunc, _ = env.step(dp.act(obs, env, generator=g))
            if term or trunc:
                break
    return out


def _spearman(x, y) -> float:
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    return float(spearmanr(x, y).statistic)


def summary(states: list[dict], samples: int) -> dict:
    """The printed figures (module doc) of a set of states."""
    rho_c, rho_e, ratio, pc, rc, re = [], [], [], [], [], []
    for s in states:
        p, r, e = (np.array(s[k]) for k in ("predicted", "realized", "error"))
        rho_c.append(_spearman(p, r))
        rho_e.append(_spearman(p, e))
        ratio += (r / np.maximum(p, 1e-12)).tolist()
        half = slice(0, samples), slice(samples, 2 * samples)
        pc.append(p[half[1]].mean() / max(p[half[0]].mean(), 1e-12))
        rc.append(r[half[1]].mean() / max(r[half[0]].mean(), 1e-12))
        re.append(e[half[1]].mean() / max(e[half[0]].mean(), 1e-12))

    def geo_mean(x):
        return float(np.exp(np.mean(np.log(np.maximum(x, 1e-12)))))

    out = {"states": len(states), "spearman_cost": float(np.nanmedian(rho_c)) if states else float("nan"),
           "spearman_error": float(np.nanmedian(rho_e)) if states else float("nan"),
           "realized_over_predicted": float(np.median(ratio)) if ratio else float("nan")}
    if states:
        out.update(eadp_dp_predicted=geo_mean(pc), eadp_dp_realized=geo_mean(rc), eadp_dp_error=geo_mean(re))
        reduction = 1.0 - out["eadp_dp_predicted"]
        out["kept_cost"] = (1.0 - out["eadp_dp_realized"]) / reduction if abs(reduction) > 1e-9 else float("nan")
        out["kept_error"] = (1.0 - out["eadp_dp_error"]) / reduction if abs(reduction) > 1e-9 else float("nan")
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--embodiments", default="UR10e,UAM,UAMDisturbed")
    ap.add_argument("--tasks", default="PegInHole,PickAndPlace")
    ap.add_argument("--anchors", default="measured,commanded")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--every", type=int, default=3)
    ap.add_argument("--states", type=int, default=4, help="at most this many states per episode")
    ap.add_argument("--samples", type=int, default=8, help="DP samples per state (and as many EADP)")
    ap.add_argument("--scale", type=float, default=1.5, help="EADP's lambda")
    ap.add_argument("--seed", type=int, default=3000)
    ap.add_argument("--cost-config", help="the UAMs' cost MPCConfig fields, e.g. input_block=1 (default: theirs)")
    ap.add_argument("--predictor", default="cost", choices=["cost", "closed-loop"],
                    help="what predicts (module doc); closed-loop: the UAMs only")
    ap.add_argument("--model-error", action="store_true", help="also the UAM model's own error (module doc)")
    ap.add_argument("--json", help="write every state's figures and the summaries here")
    args = ap.parse_args(argv)
    for name in ("episodes", "every", "states", "samples"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be at least 1, got {getattr(args, name)}")
    if not np.isfinite(args.scale) or args.scale < 0:
        ap.error(f"--scale must be a finite number >= 0, got {args.scale}")
    try:
        args.config = cost_config(args.cost_config)
    except ValueError as e:
        ap.error(str(e))
    for flag, on in (("--predictor closed-loop", args.predictor == "closed-loop"), ("--model-error", args.model_error)):
        if on and any(not e.startswith("UAM") for e in args.embodiments.split(",")):
            ap.error(f"{flag} is for the UAMs only, got --embodiments {args.embodiments}")
    torch.set_num_threads(1)
    warnings.simplefilter("ignore", RuntimeWarning)
    result = {"args": {k: v for k, v in vars(args).items() if k != "config"}, "cells": []}
    header = (f"{'embodiment':13s} {'anchor':9s} {'phase':8s} {'states':>6s} {'rho(c)':>7s} {'rho(e)':>7s} "
              f"{'real/pred':>9s} {'E/D pred':>8s} {'E/D real':>8s} {'E/D err':>8s} {'kept c':>7s} {'kept e':>7s}")
    print(header)
    for emb in args.embodiments.split(","):
        for anchor in args.anchors.split(","):
            t0 = time.perf_counter()
            states = []
            for task in args.tasks.split(","):
                dp = load_policy(task, "dp")
                eadp = load_policy(task, "eadp", guidance_scale=args.scale)
                states += collect(task, emb, anchor, args, dp, eadp)
            for ph in ("all", *PHASES):
                sel = [s for s in states if ph in ("all", s["phase"])]
                s = summary(sel, args.samples)
                result["cells"].append({"embodiment": emb, "anchor": anchor, "phase": ph, **s})
                if not sel:
                    print(f"{emb:13s} {anchor:9s} {ph:8s} {0:6d}")
                    continue
                print(f"{emb:13s} {anchor:9s} {ph:8s} {s['states']:6d} {s['spearman_cost']:7.2f} "
                      f"{s['spearman_error']:7.2f} {s['realized_over_predicted']:9.2f} {s['eadp_dp_predicted']:8.2f} "
                      f"{s['eadp_dp_realized']:8.2f} {s['eadp_dp_error']:8.2f} {s['kept_cost']:7.2f} "
                      f"{s['kept_error']:7.2f}")
            if args.model_error and states:
                for ph in ("all", *PHASES):
                    sel = [s["model"] for s in states if ph in ("all", s["phase"])]
                    if sel:
                        med = {k: np.nanmedian([m[k] for m in sel], axis=0) * 1e3 for k in sel[0]}

                        def f(k):
                            return "/".join(f"{v:.1f}" for v in med[k])
                        print(f"  model, {ph:8s} ({len(sel)} states), at 0.1 / 0.4 / 0.8 s, the modelled tcp off the "
                              f"executed: open loop under the executed commands {f('open_loop')} mm (airframe "
                              f"attitude {f('attitude')} mrad, arm joints {f('joints')} mrad), closed loop "
                              f"{f('closed_loop')} mm; the executed tcp off the reference {f('to_reference')} mm; "
                              f"holding the pose, open loop {f('hold_open_loop')} mm (attitude {f('hold_attitude')} "
                              f"mrad)")
            result.setdefault("states", []).extend({"embodiment": emb, "anchor": anchor, **s} for s in states)
            print(f"  ({emb}, {anchor}: {len(states)} states in {time.perf_counter() - t0:.0f} s)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f)


if __name__ == "__main__":
    main()
