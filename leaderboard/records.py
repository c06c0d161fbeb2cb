"""The episodes file: reading it (torn last lines, bad lines as errors naming them), moving
it aside, and the checks that refuse to mix records of another code version, other weights
or another batch size into it. See :mod:`umiable_bench.leaderboard.evaluate`."""
from __future__ import annotations

import json
import os
import time
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Iterable

from umiable_bench.leaderboard.plan import BATCH_FIELD, BATCH_SEEDS_FIELD, Job, Unit, _key, multi_env, params_key

EPISODES_FILE = "episodes.jsonl"


# what a record needs to be resumed from and reported (the provenance fields are checked
# separately: a record without them is from another version, not a broken line)
REQUIRED_FIELDS = ("agent", "task", "embodiment", "seed", "success", "tracking_error_mean",
                   "tracking_error_max")


# an episode that failed twice: success is null and ``error`` says why
ERROR_FIELD = "error"


_FIELD_TYPES = {"agent": (str,), "task": (str,), "embodiment": (str,), "seed": (int,), "success": (bool, type(None)),
                "tracking_error_mean": (int, float, type(None)), "tracking_error_max": (int, float, type(None))}


_JSON_NAME = {str: "a string", int: "an integer", bool: "true or false", float: "a number", type(None): "null"}


class EpisodesFileError(ValueError):
    """A line of an episodes file that is not a valid record (the message names file and line)."""


class VersionMismatchError(RuntimeError):
    """The episodes file holds records made by another version of the code or configuration."""


class TornLineWarning(UserWarning):
    """An episodes file ends in an unterminated, unreadable line (a writer killed mid-line)."""


def _parse(path: Path, lineno: int, line: bytes) -> dict:
    def bad(why: str) -> EpisodesFileError:
        text = line.decode("utf-8", "replace")
        text = text if len(text) <= 120 else text[:117] + "..."
        return EpisodesFileError(f"{path}, line {lineno}: {why}: {text!r}. The other lines are left as they "
                                 "are; fix or delete this one (or pass --fresh to move the file aside and start "
                                 "again)")

    try:
        r = json.loads(line)
    except ValueError as e:  # JSONDecodeError and UnicodeDecodeError
        raise bad(f"not JSON ({e})") from None
    if not isinstance(r, dict):
        raise bad(f"not a JSON object but a {type(r).__name__}")
    missing = [f for f in REQUIRED_FIELDS if f not in r]
    if missing:
        raise bad(f"record missing the field(s) {', '.join(missing)}")
    for f, types in _FIELD_TYPES.items():
        v = r[f]
        if not isinstance(v, types) or (isinstance(v, bool) and bool not in types):
            raise bad(f"field {f!r} is {v!r}, expected {' or '.join(_JSON_NAME[t] for t in types)}")
    n = r.get(BATCH_FIELD, 1)
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise bad(f"field {BATCH_FIELD!r} is {n!r}, expected a positive integer")
    if BATCH_SEEDS_FIELD in r:
        seeds = r[BATCH_SEEDS_FIELD]
        if not isinstance(seeds, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in seeds) \
                or r["seed"] not in seeds or len(set(seeds)) != len(seeds):
            raise bad(f"field {BATCH_SEEDS_FIELD!r} is {seeds!r}, expected a list of distinct integer seeds with "
                      f"the record's own ({r['seed']})")
    return r


def _scan(path: Path) -> tuple[list[tuple[int, dict]], int | None, bytes]:
    """``([(line number, record)], torn, tail)``: every complete record (first of duplicates),
    and the byte offset at which an unterminated, unreadable last line ``tail`` starts (None
    if there is none). A terminated line that is not a record raises :class:`EpisodesFileError`."""
    if not path.exists():
        return [], None, b""
    raw = path.read_bytes()
    lines = raw.split(b"\n")
    tail = lines.pop()  # b"" when the file ends with a newline
    out, seen = [], set()

    def add(n: int, r: dict) -> None:
        if _key(r) not in seen:
            seen.add(_key(r))
            out.append((n, r))

    for n, line in enumerate(lines, 1):
        if line.strip():
            add(n, _parse(path, n, line))
    torn = None
    if tail.strip():
        try:
            add(len(lines) + 1, _parse(path, len(lines) + 1, tail))  # complete but for its newline: kept
        except EpisodesFileError:
            torn = len(raw) - len(tail)
    return out, torn, tail


def _repair(path: Path, torn: int | None, tail: bytes) -> None:
    """Cut an unreadable unterminated last line off, or end a complete one with its newline."""
    if torn is not None:
        with open(path, "r+b") as f:
            f.truncate(torn)
    elif tail.strip():
        with open(path, "ab") as f:
            f.write(b"\n")


def read_episodes(path: Path, repair: bool = False) -> list[dict]:
    """Complete records in ``path`` (first of duplicates).

    An unterminated last line that does not parse was torn by a killed writer: it is skipped
    with a :class:`TornLineWarning` (with ``repair``, cut off the file; its episode runs
    again). Any other line that is not a record is an :class:`EpisodesFileError` naming the
    line, raised before the file is touched.
    """
    path = Path(path)
    recs, torn, tail = _scan(path)
    if torn is not None:
        n = path.read_bytes()[:torn].count(b"\n") + 1
        warnings.warn(f"{path}, line {n}: dropped a torn last line ({len(tail)} bytes, no newline: a run "
                      f"killed mid-write){'; it was cut off and its episode will be run again' if repair else ''}",
                      TornLineWarning, stacklevel=2)
    if repair:
        _repair(path, torn, tail)
    return [r for _, r in recs]


def start_fresh(out_dir: str | Path) -> Path | None:
    """Move ``out_dir/episodes.jsonl`` aside (never deleted, never over another backup);
    returns where it went, or None if there was none."""
    path = Path(out_dir) / EPISODES_FILE
    if not path.exists():
        return None
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    for i in range(1000):
        backup = path.with_name(f"{path.name}.{stamp}{f'-{i}' if i else ''}.bak")
        if not backup.exists():
            os.rename(path, backup)
            return backup
    raise FileExistsError(f"too many backups of {path} from {stamp}")


def _current_versions(pairs: Iterable[tuple[str, str]], anchor: dict[str, Any] | None = None
                      ) -> dict[tuple[str, str], dict]:
    """The provenance this run stamps on each (task, embodiment) under ``anchor`` (a
    :meth:`~umiable_bench.anchor.Anchor.config`; None or the measured one: the hash as it
    always was): see :mod:`umiable_bench.provenance`."""
    from umiable_bench import provenance, registry

    deployment = None if anchor is None or anchor["kind"] == "measured" else {"anchor": anchor}
    out = {}
    for t, e in pairs:
        try:
            h = provenance.config_hash(registry.make_task(t), registry.make_embodiment(e), deployment)
        except ValueError:  # a record of a task or embodiment this code does not have
            h = None
        out[(t, e)] = provenance.stamp(h)
    return out


def check_versions(path: Path, records: list[tuple[int, dict]], current: dict[tuple[str, str], dict]) -> None:
    """Raise :class:`VersionMismatchError` if a record was made by another version than ``current``."""
    from umiable_bench import provenance

    groups: dict[tuple[str, str], list[tuple[int, dict]]] = {}
    for n, r in records:
        cur = current[(r["task"], r["embodiment"])]
        if not provenance.same_version(r, cur):
            groups.setdefault((provenance.describe(r), provenance.describe(cur)), []).append((n, r))
    if not groups:
        return
    n_bad = sum(len(g) for g in groups.values())
    lines = [f"{path} holds {n_bad} of {len(records)} episode{'s' * (len(records) != 1)} made by another version "
             "than this run:"]
    for (old, new), g in list(groups.items())[:5]:
        n, r = g[0]
        more = f" and {len(g) - 1} more" if len(g) > 1 else ""
        lines += [f"  line {n} ({r['agent']} {r['task']}-{r['embodiment']} seed {r['seed']}){more}: {old}",
                  f"    this run: {new}"]
    if len(groups) > 5:
        lines.append(f"  ... and {len(groups) - 5} more combinations")
    lines.append("Resuming would mix them: pass --fresh to move the file aside (it is kept) and start again, "
                 "or --allow-mixed to add to it anyway.")
    raise VersionMismatchError("\n".join(lines))


def check_anchor(path: Path, records: list[tuple[int, dict]], anchor: dict[str, Any]) -> None:
    """Raise :class:`VersionMismatchError` if a record was deployed under another anchor than
    ``anchor`` (a record without one was made under the measured anchor)."""
    other = [(n, r) for n, r in records if r.get("anchor", {"kind": "measured"}) != anchor]
    if other:
        n, r = other[0]
        raise VersionMismatchError(
            f"{path} holds {len(other)} episode{'s' * (len(other) != 1)} deployed under another anchor than this "
            f"run's {anchor} (line {n}: {r.get('anchor', {'kind': 'measured'})}): a table mixes no anchors; "
            "choose another --out, or pass --fresh to move the file aside (it is kept)")


def check_weights(path: Path, records: list[tuple[int, dict]],
                  prepared: Mapping[tuple[str, str, str], Mapping[str, Any]]) -> None:
    """Raise :class:`VersionMismatchError` if a finished record of an (agent, params, task)
    was made with other weights (another ``checkpoint_sha``, or whatever else the agent's
    ``prepare`` names) than this run's: a checkpoint retrained into the same file."""
    bad: list[tuple[int, dict, str, Any, Any]] = []
    for n, r in records:
        ident = prepared.get((r["agent"], params_key(r.get("agent_params")), r["task"]), {})
        for field, value in ident.items():
            if r.get("success") is not None and r.get(field) != value:
                bad.append((n, r, field, r.get(field), value))
                break
    if not bad:
        return
    n, r, field, old, new = bad[0]
    more = f" and {len(bad) - 1} more" if len(bad) > 1 else ""
    raise VersionMismatchError(
        f"{path} holds {len(bad)} of {len(records)} episode{'s' * (len(records) != 1)} made with other weights "
        f"than this run: line {n} "
        f"({r['agent']}{' ' + params_key(r.get('agent_params')) if r.get('agent_params') else ''} "
        f"{r['task']}-{r['embodiment']} seed {r['seed']}){more} has {field} {old!r}, this run "
        f"{new!r}. Resuming would mix them: pass --fresh to move the file aside (it is kept) and start again, "
        "or --allow-mixed to add to it anyway.")


def _job_fields(job: Job) -> dict[str, Any]:
    out: dict[str, Any] = {"agent": job.agent}
    if job.params:
        out["agent_params"] = job.agent_params
    out["anchor"] = job.anchor_config
    return out


def error_record(job: Job, error: str, unit: Unit | None = None) -> dict[str, Any]:
    """The row of an episode that could not be run (twice): success null, the reason kept."""
    return {**_job_fields(job), "task": job.task, "embodiment": job.embodiment, "seed": job.seed,
            "success": None, "tracking_error_mean": None, "tracking_error_max": None, ERROR_FIELD: error,
            **(unit.fields() if unit else {})}


def check_batching(path: Path, records: list[tuple[int, dict]], batch_envs: int) -> None:
    """Raise :class:`VersionMismatchError` if a record was run with another batch size than
    this run gives its agent: batched episodes depend on their batch-mates, so a file holds
    one way of running each agent (records of agents this code does not know are left be)."""
    from umiable_bench import agent as agent_mod

    bad: dict[tuple[str, int, int], list[tuple[int, dict]]] = {}
    wants = {a: batch_envs if multi_env(a) else 1 for a in {r["agent"] for _, r in records} if a in agent_mod.AGENTS}
    for n, r in records:
        if r["agent"] not in wants:
            continue
        want = wants[r["agent"]]
        have = r.get(BATCH_FIELD, 1)
        if have != want:
            bad.setdefault((r["agent"], have, want), []).append((n, r))
    if not bad:
        return
    lines = [f"{path} holds episodes run with another batch size (--batch-envs) than this run:"]
    for (agent, have, want), g in bad.items():
        lines.append(f"  {len(g)} {agent} episode(s) with batch_envs {have} (first on line {g[0][0]}); "
                     f"this run: {want}")
    lines.append("A batched episode depends on its batch-mates: pass the same --batch-envs to resume, --fresh "
                 "to move the file aside (it is kept) and start again, or --allow-mixed to add to it anyway.")
    raise VersionMismatchError("\n".join(lines))

