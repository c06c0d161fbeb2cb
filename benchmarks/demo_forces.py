"""How hard the demonstrator pushes: contact forces between the gripper and the task's props
while the scripted demonstration is replayed, against what a person's hand applies.

The demonstrations are made on the Oracle, whose gripper hangs on a mocap weld: it follows its
reference whatever it touches, with whatever force that takes. A person holding a UMI gripper
pushes with tens of newtons. For each embodiment of ``--embodiments`` and each seed, the
scripted demonstration of ``--task`` is replayed (the ``replay`` agent) and at every control
tick the normal force of every contact between a gripper geom and a geom that is not the
gripper's is summed (``mujoco.mj_contactForce``); printed: the episode's mean force while in
contact, its 95th percentile and largest, and the share of ticks over 50 N; then the same for
the push alone, the palm's and the camera housing's contacts (the fingers' squeeze on what
they hold, about 40 N, left out)::

    python benchmarks/demo_forces.py [--task OpenAndRetrieve] [--embodiments Oracle,Hand,UAM] [--seeds 5]
"""
from __future__ import annotations

import argparse

import numpy as np

HAND_FORCE = 50.0  # N: a firm push of a hand holding the gripper (tens of newtons)


def _figures(forces: list[float]) -> str:
    """Mean, 95th percentile and largest force over the ticks in contact, and the share over 50 N."""
    f = np.array([x for x in forces if x > 0])
    if f.size == 0:
        f = np.zeros(1)
    return f"{f.mean():8.1f} {np.percentile(f, 95):8.1f} {f.max():9.1f} {100 * np.mean(f > HAND_FORCE):6.0f}%"


def main(argv: list[str] | None = None) -> int:
    import umiable_bench  # noqa: F401
    from umiable_bench.embodiments.hand import contact_force  # (and registers Hand, the demonstrations' hand)
    from umiable_bench.agent import make_agent
    from umiable_bench.env import UmiEnv
    from umiable_bench.leaderboard.validate import VALIDATION_SEEDS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="OpenAndRetrieve")
    ap.add_argument("--embodiments", default="Oracle,Hand,UAM")
    ap.add_argument("--seeds", type=int, default=5)
    a = ap.parse_args(argv)
    print(f"{a.task}, the scripted demonstration replayed, validation seeds from {VALIDATION_SEEDS.start}: gripper "
          f"contact force (N) while in contact, per episode; share of contact ticks over {HAND_FORCE:g} N")
    cols = f"{'mean':>8} {'p95':>8} {'max':>9} {'>50 N':>7}"
    print(f"{'':<28} {'all contacts':^35}  {'the push (palm, housing)':^35}")
    print(f"{'embodiment':<13} {'seed':>5} {'success':>8} {cols}  {cols}")
    for emb in a.embodiments.split(","):
        for seed in range(VALIDATION_SEEDS.start, VALIDATION_SEEDS.start + a.seeds):
            env = UmiEnv(a.task, emb)
            agent = make_agent("replay")
            gripper = {int(g) for g in env.gripper.geoms}
            body = gripper - {int(g) for g in env.gripper.finger_geoms}
            forces, pushes, success = [], [], False
            step = env.embodiment.physics_step

            def counted(model, data, n, step=step):  # the force after each control tick
                step(model, data, n)
                forces.append(contact_force(model, data, gripper))
                pushes.append(contact_force(model, data, gripper, body))

            # an instance's own physics_step, set before the reset that reads it: the env runs it every tick
            env.embodiment.physics_step = counted
            obs, _ = env.reset(seed=seed)
            forces.clear(), pushes.clear()  # the settling before t = 0
            agent.reset(env, seed)
            while True:
                obs, _, term, trunc, info = env.step(agent.act(obs, env))
                success = success or bool(info["success"])
                if term or trunc or agent.finished(env):
                    break
            print(f"{emb:<13} {seed:>5} {str(success):>8} {_figures(forces)}  {_figures(pushes)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
