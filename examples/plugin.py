"""A user's own embodiment and agent, scored by the suite's own commands.

    umiable --plugin examples/plugin.py card --embodiment SlowGantry --out cards/SlowGantry
    umiable --plugin examples/plugin.py evaluate --task PegInHole --embodiment Oracle,SlowGantry \
        --agent dp_zero_noise --episodes 10 --out runs/slow-gantry

registers, on import:

- ``SlowGantry``: the bare gripper on a gantry whose linear axes top out at 0.15 m/s (the
  Oracle's flying gripper with a speed limit). Its controller chases the reference at that
  speed; its ``tracking_cost`` (``L_track``) predicts that same chase over the action's
  waypoints in torch, so EADP's gradient is autograd's through the speed clip (the Oracle's
  numpy cost path, which it inherits, is another cost, the Oracle's zero, and is not used).
- ``dp_zero_noise``: the DP baseline sampled from zero initial noise (DDIM's deterministic
  "mean" sample) instead of seeded Gaussian noise.

The card (``CARD.md`` in ``--out``) gives the robot's UMI-ability against the Oracle with its
interval, EADP's gain, and how it tracks; ``evaluate`` with the Oracle beside it gives each
agent's table with its UMI-ability row. Everything is registered at module level under a
``module:attr`` string or a module-level class, so the leaderboard's worker processes can make
it too.
"""
from __future__ import annotations

import numpy as np
import torch

from umiable_bench import agent, registry
from umiable_bench.baselines.policy import DPAgent
from umiable_bench.embodiments.oracle import Oracle
from umiable_bench.reference import CONTROL_DT

MAX_SPEED = 0.15  # m/s, each axis of the gantry
WAYPOINT_DT = 0.1  # s between the action's waypoints (the env's)


class SlowGantry(Oracle):
    """The Oracle's gripper, its position rate-limited to ``MAX_SPEED`` per axis."""

    name = "SlowGantry"
    gradient_by = "autograd"  # its tracking_cost is written in torch (the Oracle's is an adjoint)

    def provenance_config(self) -> dict:
        """What the records' configuration hash reads: the Oracle's, and the speed limit."""
        return {**super().provenance_config(), "max_speed": MAX_SPEED}

    def reset(self, model, data, T_ee, rng) -> None:
        super().reset(model, data, T_ee, rng)
        self._p = T_ee[:3, 3].copy()  # where the gantry is commanded now

    def control(self, model, data, ref, t):
        p, R = ref.pose_at(t + CONTROL_DT)
        step = np.clip(p - self._p, -MAX_SPEED * CONTROL_DT, MAX_SPEED * CONTROL_DT)
        self._p = self._p + step
        self._set_target(data, self._p, R, ref.quat_at(t + CONTROL_DT))
        saturated = bool(np.any(np.abs(step) >= MAX_SPEED * CONTROL_DT * (1 - 1e-9)))
        return {"status": "ok", "saturated": saturated}

    def tracking_cost(self, model, data, actions: torch.Tensor, gradient: str = "exact") -> torch.Tensor:
        """Sum over the waypoints of |reference - predicted gantry position|^2 (m^2), the
        gantry chasing each waypoint for 0.1 s at its speed limit; ``frozen`` holds the
        prediction fixed (gradient ``2 (ref - pred)``)."""
        # the action's positions are in the frame of the tcp now; the gantry's axes are the world's
        T_now = torch.as_tensor(self.ee_pose(data), dtype=actions.dtype)
        ref = actions[..., :3] @ T_now[:3, :3].T + T_now[:3, 3]
        pred = torch.as_tensor(self._p, dtype=actions.dtype).expand(ref.shape[0], 3)
        lim = MAX_SPEED * CONTROL_DT
        costs = []
        ticks = round(WAYPOINT_DT / CONTROL_DT)
        for k in range(ref.shape[1]):
            for _ in range(ticks):
                pred = pred + torch.clamp(ref[:, k] - pred, -lim, lim)
            p = pred.detach() if gradient == "frozen" else pred
            costs.append(((ref[:, k] - p) ** 2).sum(-1))
        return torch.stack(costs, -1).sum(-1)


class ZeroNoiseDP(DPAgent):
    """DP whose DDIM sample starts from zero noise: one deterministic trajectory per observation."""

    name = "dp_zero_noise"

    def _noise(self, env) -> torch.Tensor:
        super()._noise(env)  # keeps the reset-before-act check
        return torch.zeros((1, 16, 10))


# by "module:attr" under whatever name this module was imported as (workers import it again)
registry.register_embodiment("SlowGantry", f"{__name__}:SlowGantry")
agent.register_agent("dp_zero_noise", f"{__name__}:ZeroNoiseDP")
