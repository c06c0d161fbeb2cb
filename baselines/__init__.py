"""The Diffusion Policy (DP) and EADP baselines (installed as ``umiable_bench.baselines``).

Importing this package is free: torch and the models load on first use.
``load_policy(task, method="dp"|"eadp", guidance_scale=1.5, gradient="auto", checkpoint=None, ...)``
returns a policy with ``act(obs, env) -> (16, 10)`` (:mod:`umiable_bench.baselines.policy`).
"""
from __future__ import annotations

from typing import Any

__all__ = ["load_policy", "Policy", "DPAgent", "EADPAgent"]


def load_policy(*args: Any, **kwargs: Any):
    """:func:`umiable_bench.baselines.policy.load_policy`, its arguments and defaults as they
    are there (imports torch on first call)."""
    from umiable_bench.baselines.policy import load_policy as _load

    return _load(*args, **kwargs)


def __getattr__(name: str) -> Any:
    if name in ("Policy", "DPAgent", "EADPAgent"):
        from umiable_bench.baselines import policy

        return getattr(policy, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
