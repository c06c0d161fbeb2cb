"""Tables and figures from the episode records: CSV, Markdown and PNG."""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import pandas as pd

from umiable_bench.leaderboard.failures import failures_markdown  # noqa: F401  (part of the report)
from umiable_bench.metrics import Z95, beyond_noise, difference_se, gap_closed, umi_ability, wilson_interval

# The paper's success rates (%), DP / EADP, 30 rollouts each (UMI-on-Air, Fig. 5; the design's
# table): task -> embodiment -> (DP, EADP). Shown beside ours, never used to tune anything.
PAPER_SR: dict[str, dict[str, tuple[float, float]]] = {
    "OpenAndRetrieve": {"Oracle": (100, 100), "UR10e": (87, 97), "UAM": (82, 100), "UAMDisturbed": (68, 93)},
    "PegInHole": {"Oracle": (100, 100), "UR10e": (100, 100), "UAM": (100, 100), "UAMDisturbed": (30, 66)},
    "RotateValve": {"Oracle": (100, 100), "UR10e": (100, 100), "UAM": (97, 100), "UAMDisturbed": (77, 93)},
    "PickAndPlace": {"Oracle": (90, 90), "UR10e": (82, 87), "UAM": (60, 77), "UAMDisturbed": (33, 53)},
}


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


NEEDS_ORACLE = ("UMI-ability needs the same agent's episodes on the Oracle of the same tasks: add Oracle to "
                "--embodiment.")


# The per-agent table's row header, its denominator named (metrics.umi_ability).
UMI_ABILITY_ROW = "UMI-ability (success / this agent's on the Oracle)"


def umi_ability_table(summary: pd.DataFrame, agent: str) -> dict[str, float]:
    """Per embodiment, ``agent``'s UMI-ability: the task mean of its success there over its own
    on the Oracle (the tasks it ran on both). Empty without its Oracle episodes."""
    s = summary[(summary.agent == agent) & (summary.episodes > 0)]
    ref = s[s.embodiment == "Oracle"]
    if ref.empty:
        return {}
    oracle = dict(zip(ref.task, ref.success_rate))
    s = s[s.task.isin(list(oracle))]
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
                err = f", {r.errors} error row{'s' * int(r.errors != 1)}" if r.errors else ""
                if r.episodes == 0:
                    cells.append(f"- ({r.errors} error row{'s' * int(r.errors != 1)})")
                    continue
                cells.append(f"{100 * r.success_rate:.0f} [{100 * r.ci_low:.0f}-{100 * r.ci_high:.0f}] "
                             f"({r.tracking_error_mean_mm:.1f} / {r.tracking_error_max_mm:.0f}{err})")
            lines.append(f"| {task} | " + " | ".join(cells) + " |")
        avg = [f"{100 * s[s.embodiment == e].success_rate.mean():.0f}" for e in embs]
        lines.append("| average | " + " | ".join(avg) + " |")
        ua = umi_ability_table(summary, agent)
        if ua:
            lines.append(f"| {UMI_ABILITY_ROW} | "
                         + " | ".join(f"{ua[e]:.2f}" if e in ua else "-" for e in embs) + " |")
        lines.append("")
    if not summary.empty and not any(umi_ability_table(summary, a) for a in dict.fromkeys(summary.agent)):
        lines += [NEEDS_ORACLE, ""]
    return "\n".join(lines)


def is_eadp(label: str) -> bool:
    """Whether an agent label is the ``eadp`` agent's (``eadp`` or ``eadp(...)``); the release's
    refinement, ``eadp_refine``, is reported beside it as an agent of its own."""
    return label == "eadp" or label.startswith("eadp(")


def _only_eadp(summary: pd.DataFrame) -> str | None:
    """The one ``eadp...`` agent label in ``summary`` (None if there are none or several)."""
    labels = [a for a in dict.fromkeys(summary.agent) if is_eadp(a)]
    return labels[0] if len(labels) == 1 else None


# the agents compared with DP beside EADP, each in a table of its own (``dp_vs_<agent>.csv``):
# the release's refinement and the cost-ranked sampler, by their short names
SIDE_AGENTS = {"eadp_refine": "refine", "dp_ranked": "ranked"}


def side_label(summary: pd.DataFrame, agent: str) -> str | None:
    """The one label of ``agent`` (``agent`` or ``agent(...)``) in ``summary`` (None if there
    are none or several)."""
    labels = [a for a in dict.fromkeys(summary.agent) if a == agent or a.startswith(agent + "(")]
    return labels[0] if len(labels) == 1 else None


def missing_pair(summary: pd.DataFrame, dp: str = "dp") -> str:
    """Why the DP / EADP comparison (and the paper's findings, Fig. 5) cannot be made from
    ``summary``: it needs ``dp`` and exactly one ``eadp...`` agent, both on the Oracle of at
    least one task (the Oracle is every embodiment's reference). "" when it can."""
    agents = list(dict.fromkeys(summary.agent)) if not summary.empty else []
    eadps = [a for a in agents if is_eadp(a)]
    have = ", ".join(agents) or "no agent"
    if dp not in agents or len(eadps) != 1:
        need = [] if dp in agents else [dp]
        need += [] if len(eadps) == 1 else ["exactly one eadp agent" if eadps else "eadp"]
        return (f"The DP / EADP comparison and the paper's findings need {' and '.join(need)} beside the "
                f"agents run here ({have}); each agent's own table follows.")
    if comparison(summary, dp, eadps[0]).empty:
        return (f"The DP / EADP comparison needs {dp} and {eadps[0]} on the Oracle of a task they both ran "
                "(add Oracle to --embodiment); each agent's own table follows.")
    return ""


_COMPARISON_COLUMNS = ("embodiment", "tasks", "sr_oracle", "sr_dp", "sr_eadp", "episodes_dp", "episodes_eadp",
                       "umi_ability_dp", "umi_ability_eadp", "gap_closed", "gap_beyond_noise", "paper_sr_oracle",
                       "paper_sr_dp", "paper_sr_eadp", "paper_gap_closed", "paper_gap_beyond_noise")
PAPER_EPISODES = 30  # rollouts per task, embodiment and agent in the paper


def comparison(summary: pd.DataFrame, dp: str = "dp", eadp: str | None = None) -> pd.DataFrame:
    """DP against EADP per embodiment: the task-mean success rates (``sr_oracle``: DP's on the
    Oracle), the UMI-ability of each (the mean over tasks of its success on E over its own on
    the Oracle: SR_DP(E) / SR_DP(Oracle) and SR_EADP(E) / SR_EADP(Oracle)), and the share of
    DP's gap EADP closes, (SR_EADP - SR_DP) / (SR_Oracle - SR_DP) on the task means (the
    Oracle's rate DP's), with the paper's beside them. A gap within noise
    (``gap_beyond_noise`` false: DP's and the Oracle's rates within 1.96 standard errors)
    closes no share: ``gap_closed`` is NaN there, as where there is no gap.
    ``eadp``: the EADP agent's label (default: the one ``eadp...`` label in ``summary``).
    Only tasks that both agents ran on the Oracle and on the embodiment count."""
    if eadp is None:
        eadp = _only_eadp(summary)
        if eadp is None:
            labels = [a for a in dict.fromkeys(summary.agent) if is_eadp(a)]
            raise ValueError(f"give the EADP agent to compare with DP: the summary has {labels or 'none'}")
    sr = {(r.agent, r.task, r.embodiment): r.success_rate for r in summary.itertuples() if r.episodes > 0}
    runs = {(r.agent, r.task, r.embodiment): int(r.episodes) for r in summary.itertuples()}
    rows = []
    for emb in dict.fromkeys(summary.embodiment):
        tasks = [t for t in dict.fromkeys(summary.task)
                 if all((a, t, e) in sr for a in (dp, eadp) for e in (emb, "Oracle"))]
        if not tasks:
            continue
        mean = lambda a, e: sum(sr[(a, t, e)] for t in tasks) / len(tasks)  # noqa: E731
        oracle = {a: {t: sr[(a, t, "Oracle")] for t in tasks} for a in (dp, eadp)}
        paper = [PAPER_SR.get(t, {}).get(emb) for t in tasks]
        have_paper = all(p is not None for p in paper)
        p_dp = sum(p[0] for p in paper) / len(tasks) / 100 if have_paper else float("nan")
        p_eadp = sum(p[1] for p in paper) / len(tasks) / 100 if have_paper else float("nan")
        p_oracle = (sum(PAPER_SR[t]["Oracle"][0] for t in tasks) / len(tasks) / 100 if have_paper
                    else float("nan"))
        n_dp, n_oracle = sum(runs[(dp, t, emb)] for t in tasks), sum(runs[(dp, t, "Oracle")] for t in tasks)
        n_paper = PAPER_EPISODES * len(tasks)
        rows.append({"embodiment": emb, "tasks": len(tasks), "sr_oracle": mean(dp, "Oracle"), "sr_dp": mean(dp, emb),
                     "sr_eadp": mean(eadp, emb),
                     "episodes_dp": n_dp, "episodes_eadp": sum(runs[(eadp, t, emb)] for t in tasks),
                     "umi_ability_dp": umi_ability({t: sr[(dp, t, emb)] for t in tasks}, oracle[dp]),
                     "umi_ability_eadp": umi_ability({t: sr[(eadp, t, emb)] for t in tasks}, oracle[eadp]),
                     "gap_closed": gap_closed(mean(eadp, emb), mean(dp, emb), mean(dp, "Oracle"), n_dp, n_oracle),
                     "gap_beyond_noise": bool(mean(dp, "Oracle") > mean(dp, emb)
                                              and beyond_noise(mean(dp, "Oracle"), n_oracle, mean(dp, emb), n_dp)),
                     "paper_sr_oracle": p_oracle, "paper_sr_dp": p_dp, "paper_sr_eadp": p_eadp,
                     "paper_gap_closed": gap_closed(p_eadp, p_dp, p_oracle, n_paper, n_paper) if have_paper
                     else float("nan"),
                     "paper_gap_beyond_noise": bool(have_paper and p_oracle > p_dp
                                                    and beyond_noise(p_oracle, n_paper, p_dp, n_paper))})
    return pd.DataFrame(rows, columns=list(_COMPARISON_COLUMNS))


def comparison_markdown(summary: pd.DataFrame, dp: str = "dp", eadp: str | None = None) -> str:
    """The per-task DP / EADP table beside the paper's, and the per-embodiment comparison."""
    eadp = eadp if eadp is not None else _only_eadp(summary)
    if eadp is None:
        return ""
    cmp = comparison(summary, dp, eadp)
    if cmp.empty:
        return ""
    embs = list(cmp.embodiment)
    get = {(r.agent, r.task, r.embodiment): r for r in summary.itertuples()}

    def cell(t: str, e: str) -> str:
        a, b = get.get((dp, t, e)), get.get((eadp, t, e))
        ours = "/".join("-" if r is None or r.episodes == 0 else f"{100 * r.success_rate:.0f}" for r in (a, b))
        paper = PAPER_SR.get(t, {}).get(e)
        return ours + (f" ({paper[0]:.0f}/{paper[1]:.0f})" if paper else "")

    n = sorted({int(r.episodes) for r in summary.itertuples() if r.agent in (dp, eadp)})
    side = {side_label(summary, a): short for a, short in SIDE_AGENTS.items()}
    name = "EADP" if is_eadp(eadp) else side.get(eadp) or _short(eadp)
    lines = [f"### DP / {name} success % ({dp} / {eadp}; the paper's{'' if name == 'EADP' else ' DP / EADP'} in brackets)", "",
             f"Episodes per pair and agent: {', '.join(map(str, n))} (the paper: 30).", "",
             "| task | " + " | ".join(embs) + " |", "|---|" + "---|" * len(embs)]
    for t in dict.fromkeys(summary[summary.agent.isin([dp, eadp])].task):
        lines.append(f"| {t} | " + " | ".join(cell(t, e) for e in embs) + " |")
    f = lambda x, scale=100, d=0: "-" if pd.isna(x) else f"{scale * x:.{d}f}"  # noqa: E731
    lines.append("| average | " + " | ".join(f"{f(r.sr_dp)}/{f(r.sr_eadp)} ({f(r.paper_sr_dp)}/{f(r.paper_sr_eadp)})"
                                             for r in cmp.itertuples()) + " |")
    lines.append(f"| UMI-ability DP / {name} (each over its own Oracle rate) | " + " | ".join(
        f"{f(r.umi_ability_dp, 1, 2)} / {f(r.umi_ability_eadp, 1, 2)}" for r in cmp.itertuples()) + " |")

    def gap(r) -> str:
        ours = "gap within noise" if r.sr_oracle > r.sr_dp and not r.gap_beyond_noise else f(r.gap_closed, 1, 2)
        within = r.paper_sr_oracle > r.paper_sr_dp and not r.paper_gap_beyond_noise  # (False where NaN)
        return ours + f" ({'within noise' if within else f(r.paper_gap_closed, 1, 2)})"

    lines.append(f"| gap closed by {name} | " + " | ".join(gap(r) for r in cmp.itertuples()) + " |")
    lines.append("")
    return "\n".join(lines)


# The paper's findings the issue asks us to check (Experiments, Fig. 5): under DP the
# embodiments rank Oracle >= UR10e >= UAM > UAMDisturbed, EADP is at least DP on the UAMs,
# and its gain is largest under disturbance. (kind, first, second): "dp" compares DP between
# two embodiments, "eadp" EADP with DP on one, "gain" EADP's gain on one against the largest
# gain on any other (not the Oracle).
CLAIMS = (("dp", "Oracle", "UR10e", ">="), ("dp", "UR10e", "UAM", ">="), ("dp", "UAM", "UAMDisturbed", ">"),
          ("eadp", "UAM", None, ">="), ("eadp", "UAMDisturbed", None, ">="), ("gain", "UAMDisturbed", None, ">="))


def claims(summary: pd.DataFrame, dp: str = "dp", eadp: str | None = None) -> pd.DataFrame:
    """Each of :data:`CLAIMS` on our task-mean success rates (the tasks both agents ran on
    the Oracle and the embodiment, as :func:`comparison`) and on the paper's: the two rates
    compared, whether the claim holds in ours and in the paper's, and whether our difference
    is beyond noise (more than 1.96 standard errors of a difference of two proportions, on the
    pooled episodes). A claim whose embodiments did not both run is left out."""
    eadp = eadp if eadp is not None else _only_eadp(summary)
    cmp = comparison(summary, dp, eadp).set_index("embodiment")
    n = {(a, e): int(cmp.loc[e, f"episodes_{k}"]) for e in cmp.index for a, k in ((dp, "dp"), (eadp, "eadp"))}

    se = difference_se

    def holds(a, b, op):
        return a >= b - 1e-12 if op == ">=" else a > b + 1e-12

    rows = []
    for kind, e1, e2, op in CLAIMS:
        if e1 not in cmp.index or (e2 is not None and e2 not in cmp.index):
            continue
        r1 = cmp.loc[e1]
        if kind == "dp":
            r2 = cmp.loc[e2]
            ours, theirs = (r1.sr_dp, r2.sr_dp), (r1.paper_sr_dp, r2.paper_sr_dp)
            claim, sides = f"DP: {e1} {op} {e2}", f"{e1} / {e2}"
            noise = se(ours[0], n[(dp, e1)], ours[1], n[(dp, e2)])
        elif kind == "eadp":
            ours, theirs = (r1.sr_eadp, r1.sr_dp), (r1.paper_sr_eadp, r1.paper_sr_dp)
            claim, sides = f"EADP {op} DP on {e1}", "EADP / DP"
            noise = se(ours[0], n[(eadp, e1)], ours[1], n[(dp, e1)])
        else:
            others = [e for e in cmp.index if e not in (e1, "Oracle")]
            if not others:
                continue
            gain = {e: cmp.loc[e].sr_eadp - cmp.loc[e].sr_dp for e in cmp.index}
            pgain = {e: cmp.loc[e].paper_sr_eadp - cmp.loc[e].paper_sr_dp for e in cmp.index}
            best = max(others, key=lambda e: gain[e])
            pbest = max(others, key=lambda e: pgain[e]) if all(pd.notna(pgain[e]) for e in others) else None
            ours = (gain[e1], gain[best])
            theirs = (pgain[e1], pgain[pbest]) if pbest is not None else (float("nan"), float("nan"))
            claim, sides = f"EADP's gain is largest on {e1}", f"gain on {e1} / largest elsewhere ({best})"
            noise = (se(r1.sr_eadp, n[(eadp, e1)], r1.sr_dp, n[(dp, e1)]) ** 2
                     + se(cmp.loc[best].sr_eadp, n[(eadp, best)], cmp.loc[best].sr_dp, n[(dp, best)]) ** 2) ** 0.5
        diff = ours[0] - ours[1]
        rows.append({"claim": claim, "compared": sides, "ours": ours, "paper": theirs,
                     "holds": holds(*ours, op),
                     "paper_holds": holds(*theirs, op) if all(pd.notna(v) for v in theirs) else None,
                     "difference": diff, "beyond_noise": abs(diff) > Z95 * noise if noise > 0 else diff != 0})
    return pd.DataFrame(rows, columns=["claim", "compared", "ours", "paper", "holds", "paper_holds", "difference",
                                       "beyond_noise"])


def claims_markdown(summary: pd.DataFrame, dp: str = "dp", eadp: str | None = None) -> str:
    """The :func:`claims` table: where our ranking agrees with the paper's and where not."""
    eadp = eadp if eadp is not None else _only_eadp(summary)
    if eadp is None:
        return ""
    c = claims(summary, dp, eadp)
    if c.empty:
        return ""
    pct = lambda v: "-" if pd.isna(v) else f"{100 * v:.0f}"  # noqa: E731
    lines = ["### The paper's findings, checked on ours (task-mean success %)", "",
             "| finding | compared | ours | paper | holds here | difference beyond noise |", "|---|---|---|---|---|---|"]
    for r in c.itertuples():
        yes = lambda b: "-" if b is None else "yes" if b else "**no**"  # noqa: E731
        lines.append(f"| {r.claim} | {r.compared} | {pct(r.ours[0])} / {pct(r.ours[1])} | "
                     f"{pct(r.paper[0])} / {pct(r.paper[1])} | {yes(r.holds)} | "
                     f"{'yes' if r.beyond_noise else 'no'} ({100 * r.difference:+.0f} points) |")
    lines += ["", "Beyond noise: the difference exceeds 1.96 standard errors of a difference of two "
              "proportions on the pooled episodes; a claim that fails within noise is not evidence against "
              "the paper, and one that holds within noise is not evidence for it.", ""]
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
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False)  # never over the bars
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def _short(label: str) -> str:
    """``eadp(guidance_scale=1.5)`` -> ``EADP (lambda=1.5)``; ``dp`` -> ``DP``."""
    name, _, rest = label.partition("(")
    rest = rest.rstrip(")").replace("guidance_scale=", "\u03bb=")
    return name.upper() + (f" ({rest})" if rest else "")


def dp_eadp_figure(summary: pd.DataFrame, path: Path, dp: str = "dp", eadp: str | None = None) -> bool:
    """The paper's Fig. 5: per task, DP beside EADP on each embodiment, Wilson 95% bars, the
    paper's rates as red ticks (error bars are black). Returns False (and writes nothing) without both agents."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    eadp = eadp if eadp is not None else _only_eadp(summary)
    if eadp is None or dp not in set(summary.agent):
        return False
    s = summary[summary.agent.isin([dp, eadp])]
    tasks, embs = list(dict.fromkeys(s.task)), list(dict.fromkeys(s.embodiment))
    fig, axes = plt.subplots(1, len(tasks), figsize=(3.4 * len(tasks) + 1.6, 3.4), squeeze=False, sharey=True)
    colours = {dp: "#8c8c8c", eadp: "#2a7ab9"}
    for ax, task in zip(axes[0], tasks):
        x = np.arange(len(embs))
        for j, agent in enumerate((dp, eadp)):
            g = s[(s.task == task) & (s.agent == agent)].set_index("embodiment").reindex(embs)
            sr = 100 * g.success_rate.to_numpy(dtype=float)
            err = np.clip(np.vstack([sr - 100 * g.ci_low.to_numpy(dtype=float),
                                     100 * g.ci_high.to_numpy(dtype=float) - sr]), 0, None)
            xs = x + (j - 0.5) * 0.38
            ax.bar(xs, np.nan_to_num(sr), 0.38, yerr=np.nan_to_num(err), capsize=2, color=colours[agent],
                   label=f"{_short(agent)}, ours")
            paper = [PAPER_SR.get(task, {}).get(e, (np.nan, np.nan))[j] for e in embs]
            ax.scatter(xs, paper, marker="_", s=220, linewidths=2.5, color="#d62728", zorder=3,
                       label="paper" if j == 0 else None)
        ax.set_xticks(x, embs, rotation=20, fontsize=8)
        ax.set_title(task, fontsize=10)
        ax.set_ylim(0, 105)
    axes[0][0].set_ylabel("success % (Wilson 95%)")
    handles, names = axes[0][0].get_legend_handles_labels()
    fig.tight_layout()
    # below the axes, and the canvas grown to hold it: a legend never covers a bar
    fig.legend(handles, names, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=3, fontsize=8, frameon=False)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return True


class Report(NamedTuple):
    """What :func:`write_report` made: the summary, the Markdown (without the header) and the
    files it wrote, in the order written."""

    summary: pd.DataFrame
    markdown: str
    files: list[Path]


def write_report(records: list[dict], out_dir: str | Path, header: str = "", notes: str = "") -> Report:
    """``leaderboard.csv`` (one row per agent, task and embodiment), ``LEADERBOARD.md`` (the
    code versions that made the records, the DP / EADP comparison beside the paper's and the
    paper's findings checked on ours when both ran, then ``notes``, a discussion in Markdown,
    then every agent's table, then how the failures ended, :func:`failures_markdown`),
    ``success_rates.png`` and, where DP and EADP ran on the Oracle and another embodiment of
    a task, ``dp_vs_eadp.png``, ``dp_vs_eadp.csv`` and ``claims.csv``; with DP and the
    release's refinement (``eadp_refine``) and the cost-ranked sampler (``dp_ranked``) each its
    own comparison with DP, in the Markdown and ``dp_vs_eadp_refine.csv``, ``dp_vs_dp_ranked.csv``. No file is written empty: a comparison that cannot be made is
    said in the Markdown instead. Returns the :class:`Report`."""
    from collections import Counter

    from umiable_bench.provenance import describe_code

    out = Path(out_dir)
    summary = summarise(records)
    summary.to_csv(out / "leaderboard.csv", index=False)
    versions = Counter(describe_code(r) for r in records)
    code = "Episodes made by " + "; ".join(f"{v} ({n} episodes)" for v, n in versions.items()) + "."
    batches = Counter(r["batch_envs"] for r in records if r.get("batch_envs", 1) != 1)
    if batches:
        sizes = "; ".join(f"{n} in batches of up to {b}" for b, n in sorted(batches.items()))
        code += (f" Batched (--batch-envs): {sizes}, stepped in lockstep with one policy call per step; each "
                 "depends on its batch-mates, whose seeds its record carries (batch_seeds).")
    header = f"{header}\n\n{code}" if header else code
    why = missing_pair(summary)
    sides = {a: side_label(summary, a) for a in SIDE_AGENTS}
    sides = {a: label for a, label in sides.items() if label and "dp" in set(summary.agent)}
    side_md = {a: comparison_markdown(summary, "dp", label) for a, label in sides.items()}
    md = ((f"{why}\n\n" if why else comparison_markdown(summary) + "\n" + claims_markdown(summary) + "\n")
          + "".join(m + "\n" for m in side_md.values() if m.strip())
          + (notes.strip() + "\n\n" if notes.strip() else "") + markdown(summary))
    failures = failures_markdown(records)
    if failures:
        md += "\n" + failures
    (out / "LEADERBOARD.md").write_text("# umiable-bench leaderboard\n\n" + (header + "\n\n" if header else "")
                                        + md + "\n")
    files = [out / "leaderboard.csv", out / "LEADERBOARD.md", out / "success_rates.png"]
    figure(summary, files[-1])
    if not why:  # DP and one EADP agent, on the Oracle and at least one embodiment of a task
        files += [out / "dp_vs_eadp.csv", out / "claims.csv"]
        comparison(summary).to_csv(files[-2], index=False)
        claims(summary).to_csv(files[-1], index=False)
        if dp_eadp_figure(summary, out / "dp_vs_eadp.png"):
            files.append(out / "dp_vs_eadp.png")
    for a, label in sides.items():
        if side_md[a].strip():
            files.append(out / f"dp_vs_{a}.csv")
            comparison(summary, "dp", label).to_csv(files[-1], index=False)
    return Report(summary, md, files)


def anchors_markdown(summaries: dict[str, pd.DataFrame], dp: str = "dp", eadp: str | None = None) -> str:
    """The anchor's effect, a finding of its own: per embodiment, DP's and EADP's task-mean
    success and DP's UMI-ability under each anchor (``summaries``: the anchor in words ->
    that anchor's :func:`summarise`), and whether the anchor changes DP beyond noise."""
    names = list(summaries)
    cmps = {a: comparison(s, dp, eadp).set_index("embodiment") for a, s in summaries.items() if not s.empty}
    if len(cmps) < 2 or any(c.empty for c in cmps.values()):
        return ""
    embs = [e for e in cmps[names[0]].index if all(e in c.index for c in cmps.values())]
    a, b = names[0], names[1]
    pct = lambda v: "-" if pd.isna(v) else f"{100 * v:.0f}"  # noqa: E731
    lines = [f"### The anchor: {a} against {b} (task-mean success %)", "",
             "| embodiment | DP | EADP | UMI-ability DP | DP's change (points) |", "|---|---|---|---|---|"]
    for e in embs:
        r1, r2 = cmps[a].loc[e], cmps[b].loc[e]
        change = r2.sr_dp - r1.sr_dp
        noise = beyond_noise(r2.sr_dp, int(r2.episodes_dp), r1.sr_dp, int(r1.episodes_dp))
        lines.append(f"| {e} | {pct(r1.sr_dp)} / {pct(r2.sr_dp)} | {pct(r1.sr_eadp)} / {pct(r2.sr_eadp)} | "
                     f"{r1.umi_ability_dp:.2f} / {r2.umi_ability_dp:.2f} | {100 * change:+.0f}"
                     f"{' (beyond noise)' if noise else ' (within noise)'} |")
    lines += ["", f"Each cell: {a} / {b}. Beyond noise: more than 1.96 standard errors of a difference of "
              "two proportions on the pooled episodes.", ""]
    return "\n".join(lines)
