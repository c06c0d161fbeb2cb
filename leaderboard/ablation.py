"""The lambda ablation (the paper's Fig. 6): EADP's success against its guidance scale on one
task x embodiment pair, for one or both gradient modes, with Wilson 95% intervals.

Every point is its own set of seeded episodes (the same seeds at every lambda, so the points
differ by the guidance alone); lambda 0 is exactly DP.
"""
from __future__ import annotations

from pathlib import Path

import pandas as pd

from umiable_bench.metrics import wilson_interval


def ablation_jobs(task: str, embodiment: str, scales: list[float], gradients: list[str], episodes: int,
                  seed: int, checkpoint: str | None = None):
    from umiable_bench.leaderboard.evaluate import plan_jobs

    if not scales:
        raise ValueError("give at least one guidance scale")
    ckpt = {"checkpoint": str(checkpoint)} if checkpoint is not None else {}
    specs = [("eadp", {"guidance_scale": float(lam), "gradient": g, **ckpt}) for g in gradients for lam in scales]
    return plan_jobs(specs, [task], [embodiment], episodes, seed)


def ablation_table(records: list[dict]) -> pd.DataFrame:
    """One row per (gradient, lambda): episodes, successes, rate, Wilson interval, error rows."""
    rows: dict[tuple[str, float], list[dict]] = {}
    for r in records:
        p = r.get("agent_params") or {}
        rows.setdefault((p.get("gradient", "auto"), float(p.get("guidance_scale", 1.5))), []).append(r)
    out = []
    for (g, lam), rs in sorted(rows.items()):
        ok = [r for r in rs if r.get("success") is not None]
        k, n = sum(bool(r["success"]) for r in ok), len(ok)
        lo, hi = wilson_interval(k, n)
        out.append({"gradient": g, "guidance_scale": lam, "episodes": n, "successes": k,
                    "success_rate": k / n if n else float("nan"), "ci_low": lo, "ci_high": hi,
                    "errors": len(rs) - n})
    return pd.DataFrame(out)


def ablation_markdown(table: pd.DataFrame, task: str, embodiment: str, anchor: str | None = None) -> str:
    """The ablation's table; ``anchor`` (in words, :func:`~umiable_bench.anchor.anchor_words`) is
    named in the title where it is not the default measured tcp."""
    where = f", each chunk anchored at {anchor}" if anchor else ""
    lines = [f"### EADP lambda ablation: {task} on {embodiment}{where}, success % [Wilson 95%]", "",
             "| lambda | " + " | ".join(dict.fromkeys(table.gradient)) + " |",
             "|---|" + "---|" * table.gradient.nunique()]
    for lam, g in table.groupby("guidance_scale", sort=True):
        cells = []
        for grad in dict.fromkeys(table.gradient):
            r = g[g.gradient == grad]
            if r.empty or r.iloc[0].episodes == 0:
                cells.append("-")
                continue
            r = r.iloc[0]
            cells.append(f"{100 * r.success_rate:.0f} [{100 * r.ci_low:.0f}-{100 * r.ci_high:.0f}] (n={r.episodes}"
                         + (f", {r.errors} error row{'s' * int(r.errors != 1)}" if r.errors else "") + ")")
        lines.append(f"| {lam:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def ablation_figure(table: pd.DataFrame, path: Path, task: str, embodiment: str, anchor: str | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.8, 3.4))
    for i, (grad, g) in enumerate(table.groupby("gradient", sort=False)):
        g = g.sort_values("guidance_scale")
        x = g.guidance_scale.to_numpy() + (i - 0.5) * 0.03 * max(1e-9, table.guidance_scale.max())
        sr = 100 * g.success_rate.to_numpy()
        err = [sr - 100 * g.ci_low.to_numpy(), 100 * g.ci_high.to_numpy() - sr]
        ax.errorbar(x, sr, yerr=err, marker="o", capsize=3, label=f"{grad} gradient")
    ax.set_xlabel("guidance scale \u03bb (0: DP)")
    ax.set_ylabel("success % (Wilson 95%)")
    ax.set_ylim(-2, 102)
    ax.set_title(f"{task}, {embodiment}" + (f"\nanchored at {anchor}" if anchor else ""), fontsize=10 if not anchor else 8)
    fig.tight_layout()
    fig.legend(loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=2, fontsize=8, frameon=False)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
