"""``umiable card``: one robot's UMI-ability card, in one command.

The card runs DP and EADP (clipped Algorithm 1 at the leaderboard's lambda) on the robot and
on the Oracle, the perfect tracker every robot is measured against, on the chosen tasks, with
the shipped checkpoints and the leaderboard's seeds (1000 on), under each anchor
(:mod:`umiable_bench.anchor`: the measured tcp, the paper's, and the commanded path) apart,
or under one. The episodes go through :func:`~umiable_bench.leaderboard.evaluate.evaluate`,
so a card that is killed resumes without losing or repeating one. Then it profiles how the
robot tracks without a policy (:mod:`.tracking_profile`, kept in ``profile.json`` per task,
code version and anchor, so a rerun reuses what is done), and writes ``CARD.md`` with two
figures an anchor:

- the robot's UMI-ability (DP on the robot over DP on the Oracle, the task mean) with a 95%
  interval (Jeffreys posteriors per task), per task beside the Oracle's and beside the
  published figures of the four built-in robots under the same anchor
  (``leaderboard/published/full`` measured, ``full-commanded`` commanded) and the paper's;
- EADP's gain over DP and the share of DP's gap it closes, with the report's noise test;
- the tracking profile: drift under "hold where you are", the error to a world-fixed target,
  the tracking error against the reference's speed, and how well ``tracking_cost`` ranks
  what the robot then does (within-state Spearman).
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from umiable_bench.anchor import anchor_words
from umiable_bench.metrics import beyond_noise, umi_ability, umi_ability_interval

PUBLISHED = Path(__file__).resolve().parent / "published" / "full"  # the measured anchor's; commanded: full-commanded
BUILT_IN = ("Oracle", "UR10e", "UAM", "UAMDisturbed")


def card_jobs(embodiment: str, tasks: list[str], episodes: int, seed: int, guidance_scale: float) -> list:
    """DP and EADP on the robot and the Oracle (the Oracle's card: on the Oracle alone)."""
    from umiable_bench.leaderboard.evaluate import plan_jobs

    embodiments = ["Oracle"] + ([embodiment] if embodiment != "Oracle" else [])
    return plan_jobs(["dp", ("eadp", {"guidance_scale": guidance_scale})], tasks, embodiments, episodes, seed)


# ---------------------------------------------------------------------------- the profile
def _profile_version(task: str, embodiment: str, anchor: dict[str, Any]) -> dict[str, Any]:
    from umiable_bench.leaderboard.records import _current_versions

    return {**_current_versions([(task, embodiment)], anchor)[(task, embodiment)], "anchor": anchor}


def tracking_profiles(embodiment: str, tasks: list[str], seed: int, out: Path, anchor: Any = None,
                      progress: bool = True) -> dict[str, dict]:
    """The tracking profile of the robot on each task under ``anchor`` (an
    :class:`~umiable_bench.anchor.Anchor`; default the measured one), from ``out/profile.json``
    where it holds one made by this code, configuration and anchor, else measured now and
    written there task by task (a killed card keeps the tasks it finished)."""
    from tqdm import tqdm

    from umiable_bench.anchor import Anchor, env_kwargs

    from umiable_bench import registry
    from umiable_bench.env import UmiEnv
    from umiable_bench.leaderboard.tracking_profile import tracking_profile

    path = out / "profile.json"
    kept = json.loads(path.read_text()) if path.is_file() else {}
    profiles = {}
    config = (anchor if anchor is not None else Anchor()).config()
    for task in tqdm(tasks, desc="tracking profile", unit="task", disable=not progress):
        version = _profile_version(task, embodiment, config)
        old = kept.get(task)
        if old is not None and old.get("version") == version and old.get("seed") == seed:
            profiles[task] = old
            continue
        env = UmiEnv(registry.make_task(task), registry.make_embodiment(embodiment), **env_kwargs(config))
        try:
            profiles[task] = {"version": version, "seed": seed, **tracking_profile(env, seed)}
        finally:
            env.close()
        kept[task] = profiles[task]
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(kept, indent=1, allow_nan=True))
        tmp.replace(path)
    return profiles


# ---------------------------------------------------------------------------- the numbers
def published_rates(anchor: str = "measured") -> pd.DataFrame | None:
    """The published full-profile summary (``leaderboard.csv``) under ``anchor`` (a kind), or
    None where it is not here."""
    f = (PUBLISHED if anchor == "measured" else PUBLISHED.with_name(f"{PUBLISHED.name}-{anchor}")) / "leaderboard.csv"
    return pd.read_csv(f) if f.is_file() else None


def _outcomes(records: list[dict], agent: str, embodiment: str) -> dict[str, list[bool]]:
    from umiable_bench.leaderboard.report import agent_label

    out: dict[str, list[bool]] = {}
    for r in records:
        if agent_label(r) == agent and r["embodiment"] == embodiment and r.get("success") is not None:
            out.setdefault(r["task"], []).append(bool(r["success"]))
    return out


def card_numbers(records: list[dict], embodiment: str, eadp: str) -> dict[str, Any]:
    """UMI-ability (DP's, and EADP's over its own Oracle rate) with its 95% interval,
    EADP's gain with its noise test and the gap closed (:func:`~.report.comparison`)."""
    from umiable_bench.leaderboard.report import comparison, summarise

    summary = summarise(records)
    dp, oracle = _outcomes(records, "dp", embodiment), _outcomes(records, "dp", "Oracle")
    rate = lambda o: {t: sum(v) / len(v) for t, v in o.items() if v}  # noqa: E731
    cmp = comparison(summary, "dp", eadp).set_index("embodiment")
    row = cmp.loc[embodiment] if embodiment in cmp.index else None
    n_dp = sum(map(len, dp.values()))
    ea = _outcomes(records, eadp, embodiment)
    n_ea = sum(map(len, ea.values()))
    sr_dp = sum(map(sum, dp.values())) / n_dp if n_dp else float("nan")
    sr_ea = sum(map(sum, ea.values())) / n_ea if n_ea else float("nan")
    return {"summary": summary, "umi_ability": umi_ability(rate(dp), rate(oracle)),
            "interval": umi_ability_interval(dp, oracle),
            "umi_ability_eadp": umi_ability(rate(ea), rate(_outcomes(records, eadp, "Oracle"))),
            "sr_dp": sr_dp, "sr_eadp": sr_ea, "episodes_dp": n_dp, "episodes_eadp": n_ea,
            "gain_beyond_noise": bool(n_dp and n_ea and beyond_noise(sr_ea, n_ea, sr_dp, n_dp)),
            "gap_closed": float(row.gap_closed) if row is not None else float("nan"),
            "gap_beyond_noise": bool(row.gap_beyond_noise) if row is not None else False}


# ---------------------------------------------------------------------------- CARD.md
def _pct(x: float) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.0f}"


def _cell(summary: pd.DataFrame, agent: str, task: str, emb: str) -> str:
    r = summary[(summary.agent == agent) & (summary.task == task) & (summary.embodiment == emb)]
    if r.empty or r.iloc[0].episodes == 0:
        return "-"
    r = r.iloc[0]
    return f"{_pct(r.success_rate)} [{_pct(r.ci_low)}-{_pct(r.ci_high)}]"


def _published_cell(pub: pd.DataFrame | None, task: str) -> str:
    from umiable_bench.leaderboard.report import PAPER_SR

    if pub is None:
        return "-"
    dp = pub[(pub.agent == "dp") & (pub.task == task)].set_index("embodiment").success_rate
    ours = " / ".join(_pct(dp.get(e, float("nan"))) for e in BUILT_IN)
    paper = " / ".join(f"{PAPER_SR[task][e][0]:.0f}" for e in BUILT_IN) if task in PAPER_SR else "-"
    return f"{ours} ({paper})"


def _fmt(x: float, d: int = 1) -> str:
    return "-" if x is None or math.isnan(x) else f"{x:.{d}f}"


def _eadp_name(label: str) -> str:
    """``eadp(guidance_scale=1.5)`` -> ``EADP (lambda 1.5)``."""
    return "EADP (lambda " + label.partition("=")[2].rstrip(")") + ")" if "=" in label else "EADP"


def _anchor_of(records: list[dict]) -> dict[str, Any]:
    return records[0].get("anchor", {"kind": "measured"}) if records else {"kind": "measured"}


def _anchor_section(embodiment: str, records: list[dict], profiles: dict[str, dict], eadp: str,
                    figures: list[str], pub: pd.DataFrame | None) -> tuple[list[str], dict[str, Any]]:
    """One anchor's part of the card, and its numbers (:func:`card_numbers`)."""
    from umiable_bench.leaderboard.report import NEEDS_ORACLE

    nums = card_numbers(records, embodiment, eadp)
    summary = nums["summary"]
    tasks = list(dict.fromkeys(summary.task))  # registry order
    lo, hi = nums["interval"]
    anchor = anchor_words(_anchor_of(records))
    lines = [f"## Anchored at {anchor}", ""]
    if math.isnan(nums["umi_ability"]):
        lines += [NEEDS_ORACLE, ""]
    else:
        lines += [f"**UMI-ability {nums['umi_ability']:.2f}** [95% interval {lo:.2f}-{hi:.2f}]: DP's success on "
                  f"{embodiment} over DP's on the Oracle, the mean over {len(tasks)} task{'s' * (len(tasks) != 1)} "
                  f"(EADP's over its own Oracle rate: {nums['umi_ability_eadp']:.2f}). The interval: each task's "
                  "success rates drawn from their Jeffreys posteriors, robot and Oracle apart.", ""]
    gap = nums["gap_closed"]
    gain = nums["sr_eadp"] - nums["sr_dp"]
    lines += [f"**EADP's gain** {100 * gain:+.0f} points ({_pct(nums['sr_dp'])}% -> {_pct(nums['sr_eadp'])}%, "
              f"{nums['episodes_dp']} and {nums['episodes_eadp']} episodes): "
              + ("beyond noise" if nums["gain_beyond_noise"] else "within noise")
              + " (1.96 standard errors of a difference of two proportions). Gap closed: "
              + (f"{gap:.2f} of DP's gap to the Oracle." if not math.isnan(gap) else
                 "none to measure, DP's gap to the Oracle is within noise." if not nums["gap_beyond_noise"] else "-"),
              "", "### Success per task", "",
              "Success % [Wilson 95%]. Published: DP in the full profile (30 episodes per pair, the same "
              "anchor) on " + " / ".join(BUILT_IN) + ", the paper's in brackets.", "",
              f"| task | Oracle DP | {embodiment} DP | {embodiment} EADP | published DP |", "|---|---|---|---|---|"]
    for t in tasks:
        lines.append(f"| {t} | {_cell(summary, 'dp', t, 'Oracle')} | {_cell(summary, 'dp', t, embodiment)} | "
                     f"{_cell(summary, eadp, t, embodiment)} | {_published_cell(pub, t)} |")
    lines += ["", f"![success]({figures[0]})", "", "### Tracking profile", "",
              f"No policy: the robot from the seeded start of each task, every chunk anchored at {anchor}. "
              "Hold: 8 s of \"hold where you are\" (identity waypoints), the tcp's final and largest distance from "
              "its start. World-fixed: 8 s with the start pose as the target in the world, the tcp's mean and "
              "largest distance from it. Speed: one step of a straight reference, the mean tcp error at 0.1 and "
              "0.6 m/s. Cost ranks execution: the median over states of the within-state Spearman correlation of "
              "predicted `tracking_cost` against the realized error of 8 line references, each executed from a "
              "copy of the env (1: the cost orders them as the robot executes them; `-`: a constant cost).", "",
              "| task | hold drift, final / max (mm) | world-fixed error, mean / max (mm) | error at 0.1 / 0.6 m/s (mm) "
              "| cost ranks execution (Spearman) |", "|---|---|---|---|---|"]
    for t, p in profiles.items():
        h, sw = p["hold_still"], p["speed_sweep"]
        err = {v: float(np.nanmean(row)) for v, row in zip(sw["speeds"], sw["errors_mm"])}
        ended = [f"{k} run ended early: {h[k]['ended']}" for k in ("hold", "fixed") if h[k]["ended"]]
        lines.append(f"| {t} | {_fmt(h['drift_mm'])} / {_fmt(h['drift_max_mm'])} | {_fmt(h['fixed_mean_mm'])} / "
                     f"{_fmt(h['fixed_max_mm'])} | {_fmt(err.get(0.1, math.nan))} / {_fmt(err.get(0.6, math.nan))} | "
                     f"{_fmt(p['cost_fidelity']['median_spearman'], 2)}"
                     + (f" ({'; '.join(ended)})" if ended else "") + " |")
    lines += ["", f"![tracking]({figures[1]})", ""]
    nums["drift_mm"] = float(np.median([p["hold_still"]["drift_max_mm"] for p in profiles.values()]))
    return lines, nums


def card_markdown(embodiment: str, runs: list[tuple[list[dict], dict[str, dict], list[str]]], eadp: str,
                  episodes: int, seed: int) -> str:
    """The card's Markdown (see the module docstring): ``runs`` one ``(records, profiles,
    figure paths)`` per anchor, a summary across them first where there are several."""
    from umiable_bench.provenance import describe_code

    code = sorted({describe_code(r) for records, _, _ in runs for r in records})
    anchors = [anchor_words(_anchor_of(records)) for records, _, _ in runs]
    lines = [f"# UMI-ability card: {embodiment}", "",
             f"DP and {_eadp_name(eadp)} with the shipped checkpoints on {embodiment} and on the Oracle; {episodes} "
             f"episode{'s' * (episodes != 1)} per task, embodiment, agent and anchor, seeds "
             f"{seed}-{seed + episodes - 1}; each chunk anchored at {' and, apart, at '.join(anchors)}; made by "
             f"{'; '.join(code)}.", ""]
    sections = [_anchor_section(embodiment, records, profiles, eadp, figures,
                                published_rates(_anchor_of(records)["kind"]))
                for records, profiles, figures in runs]
    if len(runs) > 1:
        lines += ["| anchor | UMI-ability [95%] | EADP's UMI-ability | EADP's gain (points) | gap closed | "
                  "hold drift, median of the tasks' largest (mm) |", "|---|---|---|---|---|---|"]
        for words, (_, n) in zip(anchors, sections):
            within = math.isnan(n["gap_closed"]) and not n["gap_beyond_noise"]
            gap = "within noise" if within else _fmt(n["gap_closed"], 2)
            lines.append(f"| {words} | {_fmt(n['umi_ability'], 2)} [{_fmt(n['interval'][0], 2)}-"
                         f"{_fmt(n['interval'][1], 2)}] | {_fmt(n['umi_ability_eadp'], 2)} | "
                         f"{100 * (n['sr_eadp'] - n['sr_dp']):+.0f}{'' if n['gain_beyond_noise'] else ' (noise)'} | "
                         f"{gap} | {_fmt(n['drift_mm'])} |")
        lines.append("")
    for part, _ in sections:
        lines += part
    return "\n".join(lines)


# ---------------------------------------------------------------------------- figures
def success_figure(summary: pd.DataFrame, embodiment: str, eadp: str, path: Path, label: str,
                   anchor: str = "measured") -> None:
    """Per task: the Oracle's DP, the robot's DP and EADP (Wilson 95% bars), the published
    DP of the built-in robots as ticks."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(summary.task))
    bars = [("dp", "Oracle", "Oracle DP", "#8c8c8c"), ("dp", embodiment, f"{embodiment} DP", "#e08a2c"),
            (eadp, embodiment, f"{embodiment} EADP", "#2a7ab9")]
    fig, ax = plt.subplots(figsize=(2.2 * len(tasks) + 2.5, 3.6))
    x = np.arange(len(tasks))
    for j, (agent, emb, name, colour) in enumerate(bars):
        g = summary[(summary.agent == agent) & (summary.embodiment == emb)].set_index("task").reindex(tasks)
        sr = 100 * g.success_rate.to_numpy(dtype=float)
        err = np.clip(np.vstack([sr - 100 * g.ci_low.to_numpy(dtype=float),
                                 100 * g.ci_high.to_numpy(dtype=float) - sr]), 0, None)
        ax.bar(x + (j - 1) * 0.27, np.nan_to_num(sr), 0.27, yerr=np.nan_to_num(err), capsize=2, color=colour,
               label=name)
    pub = published_rates(anchor)
    if pub is not None:
        for e, m in zip(BUILT_IN, ("_", "x", "1", "+")):
            dp = pub[(pub.agent == "dp") & (pub.embodiment == e)].set_index("task").reindex(tasks).success_rate
            ax.scatter(x + 0.48, 100 * dp.to_numpy(dtype=float), marker=m, s=50, color="k", zorder=3,
                       label=f"published DP, {e}")
    ax.set_xticks(x, tasks, fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success % (Wilson 95%)")
    ax.set_title(f"{embodiment}: {label}", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def tracking_figure(profiles: dict[str, dict], embodiment: str, path: Path, label: str) -> None:
    """Three panels: drift under "hold where you are" (solid) and the error to a world-fixed
    target (dashed) over time; the tracking error against the reference's speed; predicted
    cost against realized error, per state."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from umiable_bench.leaderboard.tracking_profile import CANDIDATES

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for (task, p), c in zip(profiles.items(), colours):
        h = p["hold_still"]
        for kind, style in (("hold", "-"), ("fixed", "--")):
            tr = [0.0] + h[kind]["trace_mm"]  # from the start pose
            axes[0].plot(0.8 * np.arange(len(tr)), tr, style, color=c,
                         label=f"{task}, {'hold' if kind == 'hold' else 'world-fixed'}")
        s = p["speed_sweep"]
        e = np.asarray(s["errors_mm"], dtype=float)
        axes[1].errorbar(s["speeds"], np.nanmean(e, 1), yerr=[np.nanmean(e, 1) - np.nanmin(e, 1),
                                                                np.nanmax(e, 1) - np.nanmean(e, 1)],
                         color=c, marker="o", ms=3, capsize=2, label=task)
        for st in p["cost_fidelity"]["states"]:
            axes[2].scatter(st["predicted"], st["realized_mm"], s=10, color=c)
        rho = _fmt(p["cost_fidelity"]["median_spearman"], 2)
        axes[2].scatter([], [], s=10, color=c, label=f"{task} (median rho {rho})")
    axes[0].set(xlabel="time (s)", ylabel="tcp from its start (mm)", title="hold where you are / world-fixed target")
    axes[1].set(xlabel="reference speed (m/s)", ylabel="mean tcp error over a step (mm)",
                title="tracking error against speed (4 directions)")
    axes[2].set(xlabel="predicted tracking_cost", ylabel="realized mean tcp error (mm)",
                title=f"cost against execution ({CANDIDATES} references a state)")
    for ax in axes:
        ax.legend(fontsize=6, frameon=False)
    fig.suptitle(f"{embodiment}: tracking profile ({label})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def write_card(embodiment: str, runs: list[tuple[list[dict], dict[str, dict], Path]], out: Path, eadp: str,
               episodes: int, seed: int) -> list[Path]:
    """``CARD.md`` in ``out`` and each anchor's ``success.png`` and ``tracking.png`` in its
    folder (``runs``: one ``(records, profiles, folder)`` per anchor); the files written."""
    from umiable_bench.leaderboard.report import summarise

    label = (f"{episodes} episode{'s' * (episodes != 1)} per task, embodiment and agent; "
             f"seeds {seed}-{seed + episodes - 1}")
    files, parts = [out / "CARD.md"], []
    for records, profiles, folder in runs:
        words = anchor_words(_anchor_of(records))
        figs = [folder / "success.png", folder / "tracking.png"]
        success_figure(summarise(records), embodiment, eadp, figs[0], f"{label}; anchored at {words}",
                       _anchor_of(records)["kind"])
        tracking_figure(profiles, embodiment, figs[1], f"seed {seed}; anchored at {words}")
        files += figs
        parts.append((records, profiles, [str(f.relative_to(out)) for f in figs]))
    files[0].write_text(card_markdown(embodiment, parts, eadp, episodes, seed))
    return files
