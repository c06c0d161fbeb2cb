"""Tables and figures from the episode records: CSV, Markdown and PNG."""
from __future__ import annotations

from pathlib import Path

import pandas as pd

from umiable_bench.metrics import umi_ability, wilson_interval


def agent_label(record: dict) -> str:
    """``agent``, or ``agent(k=v, ...)`` for an agent run with parameters (EADP's lambda)."""
    params = record.get("agent_params") or {}
    if not params:
        return record["agent"]
    return f"{record['agent']}({', '.join(f'{k}={params[k]}' for k in sorted(params))})"


def summarise(records: list[dict]) -> pd.DataFrame:
    """One row per (agent and its parameters, task, embodiment): episodes run, successes, SR,
    Wilson 95% CI, tracking error, and error rows (episodes that could not be run: not in
    the episodes, the successes or the rate)."""
    df = pd.DataFrame.from_records([{**r, "agent": agent_label(r)} for r in records])
    rows = []
    for (agent, task, emb), g in df.groupby(["agent", "task", "embodiment"], sort=False):
        errors = int(g["success"].isna().sum())
        g = g[g["success"].notna()]
        n, k = len(g), int(g["success"].astype(bool).sum())
        lo, hi = wilson_interval(k, n)
        rows.append({"agent": agent, "task": task, "embodiment": emb, "episodes": n, "successes": k,
                     "errors": errors, "success_rate": k / n if n else float("nan"), "ci_low": lo, "ci_high": hi,
                     "tracking_error_mean_mm": 1000 * g["tracking_error_mean"].mean(),
                     "tracking_error_max_mm": 1000 * g["tracking_error_max"].max()})
    out = pd.DataFrame(rows)
    if out.empty:
        return out
    # registry order (Oracle first, then as registered), not the alphabetical job order
    from umiable_bench import registry

    def rank(names, known):
        order = {n: i for i, n in enumerate(known)}
        return names.map(lambda n: order.get(n, len(order)))

    out = out.assign(_t=rank(out.task, list(registry.TASKS)), _e=rank(out.embodiment, list(registry.EMBODIMENTS)))
    return out.sort_values(["agent", "_t", "_e"], kind="stable").drop(columns=["_t", "_e"]).reset_index(drop=True)


def umi_ability_table(summary: pd.DataFrame, agent: str) -> dict[str, float]:
    s = summary[summary.agent == agent]
    if "Oracle" not in set(s.embodiment):
        return {}
    oracle = dict(zip(s[s.embodiment == "Oracle"].task, s[s.embodiment == "Oracle"].success_rate))
    return {e: umi_ability(dict(zip(g.task, g.success_rate)), oracle) for e, g in s.groupby("embodiment", sort=False)}


def markdown(summary: pd.DataFrame) -> str:
    lines = []
    for agent, s in summary.groupby("agent", sort=False):
        embs = list(dict.fromkeys(s.embodiment))
        lines += [f"### {agent}: success % [Wilson 95% CI] (mean / max tcp tracking error, mm)", "",
                  "| task | " + " | ".join(embs) + " |", "|---|" + "---|" * len(embs)]
        for task, g in s.groupby("task", sort=False):
            cells = []
            for e in embs:
                r = g[g.embodiment == e]
                if r.empty:
                    cells.append("")
                    continue
                r = r.iloc[0]
                err = f", {r.errors} error rows" if r.errors else ""
                if r.episodes == 0:
                    cells.append(f"- ({r.errors} error rows)")
                    continue
                cells.append(f"{100 * r.success_rate:.0f} [{100 * r.ci_low:.0f}-{100 * r.ci_high:.0f}] "
                             f"({r.tracking_error_mean_mm:.1f} / {r.tracking_error_max_mm:.0f}{err})")
            lines.append(f"| {task} | " + " | ".join(cells) + " |")
        avg = [f"{100 * s[s.embodiment == e].success_rate.mean():.0f}" for e in embs]
        lines.append("| average | " + " | ".join(avg) + " |")
        ua = umi_ability_table(summary, agent)
        if ua:
            lines.append("| UMI-ability | " + " | ".join(f"{ua.get(e, float('nan')):.2f}" for e in embs) + " |")
        lines.append("")
    return "\n".join(lines)


def figure(summary: pd.DataFrame, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    agents = list(dict.fromkeys(summary.agent))
    fig, axes = plt.subplots(1, len(agents), figsize=(7 * len(agents), 3.6), squeeze=False)
    for ax, agent in zip(axes[0], agents):
        s = summary[summary.agent == agent]
        tasks, embs = list(dict.fromkeys(s.task)), list(dict.fromkeys(s.embodiment))
        w = 0.8 / len(embs)
        for i, e in enumerate(embs):
            g = s[s.embodiment == e].set_index("task").reindex(tasks)
            x = np.arange(len(tasks)) + (i - (len(embs) - 1) / 2) * w
            sr = 100 * g.success_rate.to_numpy()
            err = np.clip(np.vstack([sr - 100 * g.ci_low.to_numpy(), 100 * g.ci_high.to_numpy() - sr]), 0, None)
            ax.bar(x, sr, w, yerr=err, capsize=2, label=e)
        ax.set_xticks(range(len(tasks)), tasks, rotation=10)
        ax.set_ylim(0, 105)
        ax.set_ylabel("success %")
        ax.set_title(agent)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(records: list[dict], out_dir: str | Path) -> tuple[pd.DataFrame, str]:
    out = Path(out_dir)
    summary = summarise(records)
    summary.to_csv(out / "leaderboard.csv", index=False)
    md = markdown(summary)
    (out / "LEADERBOARD.md").write_text("# umiable-bench leaderboard\n\n" + md + "\n")
    figure(summary, out / "success_rates.png")
    return summary, md
