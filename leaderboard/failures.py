"""How a results folder's failed episodes ended, cause first: LEADERBOARD.md's last table."""
from __future__ import annotations


def failures_markdown(records: list[dict]) -> str:
    """How the failed episodes ended, cause first, per task, embodiment and agent: a carried
    object dropped (whatever followed), another failure code (a protective stop, a crash, the
    arena left), or the time limit; and, for a task with stages (:meth:`Task.stages`), how
    many failures never reached each. Empty without a failed episode."""
    from umiable_bench.leaderboard.report import agent_label  # (report imports this module)

    rows, stages = [], []
    for r in records:
        for k in r.get("stages") or {}:
            if k not in stages:
                stages.append(k)
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        if r.get("success") is False:
            groups.setdefault((r["task"], r["embodiment"], agent_label(r)), []).append(r)
    if not groups:
        return ""
    head = "| task | embodiment | agent | failed | dropped an object | another failure code | time limit |"
    head += "".join(f" not reached: {k.replace('_', ' ')} |" for k in stages)
    lines = ["### How the failures ended (cause first: a drop before what followed)", "", head,
             "|---|---|---|---|---|---|---|" + "---|" * len(stages)]
    from umiable_bench import registry

    agents = list(dict.fromkeys(k[2] for k in groups))
    tasks, embs = list(registry.TASKS), list(registry.EMBODIMENTS)
    order = lambda k: (agents.index(k[2]), tasks.index(k[0]) if k[0] in tasks else len(tasks),  # noqa: E731
                       embs.index(k[1]) if k[1] in embs else len(embs))
    for (task, emb, agent), g in sorted(groups.items(), key=lambda kv: order(kv[0])):
        dropped = sum(r.get("dropped_at") is not None for r in g)
        coded = sum(r.get("dropped_at") is None and bool(r.get("failure")) for r in g)
        cells = [task, emb, agent, str(len(g)), str(dropped), str(coded), str(len(g) - dropped - coded)]
        for k in stages:
            seen = [r for r in g if k in (r.get("stages") or {})]
            cells.append(str(sum(r["stages"][k] is None for r in seen)) if seen else "-")
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines + rows + [""])
