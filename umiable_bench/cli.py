"""The ``umiable`` command: list, collect, train, replay, evaluate, leaderboard, video."""
from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

from umiable_bench.cli_parser import (GUIDED, LEADERBOARD_LAMBDA, LEADERBOARD_SAMPLES, LEARNED, PROFILES,  # noqa: F401
                                     agent_specs, build_parser)


def _probe_write(folder: Path) -> None:
    """Make ``folder`` (and its parents) and write and remove a file in it: the ``OSError``
    a run would meet at its first write (a file in the way, a read-only folder, no space)."""
    import tempfile

    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=folder, prefix=".write-test-"):
        pass


def out_error(command: str, out: Path, flag: str = "--out", prog: str | None = None) -> str | None:
    """The one-line error for an output folder that cannot be written, else None (``prog``
    names the command in it; default ``umiable COMMAND``)."""
    prog = prog or f"umiable {command}"
    if out.exists() and not out.is_dir():
        return f"{prog}: error: {flag} {out} is a file, not a folder"
    try:
        _probe_write(out)
    except OSError as e:
        why = e.strerror or str(e)
        where = f" ({e.filename})" if e.filename and str(e.filename) != str(out) else ""
        return f"{prog}: error: cannot write results to {flag} {out}: {why}{where}"
    return None


def _report_error(args: argparse.Namespace, e: OSError) -> int:
    print(f"umiable {args.command}: error: the episodes are kept, but the report could not be written: {e}",
          file=sys.stderr)
    return 2


def _fresh(args: argparse.Namespace, out: Path) -> None:
    from umiable_bench.leaderboard.evaluate import start_fresh

    if args.fresh:
        backup = start_fresh(out)
        if backup is not None:
            print(f"moved the old results aside to {backup}", file=sys.stderr)


@contextlib.contextmanager
def _one_line_warnings(prog: str):
    """A torn last line of a results file (:class:`~umiable_bench.leaderboard.records.TornLineWarning`)
    said as one line, ``PROG: warning: ...`` on stderr, not as Python's warning with its source line."""
    import warnings

    shown = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        from umiable_bench.leaderboard.records import TornLineWarning

        if issubclass(category, TornLineWarning):
            print(f"{prog}: warning: {message}", file=sys.stderr if file is None else file)
        else:
            shown(message, category, filename, lineno, file, line)

    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = shown


def anchor_of(args: argparse.Namespace, kind: str | None = None):
    """The :class:`~umiable_bench.anchor.Anchor` of a command's --anchor flags, or of ``kind``
    with their caps (a ``ValueError`` naming a bad cap)."""
    from umiable_bench.anchor import Anchor

    return Anchor(kind or args.anchor, args.anchor_cap, args.anchor_rotation_cap)


def _run_jobs(args: argparse.Namespace, jobs, out: Path, prog: str | None = None, anchor=None) -> list[dict] | int:
    """``--fresh``, then the jobs into ``out``: their records, or the exit code of a refusal
    (another version, a bad line: 2) or of Ctrl-C (130), said in one line (``prog`` names the
    command in it; default ``umiable COMMAND``)."""
    from umiable_bench.leaderboard.evaluate import EpisodesFileError, PreflightError, VersionMismatchError, evaluate

    from umiable_bench.leaderboard.plan import with_anchor

    prog = prog or f"umiable {args.command}"
    try:
        jobs = with_anchor(jobs, anchor if anchor is not None else anchor_of(args))
    except ValueError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    bad = out_error(args.command, out, prog=prog)
    if bad:
        print(bad, file=sys.stderr)
        return 2
    _fresh(args, out)
    try:
        with _one_line_warnings(prog):
            return evaluate(jobs, out, workers=args.workers, allow_mixed=args.allow_mixed, executor=args.executor,
                            batch_envs=args.batch_envs)
    except (EpisodesFileError, VersionMismatchError, PreflightError, OSError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:  # SIGINT or SIGTERM (signals.Interrupted), or Ctrl-C outside the run
        from umiable_bench.signals import Interrupted

        what, code = (str(e), e.exit_code) if isinstance(e, Interrupted) else ("interrupted", 130)
        print(f"{what}: the finished episodes are in {out}; rerun the same command to go on", file=sys.stderr)
        return code


def _evaluate(args: argparse.Namespace) -> int:
    from umiable_bench.leaderboard.evaluate import plan_jobs
    from umiable_bench.leaderboard.report import write_report

    try:
        jobs = plan_jobs(agent_specs(args), args.task, args.embodiment, args.episodes, args.seed)
    except ValueError as e:
        print(f"umiable evaluate: error: {e}", file=sys.stderr)
        return 2
    records = _run_jobs(args, jobs, args.out)
    if isinstance(records, int):
        return records
    try:
        report = write_report(records, args.out)
    except OSError as e:
        return _report_error(args, e)
    print(report.markdown)
    errors = sum(r.get("success") is None for r in records)
    if errors:
        print(f"{errors} episode(s) could not be run (error rows, see their 'error' field in "
              f"{args.out / 'episodes.jsonl'})", file=sys.stderr)
    print("wrote " + ", ".join(map(str, report.files)))
    return 0


def leaderboard_jobs(tasks: list[str], embodiments: list[str], episodes: int, seed: int):
    """The leaderboard's jobs: DP, EADP (clipped Algorithm 1, lambda 1.5), the release's
    refinement (``eadp_refine``, lambda 1.5) and the cost-ranked sampler (``dp_ranked``, 8
    samples) on every task with a shipped checkpoint, the replay agent on the others; and the
    tasks that lack one."""
    from umiable_bench.baselines.policy import checkpoint_path
    from umiable_bench.leaderboard.evaluate import plan_jobs

    learned = [t for t in tasks if checkpoint_path(t).is_file()]
    missing = [t for t in tasks if t not in learned]
    jobs = []
    if learned:
        jobs += plan_jobs(["dp", ("eadp", {"guidance_scale": LEADERBOARD_LAMBDA}),
                           ("eadp_refine", {"guidance_scale": LEADERBOARD_LAMBDA}),
                           ("dp_ranked", {"samples": LEADERBOARD_SAMPLES})], learned, embodiments,
                          episodes, seed)
    if missing:
        jobs += plan_jobs(["replay"], missing, embodiments, episodes, seed)
    return jobs, missing


def _leaderboard(args: argparse.Namespace) -> int:
    from umiable_bench.anchor import anchor_words
    from umiable_bench.leaderboard.report import write_report

    profile = PROFILES[args.profile]
    episodes = args.episodes or profile["episodes"]
    out = args.out / args.profile
    if args.notes is not None and not args.notes.is_file():
        print(f"umiable leaderboard: error: --notes {args.notes} is not a file", file=sys.stderr)
        return 2
    jobs, missing = leaderboard_jobs(args.task, args.embodiment, episodes, args.seed)
    if missing:
        print(f"no shipped checkpoint for {', '.join(missing)} (make checkpoints TASKS=... OVERWRITE=1 makes them): "
              "the open-loop replay of the scripted demonstrations is evaluated there instead", file=sys.stderr)
    try:
        kinds = ["measured", "commanded"] if args.anchor == "both" else [args.anchor]
        anchors = [anchor_of(args, k) for k in kinds]
    except ValueError as e:
        print(f"umiable leaderboard: error: {e}", file=sys.stderr)
        return 2
    argv = " ".join(sys.argv[1:]) if sys.argv and sys.argv[0].endswith(("cli.py", "umiable")) else ""
    per_pair = f"{episodes} episode{'s' * (episodes != 1)} per pair"
    header = (f"Profile `{args.profile}`: {profile['note'] if args.episodes is None else per_pair}; "
              f"seeds {args.seed}-{args.seed + episodes - 1}."
              + (f" Made by `umiable {argv}`." if argv else "")
              + (f" Replay (no shipped checkpoint): {', '.join(missing)}." if missing else ""))
    notes = args.notes.read_text(encoding="utf-8") if args.notes is not None else ""
    summaries, files = {}, []
    for anchor in anchors:  # each anchor's episodes and report apart: a table mixes no anchors
        folder = out / anchor.kind if len(anchors) > 1 else out
        records = _run_jobs(args, jobs, folder, anchor=anchor)
        if isinstance(records, int):
            return records
        where = f" Each chunk anchored at {anchor_words(anchor.config())}." if len(anchors) > 1 else ""
        try:
            report = write_report(records, folder, header=header + where, notes="" if len(anchors) > 1 else notes)
        except OSError as e:
            return _report_error(args, e)
        print(header + where + "\n\n" + report.markdown)
        summaries[anchor_words(anchor.config())] = report.summary
        files += report.files
    if len(anchors) > 1:
        from umiable_bench.leaderboard.report import anchors_markdown

        table = anchors_markdown(summaries)
        try:
            (out / "ANCHORS.md").write_text("# umiable-bench leaderboard under each anchor\n\n" + header + "\n\n"
                                            + table + "\n" + (notes.strip() + "\n" if notes.strip() else ""))
        except OSError as e:
            return _report_error(args, e)
        print(table)
        files.append(out / "ANCHORS.md")
    print("wrote " + ", ".join(map(str, files)))
    return 0


def _ablate(args: argparse.Namespace) -> int:
    from umiable_bench.leaderboard.ablation import ablation_figure, ablation_jobs, ablation_markdown, ablation_table

    out = args.out or Path("leaderboard/results") / f"ablation-{args.task}-{args.embodiment}"
    if args.checkpoint is not None and not args.checkpoint.is_file():
        print(f"umiable ablate: error: --checkpoint {args.checkpoint} is not a file", file=sys.stderr)
        return 2
    jobs = ablation_jobs(args.task, args.embodiment, args.scales, args.gradient, args.episodes, args.seed,
                         args.checkpoint)
    records = _run_jobs(args, jobs, out)
    if isinstance(records, int):
        return records
    from umiable_bench.anchor import anchor_words

    table = ablation_table(records)
    kept = records[0].get("anchor") if records else None  # one anchor per folder (records.check_anchor)
    anchor = anchor_words(kept) if kept and kept.get("kind") != "measured" else None
    md = ablation_markdown(table, args.task, args.embodiment, anchor)
    try:
        table.to_csv(out / "ablation.csv", index=False)
        (out / "ABLATION.md").write_text(md)
        ablation_figure(table, out / "ablation.png", args.task, args.embodiment, anchor)
    except OSError as e:
        return _report_error(args, e)
    print(md)
    print(f"wrote {out / 'ablation.csv'}, {out / 'ABLATION.md'}, {out / 'ablation.png'}")
    return 0


def _card(args: argparse.Namespace) -> int:
    from umiable_bench import registry
    from umiable_bench.leaderboard.card import card_jobs, tracking_profiles, write_card

    prog = "umiable card"
    if args.embodiment not in registry.EMBODIMENTS:
        print(f"{prog}: error: --embodiment {args.embodiment!r} is not registered; registered: "
              f"{', '.join(registry.EMBODIMENTS)} (a robot of your own: --plugin FILE.py)", file=sys.stderr)
        return 2
    if "Oracle" not in registry.EMBODIMENTS:
        print(f"{prog}: error: no Oracle registered: a card measures the robot against it", file=sys.stderr)
        return 2
    try:
        jobs = card_jobs(args.embodiment, args.task, args.episodes, args.seed, args.guidance_scale)
        kinds = ["measured", "commanded"] if args.anchor == "both" else [args.anchor]
        anchors = [anchor_of(args, k) for k in kinds]
    except ValueError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    bad = out_error("card", args.out, prog=prog)
    if bad:
        print(bad, file=sys.stderr)
        return 2
    runs = []
    for anchor in anchors:  # each anchor's episodes apart: a file holds one anchor
        folder = args.out / anchor.kind if len(anchors) > 1 else args.out
        records = _run_jobs(args, jobs, folder, prog=prog, anchor=anchor)
        if isinstance(records, int):
            return records
        runs.append((records, anchor, folder))
    try:
        eadp = f"eadp(guidance_scale={args.guidance_scale})"
        runs = [(records, tracking_profiles(args.embodiment, args.task, args.seed, folder, anchor), folder)
                for records, anchor, folder in runs]
        files = write_card(args.embodiment, runs, args.out, eadp, args.episodes, args.seed)
    except OSError as e:
        return _report_error(args, e)
    except KeyboardInterrupt:
        print(f"interrupted: the finished episodes and profiles are in {args.out}; rerun the same command to go on",
              file=sys.stderr)
        return 130
    print(files[0].read_text())
    print("wrote " + ", ".join(map(str, files)))
    return 0


def load_plugin(spec: str) -> None:
    """Import a user's module (a dotted name, or a ``.py`` file, imported by its stem with
    its folder put on ``sys.path`` so worker processes can import it too) for the tasks,
    embodiments and agents it registers."""
    import importlib

    path = Path(spec)
    if spec.endswith(".py"):
        if not path.is_file():
            raise SystemExit(f"umiable: error: --plugin {spec}: no such file")
        folder = str(path.resolve().parent)
        if folder not in sys.path:
            sys.path.insert(0, folder)
        spec = path.stem
    try:
        if spec in sys.modules:  # imported before: run its registrations again
            importlib.reload(sys.modules[spec])
        else:
            importlib.import_module(spec)
    except ImportError as e:
        raise SystemExit(f"umiable: error: --plugin {spec}: {e}") from None
    except Exception as e:  # the plug-in's own code failed on import: one line, not its traceback
        raise SystemExit(f"umiable: error: --plugin {spec} failed on import: {type(e).__name__}: {e}") from None


def _plugins(argv: list[str]) -> list[str]:
    """The ``--plugin`` values at the front of ``argv`` (read before the real parse, whose
    name choices they extend), and ``argv`` without them."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--plugin", action="append", default=[])
    known, rest = pre.parse_known_args(argv)
    for spec in known.plugin:
        load_plugin(spec)
    return rest


def main(argv: list[str] | None = None) -> int:
    import umiable_bench  # noqa: F401  (registers everything)

    argv = _plugins(list(sys.argv[1:] if argv is None else argv))
    args = build_parser().parse_args(argv)
    if args.command == "list":
        from umiable_bench import registry

        print("\n".join(registry.env_ids()))
        return 0
    if args.command == "collect":
        from umiable_bench.collect import CollectionInterrupted, collect
        from umiable_bench.replay_writer import ResumeMismatchError

        if args.seed < 0:
            print(f"umiable collect: error: --seed must be >= 0, got {args.seed}", file=sys.stderr)
            return 2
        try:
            style = _demo_style(args.style, args.style_param)
        except ValueError as e:
            print(f"umiable collect: error: {e}", file=sys.stderr)
            return 2
        from umiable_bench import registry

        if args.embodiment not in registry.EMBODIMENTS:
            print(f"umiable collect: error: --embodiment {args.embodiment!r} is not registered; registered: "
                  f"{', '.join(registry.EMBODIMENTS)} (a plug-in's with --plugin MODULE, e.g. Hand with "
                  "--plugin umiable_bench.embodiments.hand)", file=sys.stderr)
            return 2
        try:
            s = collect(args.task, args.episodes, args.out, seed=args.seed, obs_mode=args.obs_mode,
                        overwrite=args.overwrite, style=style, embodiment=args.embodiment)
        except CollectionInterrupted as e:
            print(e, file=sys.stderr)
            return e.exit_code
        except KeyboardInterrupt:  # before the collection started
            print("interrupted: no episode was run", file=sys.stderr)
            return 130
        except (OSError, ResumeMismatchError) as e:  # refused before the first episode
            print(f"umiable collect: error: {e}", file=sys.stderr)
            return 1

        print(f"{s['task']}: {s['successful']}/{s['attempted']} successful demonstrations -> {s['out']} "
              f"(strategies: {', '.join(s['strategies'])})")
        return 0
    if args.command == "train":
        return _train(args)
    if args.command == "replay":
        from umiable_bench.leaderboard.report import markdown, summarise
        from umiable_bench.replay import replay

        records = []
        for t in args.task:
            for e in args.embodiment:
                records += [{"agent": "replay", **r} for r in replay(t, e, range(args.seed, args.seed + args.episodes))]
        print(markdown(summarise(records)))
        return 0
    if args.command == "evaluate":
        return _evaluate(args)
    if args.command == "leaderboard":
        return _leaderboard(args)
    if args.command == "ablate":
        return _ablate(args)
    if args.command == "card":
        return _card(args)
    if args.command == "video":
        from umiable_bench.video import record_episode

        from umiable_bench.leaderboard.executors import single_thread

        single_thread()  # as the evaluator's workers: the thread count changes float32 rounding
        one = argparse.Namespace(**{**vars(args), "agent": [args.agent], "task": [args.task],
                                    "guidance_scale": None if args.guidance_scale is None else [args.guidance_scale]})
        try:
            (name, params), = agent_specs(one)
            s = record_episode(args.task, args.embodiment, args.seed, args.out, agent=name, agent_params=params,
                               fps=args.fps, width=args.width, height=args.height, max_steps=args.max_steps,
                               anchor=anchor_of(args))
        except (OSError, ValueError, TypeError) as e:
            print(f"umiable video: error: {' '.join(str(e).split())}", file=sys.stderr)
            return 2
        outcome = "success" if s["success"] else (f"failure ({s['failure']})" if s["failure"] else "no success")
        print(f"{s['task']}-{s['embodiment']} seed {s['seed']} ({s['agent']}): {outcome} after {s['sim_time']:.1f} s "
              f"({s['steps']} step{'s' * (s['steps'] != 1)}); {s['frames']} frame{'s' * (s['frames'] != 1)} at "
              f"{s['fps']:g} fps -> {s['out']}")
        return 0
    return 2


def _demo_style(name: str, params: list[str]):
    """``--style`` and its ``--style-param NAME=VALUE`` as a DemoStyle (a ValueError names
    what is wrong)."""
    import dataclasses

    from umiable_bench.tasks.perturb import DemoStyle

    known = [f.name for f in dataclasses.fields(DemoStyle) if f.name != "name"]
    kw: dict = {}
    for item in params:
        key, sep, value = item.partition("=")
        if not sep or key not in known:
            raise ValueError(f"--style-param {item!r}: expected NAME=VALUE with NAME one of {known}")
        try:
            kw[key] = tuple(float(x) for x in value.split(",")) if key == "freq" else float(value)
        except ValueError:
            raise ValueError(f"--style-param {item!r}: {value!r} is not a number") from None
    if kw and name != "dart":
        raise ValueError(f"--style-param applies to --style dart, not {name}")
    return DemoStyle(name, **kw)


def _train(args: argparse.Namespace) -> int:
    from umiable_bench.baselines.checkpoint import CheckpointError
    from umiable_bench.baselines.train import TrainConfig, TrainingInterrupted, train

    data = args.data if args.data is not None else Path("data") / f"{args.task}.zarr"
    try:
        cfg = TrainConfig(task=args.task, data=data, out=args.out, steps=args.steps, batch_size=args.batch_size,
                          lr=args.lr, down_dims=args.down_dims, device=args.device, seed=args.seed,
                          threads=args.threads, val_every=args.val_every, save_every=args.save_every,
                          init_from=args.init_from, demo_style=args.demo_style)
        s = train(cfg)
    except TrainingInterrupted as e:
        print(e, file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:  # before training started, or a second Ctrl-C
        print(f"interrupted; the last checkpoint in {args.out} (if any) stands: rerun the same command to resume",
              file=sys.stderr)
        return 130
    except (OSError, ValueError, CheckpointError, FloatingPointError) as e:
        print(f"umiable train: error: {e}", file=sys.stderr)
        return 1
    loss = f", train loss {s['train_loss']:.4f}" if s["train_loss"] is not None else ""
    val = f", val loss {s['val_loss']:.4f}, val position error {s['val_pos_err_mm']:.1f} mm" if s["val_loss"] else ""
    speed = f", {s['steps_per_s']:.2f} steps/s" if s["steps_per_s"] else ""
    print(f"{s['task']}: {s['steps']} step{'s' * (s['steps'] != 1)} ({s['params'] / 1e6:.2f} M parameters, "
          f"batch {s['batch_size']})"
          f"{loss}{val}; {s['elapsed_s'] / 60:.1f} min in all{speed} -> {s['policy']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
