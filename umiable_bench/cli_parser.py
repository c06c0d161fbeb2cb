"""The ``umiable`` command's parser: its subcommands, their options and the argument types,
and how ``evaluate``'s agent options become agents (:func:`agent_specs`). The commands' bodies
are :mod:`umiable_bench.cli`'s; ``--help`` imports only this module's dependencies (argparse
and the registry's names), never torch or MuJoCo."""
from __future__ import annotations

import argparse
from pathlib import Path


# what `umiable leaderboard --profile` runs: episodes per (task, embodiment, agent)
PROFILES = {"quick": {"episodes": 5, "note": "5 episodes per pair: a smoke run whose Wilson intervals are about "
                                            "+-35 points wide; use --profile full for numbers to compare"},
            "full": {"episodes": 30, "note": "30 episodes per pair and agent, as the paper"}}
LEADERBOARD_LAMBDA = 1.5  # the paper's; on validation seeds no other beat it (docs/EADP_NOTES.md)
LEADERBOARD_SAMPLES = 8  # the cost-ranked sampler's K (docs/EADP_NOTES.md)


def _int_at_least(low: int, what: str):
    """An argparse type: an int >= ``low`` (``what`` names it in the error)."""
    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {s!r}") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"expected {what}, got {v}")
        return v
    return parse


_positive_int = _int_at_least(1, "a positive integer")
_non_negative_int = _int_at_least(0, "a non-negative integer")


def _names(kind: str, known: list[str]):
    """A comma-separated list of known names: at least one, each once (spaces around names ignored)."""
    def parse(s: str) -> list[str]:
        names = [x.strip() for x in s.split(",") if x.strip()]
        if not names:
            raise argparse.ArgumentTypeError(f"no {kind} name in {s!r}; give one or more of: {', '.join(known)}")
        for n in names:
            if n not in known:
                raise argparse.ArgumentTypeError(f"unknown {kind} {n!r}; known: {', '.join(known)}")
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise argparse.ArgumentTypeError(f"{kind} {', '.join(map(repr, twice))} given more than once in {s!r}")
        return names
    return parse




def _widths(s: str) -> tuple[int, ...]:
    try:
        dims = tuple(int(x) for x in s.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated positive integers, got {s!r}") from None
    if not dims or any(d < 1 for d in dims):
        raise argparse.ArgumentTypeError(f"expected comma-separated positive integers, got {s!r}")
    return dims


def _scales(s: str) -> list[float]:
    """Comma-separated guidance scales, each a finite number >= 0."""
    out = []
    for x in s.split(","):
        try:
            v = float(x)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated numbers >= 0, got {x.strip()!r} in {s!r}") \
                from None
        if not (v >= 0 and v != float("inf")):
            raise argparse.ArgumentTypeError(f"a guidance scale must be a finite number >= 0, got {x.strip()!r}")
        out.append(v)
    return out


def _agent_param(s: str) -> tuple[str, object]:
    import json

    key, eq, value = s.partition("=")
    if not eq or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE (VALUE in JSON, or a plain string), got {s!r}")
    try:
        return key.strip(), json.loads(value)
    except ValueError:
        return key.strip(), value


def _rotation_cap(s: str) -> float | None:
    """An argparse type: a number, or ``none`` (rotation not capped); the Anchor checks the number."""
    if s.strip().lower() == "none":
        return None
    try:
        return float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected radians or none, got {s!r}") from None


def anchor_flags(parser: argparse.ArgumentParser, both: bool = False) -> None:
    """--anchor, --anchor-cap, --anchor-rotation-cap (every command that runs episodes): where
    each action chunk is anchored (umiable_bench.anchor; checked when the Anchor is made).
    ``both``: the command can run under each anchor apart, its default."""
    from umiable_bench.anchor import ANCHOR_CAP, ANCHOR_ROTATION_CAP, ANCHORS

    parser.add_argument("--anchor", choices=ANCHORS + (("both",) if both else ()),
                        default="both" if both else "measured",
                        help="measured: each chunk relative to the measured tcp (the paper's); commanded: "
                             "relative to the pose the last chunk commanded for now, held within --anchor-cap of "
                             "the tcp" + ("; both: each apart (default)" if both else " (default measured)"))
    parser.add_argument("--anchor-cap", type=float, default=ANCHOR_CAP, metavar="M",
                        help="the commanded anchor's largest distance from the measured tcp position, metres "
                             "(default %(default)s)")
    parser.add_argument("--anchor-rotation-cap", type=_rotation_cap, default=ANCHOR_ROTATION_CAP, metavar="RAD",
                        help="the commanded anchor's largest rotation from the measured tcp's, radians, or none "
                             "(default %(default)s)")


def _resume_flags(parser: argparse.ArgumentParser, both_anchors: bool = False) -> None:
    """--fresh / --allow-mixed, --executor and --batch-envs (every evaluating command has
    them), and the anchor's flags (:func:`anchor_flags`)."""
    anchor_flags(parser, both_anchors)
    parser.add_argument("--executor", choices=["process", "ray"], default="process",
                        help="process: a local pool of --workers processes (default); ray: the same episodes as "
                             "Ray tasks, on the cluster at RAY_ADDRESS or a local Ray (pip install "
                             "'umiable-bench[ray]')")
    parser.add_argument("--batch-envs", type=_positive_int, default=1, metavar="N",
                        help="each worker steps up to N episodes of dp/eadp in lockstep, one batched policy call "
                             "per step (default 1: one episode at a time). A batched episode depends on its "
                             "batch-mates, whose seeds its record carries; resume with the same N")
    mix = parser.add_mutually_exclusive_group()
    mix.add_argument("--fresh", action="store_true",
                     help="move an existing episodes.jsonl aside (kept as a .bak) and start again")
    mix.add_argument("--allow-mixed", action="store_true",
                     help="resume over episodes made by another version of the code or configuration")


def _agent_flags(parser: argparse.ArgumentParser, agents: list[str], several: bool) -> None:
    """--agent, --guidance-scale, --gradient, --checkpoint, --agent-param (evaluate: several
    agents and lambdas; video: one of each)."""
    if several:
        parser.add_argument("--agent", type=_names("agent", agents), default=["dp"],
                            help=f"comma-separated, of: {', '.join(agents)} (default dp)")
        parser.add_argument("--guidance-scale", type=_scales, default=None, metavar="L[,L...]",
                            help="EADP's lambda; several give one eadp agent each (default 1.5, the paper's)")
    else:
        parser.add_argument("--agent", choices=agents, default="replay",
                            help="replay: the scripted demonstration played open loop; dp, eadp: the baselines with "
                                 "the shipped checkpoint (or --checkpoint), seeded as the leaderboard seeds them; "
                                 "or a registered agent (default %(default)s)")
        parser.add_argument("--guidance-scale", type=_scale, default=None, metavar="L",
                            help="EADP's lambda (default 1.5, the paper's)")
    parser.add_argument("--gradient", choices=["auto", "exact", "frozen"], default=None,
                        help="EADP's tracking-cost gradient (default auto: frozen on the UR10e, whose exact gradient "
                             "holds only ~1e-5 around a noisy sample, exact elsewhere)")
    parser.add_argument("--guidance-mode", choices=["clipped", "sample", "x0", "refine"], default=None,
                        help="eadp's guidance (default clipped: Algorithm 1 with the authors' per-waypoint clip; "
                             "sample: unclipped with a cost scale; x0: the clean-sample variant; refine: the release's "
                             "refinement, also the eadp_refine agent)")
    parser.add_argument("--guided-steps", type=_positive_int, default=None, metavar="G",
                        help="eadp/eadp_refine: guide-denoise iterations per diffusion step (refine: refinement "
                             "passes), re-noised in between (default 1)")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="dp/eadp weights (default the shipped baselines/checkpoints/<TASK>.pt)"
                             + ("; one task only" if several else ""))
    parser.add_argument("--agent-param", type=_agent_param, action="append", default=[], metavar="KEY=VALUE",
                        help="a keyword argument for the agents other than dp/eadp (VALUE in JSON); repeatable")


def _scale(s: str) -> float:
    v = _scales(s)
    if len(v) != 1:
        raise argparse.ArgumentTypeError(f"expected one guidance scale, got {s!r}")
    return v[0]


def build_parser() -> argparse.ArgumentParser:
    from umiable_bench import agent as agent_mod
    from umiable_bench import registry

    tasks, embs = list(registry.TASKS), list(registry.EMBODIMENTS)
    p = argparse.ArgumentParser(prog="umiable", description="umiable-bench: how UMI-able is a robot?")
    p.add_argument("--plugin", action="append", default=[], metavar="MODULE|FILE.py",
                   help="import a module that registers tasks, embodiments or agents (repeatable; "
                        "examples/plugin.py shows one)")
    sub = p.add_subparsers(dest="command", required=True)

    sub.add_parser("list", help="print every registered env id",
                   description="Print the gymnasium id of every registered task x embodiment pair, "
                               "umiable/<Task>-<Embodiment>-v0, one a line (with --plugin, the plug-in's too).")

    c = sub.add_parser("collect", help="record scripted demonstrations as a zarr replay buffer",
                       description="Play the scripted demonstrator (a person with the handheld gripper) on the Oracle "
                                   "(or --embodiment) for --episodes seeds from --seed and store the successful ones as a zarr "
                                   "replay buffer in Diffusion Policy's layout (data/<key>, meta/episode_ends), the "
                                   "input of `umiable train`. Resumable: rerun the same command.")
    c.add_argument("--task", required=True, choices=tasks)
    c.add_argument("--episodes", type=_positive_int, default=200, help="seeds to play (default %(default)s)")
    c.add_argument("--out", type=Path, required=True,
                   help="output .zarr directory; finished episodes wait in OUT.partial until the last "
                        "seed is done, and rerunning the same command resumes an interrupted collection")
    c.add_argument("--seed", type=int, default=0, help="first episode seed (default %(default)s)")
    c.add_argument("--obs-mode", choices=["state", "rgb"], default="state",
                   help="state: poses and keypoints; rgb: the wrist camera's images too (default %(default)s)")
    c.add_argument("--overwrite", action="store_true",
                   help="replace a dataset already at --out (when the new one is complete)")
    c.add_argument("--style", choices=["dart", "clean"], default="dart",
                   help="dart: the hand drifts off the plan by a smooth random offset and the label is the "
                        "way back, approach paths vary; clean: the plan as executed, as the first stores were "
                        "made (default %(default)s; README, 'The dataset store')")
    c.add_argument("--style-param", action="append", default=[], metavar="NAME=VALUE",
                   help="a dart parameter (pos, rot, freq=LO,HI, ramp_in, fade, contact_level, via; "
                        "repeatable; defaults in umiable_bench.tasks.perturb.DemoStyle)")
    c.add_argument("--embodiment", default="Oracle",
                   help="what holds the gripper while recording (default %(default)s, the weld that tracks "
                        "exactly; Hand, a person's force-limited hold, with --plugin umiable_bench.embodiments.hand)")

    t = sub.add_parser("train", help="train the Diffusion Policy baseline on a demonstration store",
                       description="Train DP on a store from `umiable collect`. Writes OUT/last.pt (resumable), "
                                   "OUT/history.json and, at the end, OUT/policy.pt (weights to ship). The same "
                                   "command resumes a stopped run from its last checkpoint.")
    t.add_argument("--task", required=True, choices=tasks)
    t.add_argument("--data", type=Path, default=None, help="the .zarr store (default data/<TASK>.zarr)")
    t.add_argument("--out", type=Path, required=True, help="run folder (checkpoints, history)")
    # the defaults are TrainConfig's (a test checks they agree); torch is not imported for --help
    t.add_argument("--steps", type=_positive_int, default=15000,
                   help="optimisation steps in all (default %(default)s)")
    t.add_argument("--batch-size", type=_positive_int, default=128, help="samples per step (default %(default)s)")
    t.add_argument("--lr", type=float, default=1e-3,
                   help="peak AdamW learning rate, reached after a linear warm-up over the first 500 steps (a "
                        "tenth of --steps in a shorter run), then a cosine decay to 0 at --steps (default %(default)s)")
    t.add_argument("--down-dims", type=_widths, default="32,64,128", help="U-Net widths (default %(default)s)")
    t.add_argument("--device", choices=["cpu", "cuda"], default="cpu", help="where to train (default %(default)s)")
    t.add_argument("--seed", type=_non_negative_int, default=0,
                   help="seeds the split, the initial weights, the batches and the noise (default %(default)s)")
    t.add_argument("--threads", type=_positive_int, default=1,
                   help="torch CPU threads (default %(default)s: steady on a shared machine; 2 is about 30%% "
                        "faster on an idle 2-core machine and far slower on a busy one)")
    t.add_argument("--init-from", type=Path, default=None, metavar="CKPT",
                   help="warm restart: start from this earlier run's EMA weights (its last.pt or policy.pt; "
                        "same task and network; other data is allowed and recorded) with a fresh optimiser and lr schedule")
    t.add_argument("--demo-style", choices=["dart", "clean"], default=None,
                   help="refuse a store collected with another demonstration style (default: any)")
    t.add_argument("--val-every", type=_positive_int, default=500,
                   help="steps between validations (default %(default)s)")
    t.add_argument("--save-every", type=_positive_int, default=500,
                   help="steps between checkpoints (default %(default)s)")

    r = sub.add_parser("replay", help="open-loop replay of the demonstrations on an embodiment",
                       description="Replay the scripted demonstrations open loop (their world-frame targets, no "
                                   "policy) on each embodiment and print the success table. A quick check of how "
                                   "trackable the demonstrations are; it writes no files (use `umiable evaluate "
                                   "--agent replay --out DIR` for records and a report).")
    r.add_argument("--task", type=_names("task", tasks), default=tasks, help="comma-separated (default all)")
    r.add_argument("--embodiment", type=_names("embodiment", embs), default=embs, help="comma-separated (default all)")
    r.add_argument("--episodes", type=_positive_int, default=50, help="seeds per pair (default %(default)s)")
    r.add_argument("--seed", type=_non_negative_int, default=0, help="first seed (default %(default)s)")

    lb = sub.add_parser("leaderboard", help="DP, EADP and the release's refinement on every task x embodiment pair: "
                                                  "the table and figures",
                        description="Evaluate DP, EADP (clipped Algorithm 1, lambda 1.5) and the authors' "
                                    "release's refinement (eadp_refine, lambda 1.5) with the shipped checkpoints on every "
                                    "task x embodiment pair (the replay agent, for tasks without a shipped "
                                    "checkpoint), then print the table and write leaderboard.csv, LEADERBOARD.md "
                                    "and the figures to OUT/PROFILE. Resumable: rerun the same command.")
    lb.add_argument("--profile", choices=list(PROFILES), default="quick",
                    help="; ".join(f"{k}: {v['episodes']} episodes per pair and agent" for k, v in PROFILES.items())
                    + " (default quick)")
    lb.add_argument("--episodes", type=_positive_int, default=None, help="override the profile's episode count")
    lb.add_argument("--workers", type=_positive_int, default=2, help="worker processes (default %(default)s)")
    lb.add_argument("--out", type=Path, default=Path("leaderboard/results"),
                    help="results go to OUT/PROFILE (default leaderboard/results)")
    lb.add_argument("--task", type=_names("task", tasks), default=tasks, help="comma-separated (default all)")
    lb.add_argument("--embodiment", type=_names("embodiment", embs), default=embs,
                    help="comma-separated (default all)")
    lb.add_argument("--seed", type=_non_negative_int, default=1000,
                    help="first episode seed (default 1000: the demonstrations used 0-199)")
    lb.add_argument("--notes", type=Path, default=None, metavar="FILE",
                    help="a Markdown discussion of the results (where and why they differ from the paper's), "
                         "put into LEADERBOARD.md after the comparison; rerunning with every episode done "
                         "only rewrites the report")
    _resume_flags(lb, both_anchors=True)

    agents = agent_mod.agent_names()
    ev = sub.add_parser("evaluate", help="seeded closed-loop episodes of agents on task x embodiment pairs",
                        description="Run --episodes seeded episodes (seeds --seed, --seed + 1, ...) of every "
                                    "agent on every task x embodiment pair, one record per finished episode in "
                                    "OUT/episodes.jsonl (resumable: the same command skips the episodes already "
                                    "there), then print the table and write OUT/leaderboard.csv, LEADERBOARD.md "
                                    "and success_rates.png.")
    ev.add_argument("--task", type=_names("task", tasks), required=True, help="comma-separated")
    ev.add_argument("--embodiment", type=_names("embodiment", embs), required=True, help="comma-separated")
    _agent_flags(ev, agents, several=True)
    ev.add_argument("--episodes", type=_positive_int, default=30, help="episodes per pair and agent (default 30)")
    ev.add_argument("--seed", type=_non_negative_int, default=1000,
                    help="first episode seed (default 1000: the shipped checkpoints were trained on the "
                         "demonstrations of seeds 0-199)")
    ev.add_argument("--out", type=Path, required=True, help="results folder")
    ev.add_argument("--workers", type=_positive_int, default=2, help="worker processes (default 2)")
    _resume_flags(ev)

    ab = sub.add_parser("ablate", help="EADP success against lambda on one pair (the paper's ablation)",
                        description="EADP at each --scales lambda (0: DP) on one task x embodiment pair, for each "
                                    "--gradient, the same seeds at every point; writes OUT/episodes.jsonl "
                                    "(resumable), ablation.csv, ABLATION.md and ablation.png.")
    ab.add_argument("--task", required=True, choices=tasks)
    ab.add_argument("--embodiment", default="UAMDisturbed", choices=embs, help="(default %(default)s)")
    ab.add_argument("--scales", type=_scales, default=[0.0, 0.5, 1.0, 1.5, 2.0], metavar="L[,L...]",
                    help="guidance scales (default 0,0.5,1,1.5,2 as the paper)")
    ab.add_argument("--gradient", type=_names("gradient", ["auto", "exact", "frozen"]), default=["exact"],
                    help="comma-separated gradient modes, e.g. exact,frozen (the release's beside ours); default exact")
    ab.add_argument("--checkpoint", type=Path, default=None, help="default the shipped one of --task")
    ab.add_argument("--episodes", type=_positive_int, default=30, help="episodes per point (default %(default)s)")
    ab.add_argument("--seed", type=_non_negative_int, default=1000, help="first episode seed (default %(default)s)")
    ab.add_argument("--out", type=Path, default=None, help="default leaderboard/results/ablation-TASK-EMBODIMENT")
    ab.add_argument("--workers", type=_positive_int, default=2, help="worker processes (default %(default)s)")
    _resume_flags(ab)

    v = sub.add_parser("video", help="an mp4 of one seeded episode of an agent, at real speed",
                       description="Play one episode of --agent (the demonstration replay, dp, eadp or a "
                                   "registered agent) from --seed and write it as an H.264 mp4 at real speed, the "
                                   "folder made if need be. The episode is the one `umiable evaluate` runs for "
                                   "that seed.")
    v.add_argument("--task", required=True, choices=tasks)
    v.add_argument("--embodiment", required=True, choices=embs)
    v.add_argument("--seed", type=_non_negative_int, default=0, help="the episode's seed (default %(default)s)")
    v.add_argument("--out", type=Path, required=True, help="output .mp4 (replaced if it exists)")
    _agent_flags(v, agents, several=False)
    v.add_argument("--fps", type=int, choices=[50, 25, 10, 5], default=25,
                   help="frames per simulated second; the video plays at real speed (default %(default)s)")
    v.add_argument("--width", type=_positive_int, default=640, help="pixels (default %(default)s)")
    v.add_argument("--height", type=_positive_int, default=480, help="pixels (default %(default)s)")
    v.add_argument("--max-steps", type=_positive_int, default=None,
                   help="end the episode after this many env steps (0.8 s each; default: the task's time limit)")
    anchor_flags(v)

    cd = sub.add_parser("card", help="one robot's UMI-ability card: DP and EADP against the Oracle, and how it tracks",
                        description="Run DP and EADP (lambda 1.5) with the shipped checkpoints on the robot and on "
                                    "the Oracle on the chosen tasks (resumable: rerun the same command), profile how "
                                    "the robot tracks without a policy, and write OUT/CARD.md with its UMI-ability "
                                    "and figures. A robot of your own: --plugin FILE.py, which registers it.")
    cd.add_argument("--embodiment", required=True, metavar="NAME", help="the robot (a registered embodiment)")
    cd.add_argument("--tasks", "--task", dest="task", type=_names("task", tasks), default=tasks,
                    help="comma-separated (default all)")
    cd.add_argument("--episodes", type=_positive_int, default=20,
                    help="per task, embodiment, agent and anchor (default %(default)s: about 4 minutes on 2 workers "
                         "for a robot as fast as the UR10e, 12 for one as slow as the UAM)")
    cd.add_argument("--seed", type=_non_negative_int, default=1000,
                    help="first episode seed (default 1000, the leaderboard's, so the Oracle's rates are its)")
    cd.add_argument("--guidance-scale", type=_scale, default=LEADERBOARD_LAMBDA, metavar="L",
                    help="EADP's lambda (default %(default)s, the paper's)")
    cd.add_argument("--out", type=Path, required=True, help="the card's folder")
    cd.add_argument("--workers", type=_positive_int, default=2, help="worker processes (default 2)")
    _resume_flags(cd, both_anchors=True)
    return p


# the agents that take --checkpoint, those of them that take the guidance flags, and those
# that also take --agent-param
LEARNED = ("dp", "eadp", "eadp_refine", "dp_ranked")
GUIDED = ("eadp", "eadp_refine")
PARAMETRISED = ("dp_ranked",)


def agent_specs(args: argparse.Namespace) -> list[tuple[str, dict]]:
    """``(agent, params)`` for every agent an ``evaluate`` command names (a ``ValueError``
    for options that fit none of them)."""
    names = list(args.agent)
    learned = [a for a in names if a in LEARNED]
    guided = [a for a in names if a in GUIDED]
    for flag, value in (("--guidance-scale", args.guidance_scale), ("--gradient", args.gradient),
                        ("--guided-steps", getattr(args, "guided_steps", None))):
        if value is not None and not guided:
            raise ValueError(f"{flag} is EADP's, but the agents are {', '.join(names)}; add eadp or eadp_refine")
    mode = getattr(args, "guidance_mode", None)
    if mode is not None and "eadp" not in names:
        raise ValueError(f"--guidance-mode is the eadp agent's, but the agents are {', '.join(names)}; add eadp")
    if args.checkpoint is not None:
        if not learned:
            raise ValueError(f"--checkpoint is for {'/'.join(LEARNED)}, but the agents are {', '.join(names)}")
        if len(args.task) != 1:
            raise ValueError(f"--checkpoint holds one task's weights, but the tasks are {', '.join(args.task)}")
        if not args.checkpoint.is_file():
            raise ValueError(f"--checkpoint {args.checkpoint} is not a file")
    others = dict(args.agent_param)
    if others and not [a for a in names if a not in LEARNED or a in PARAMETRISED]:
        fixed = [a for a in LEARNED if a not in PARAMETRISED]
        raise ValueError(f"--agent-param is for agents other than {'/'.join(fixed)}; use --guidance-scale, "
                         "--gradient, --guidance-mode, --guided-steps and --checkpoint for those")
    ckpt = {"checkpoint": str(args.checkpoint)} if args.checkpoint is not None else {}
    specs: list[tuple[str, dict]] = []
    for a in names:
        if a == "dp":
            specs.append(("dp", dict(ckpt)))
        elif a in GUIDED:
            kw = {"gradient": args.gradient} if args.gradient is not None else {}
            if getattr(args, "guided_steps", None) is not None:
                kw["guided_steps"] = args.guided_steps
            if a == "eadp" and mode is not None:
                kw["mode"] = mode
            for lam in args.guidance_scale or [LEADERBOARD_LAMBDA]:
                specs.append((a, {"guidance_scale": lam, **kw, **ckpt}))
        elif a in PARAMETRISED:
            specs.append((a, {**others, **ckpt}))
        else:
            specs.append((a, dict(others)))
    return specs
