"""Which code made a result: the package version, the git commit and a configuration hash.

Every episode record the leaderboard writes carries :func:`stamp`'s fields:

- ``package_version``: ``umiable_bench.__version__``;
- ``git_commit`` and ``git_dirty``: the checkout's ``HEAD`` and whether a tracked file differs
  from it, when the package runs from a git checkout of this repository; ``None`` otherwise
  (an installed wheel, or no ``git`` on the machine);
- ``config_hash``: a short sha256 of the configuration: the task's and the embodiment's
  (each one's ``provenance_config()``, :func:`object_config`), the shared scene and rates
  (:func:`scene_config`), and how a policy is deployed where that is not the default.

A configuration is declared, never found by scanning imports: ``Task.provenance_config`` and
``Embodiment.provenance_config`` give their public plain-data class attributes along the MRO
(``time_limit``, ``randomisation``, ``hole_range``, ...) and every public instance attribute
that is a dataclass or a dict (the constructor's configuration: ``IKConfig``,
``base_placement``, ``MPCConfig``, ``force_range``), :func:`public_config`; each built-in task
and embodiment adds, by name, the module constants and the assets it is built from
(``QD_MAX``, ``DISTURBANCE_RANGE``, the MJCF files). A path to a file enters as the sha256 of
its bytes, never as its location, so a checkout and a wheel of the same code agree. Arrays
and scalars set on the instance are left out: they are derived at build time or are episode
state. The hash of an object is the same before and after ``build``/``reset``. This module
imports nothing heavy (no numpy, torch or Pinocchio).
"""
from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import json
import os
import subprocess
from pathlib import Path, PurePath
from typing import Any

CONFIG_HASH_LENGTH = 12
FIELDS = ("package_version", "git_commit", "git_dirty", "config_hash")
_GIT_TIMEOUT = 10.0


class _Skip(Exception):
    """The value is not plain data (an object, a function, a module)."""


# ---------------------------------------------------------------------------- code version
def package_version() -> str:
    from umiable_bench import __version__

    return __version__


def _git(root: Path, *args: str) -> str | None:
    env = {**os.environ, "GIT_OPTIONAL_LOCKS": "0"}  # `git status` must not take the index lock
    try:
        r = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True,
                           timeout=_GIT_TIMEOUT, env=env, stdin=subprocess.DEVNULL)
    except (OSError, subprocess.SubprocessError):  # no git, not executable, hung
        return None
    return r.stdout if r.returncode == 0 else None


def git_state(root: str | Path | None = None) -> tuple[str | None, bool | None]:
    """``(commit, dirty)`` of the checkout the package was imported from, else ``(None, None)``.

    It is a checkout only if ``root`` (by default the folder above the ``umiable_bench``
    package) is the top of a git work tree: a wheel installed in a virtual environment that
    happens to sit inside some repository is not. Dirty means a tracked file differs from
    ``HEAD`` (untracked files do not count).
    """
    if root is None:
        root = Path(__file__).resolve().parent.parent
    root = Path(root).resolve()
    top = _git(root, "rev-parse", "--show-toplevel")
    if top is None or Path(top.strip()).resolve() != root:
        return None, None
    commit = _git(root, "rev-parse", "--verify", "HEAD")
    if commit is None:  # a repository without commits
        return None, None
    status = _git(root, "status", "--porcelain", "--untracked-files=no")
    return commit.strip(), (None if status is None else bool(status.strip()))


@functools.lru_cache(maxsize=None)
def code_version() -> dict[str, Any]:
    """``package_version``, ``git_commit``, ``git_dirty`` of this process (read once)."""
    commit, dirty = git_state()
    return {"package_version": package_version(), "git_commit": commit, "git_dirty": dirty}


# ---------------------------------------------------------------------------- configuration
def _plain(v: Any, top: bool = False) -> Any:
    """``v`` as canonical JSON data; :class:`_Skip` if it is not plain data.

    Nested values that are not plain data become their type's name (never a repr, which
    could hold a memory address).
    """
    if v is None or isinstance(v, (bool, str)):
        return v
    if isinstance(v, enum.Enum):
        return f"{type(v).__qualname__}.{v.name}"
    if isinstance(v, int):
        return int(v)
    if isinstance(v, float):
        return v if v == v and abs(v) != float("inf") else repr(v)
    if isinstance(v, PurePath):
        p = Path(v)
        if p.is_file():
            return {"file": p.name, "sha256": hashlib.sha256(p.read_bytes()).hexdigest()}
        return {"path": p.name}
    if type(v).__module__ == "numpy" or type(v).__module__.startswith("numpy."):
        if hasattr(v, "tolist") and hasattr(v, "dtype"):  # an array or a numpy scalar
            return _plain(v.tolist())
        raise _Skip
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {"__class__": type(v).__qualname__,
                **{f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)}}
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, (set, frozenset)):
        return sorted((_plain(x) for x in v), key=lambda x: json.dumps(x, sort_keys=True))
    if top:
        raise _Skip
    return f"<{type(v).__qualname__}>"


def _class_chain(cls: type) -> list[type]:
    """The classes of ``cls``'s MRO that belong to a project, base first (not object, ABC)."""
    return [c for c in reversed(cls.__mro__) if c.__module__ not in ("builtins", "abc")]


def _public_data(items, want=lambda name: not name.startswith("_")) -> dict[str, Any]:
    out = {}
    for name, v in items:
        if not want(name) or callable(v) or isinstance(v, (staticmethod, classmethod, property)):
            continue
        try:
            out[name] = _plain(v, top=True)
        except _Skip:
            pass
    return out


def public_config(obj: Any) -> dict[str, Any]:
    """The configuration every task and embodiment declares by default: its public plain-data
    class attributes along the MRO, and its public instance attributes that are dataclasses
    or dicts."""
    attrs: dict[str, Any] = {}
    for c in _class_chain(type(obj)):
        attrs.update(_public_data(vars(c).items()))
    inst = {k: v for k, v in vars(obj).items()
            if isinstance(v, dict) or dataclasses.is_dataclass(v) and not isinstance(v, type)}
    return {"class_attributes": attrs, "instance": _public_data(inst.items())}


def object_config(obj: Any) -> dict[str, Any]:
    """The configuration of a task or an embodiment, as canonical JSON data: its class and what
    its ``provenance_config()`` declares (module doc); an object without one, its
    :func:`public_config`."""
    cls = type(obj)
    own = getattr(obj, "provenance_config", None)
    config = own() if callable(own) else public_config(obj)
    return {"class": f"{cls.__module__}.{cls.__qualname__}", "config": _plain(config)}


def scene_config() -> dict[str, Any]:
    """What every pair shares: the physics, control and policy rates, the horizons and the
    table."""
    from umiable_bench import env, reference, scene

    return {"physics_timestep": scene.PHYSICS_TIMESTEP, "control_dt": reference.CONTROL_DT,
            "policy_dt": reference.POLICY_DT, "prediction_horizon": env.PREDICTION_HORIZON,
            "action_horizon": env.ACTION_HORIZON, "table_top_z": scene.TABLE_TOP_Z,
            "table_half_size": _plain(scene.TABLE_HALF_SIZE)}


def task_config(task: Any) -> dict[str, Any]:
    return object_config(task)


def embodiment_config(embodiment: Any) -> dict[str, Any]:
    return object_config(embodiment)


def canonical_json(data: Any) -> str:
    return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)


def config_hash(task: Any, embodiment: Any, deployment: dict[str, Any] | None = None) -> str:
    """Short sha256 of the task's and the embodiment's configuration, the scene's, and of how a
    policy is deployed on them where that is not the default (``deployment``: the commanded
    anchor and its caps; None for the measured anchor)."""
    data = {"task": task_config(task), "embodiment": embodiment_config(embodiment), "scene": scene_config()}
    if deployment:
        data["deployment"] = deployment
    blob = canonical_json(data)
    return hashlib.sha256(blob.encode()).hexdigest()[:CONFIG_HASH_LENGTH]


# ---------------------------------------------------------------------------- records
def stamp(config_hash_: str) -> dict[str, Any]:
    """The provenance fields of a record made now by this process with that configuration."""
    return {**code_version(), "config_hash": config_hash_}


def describe_code(record: dict) -> str:
    """``umiable-bench 0.1.0, commit 6e83ce6a1b2c (dirty)``: the code that made a record or a
    :func:`stamp`, without its configuration; fields it lacks read as unrecorded."""
    if not any(k in record for k in FIELDS):
        return "no version recorded (made before results were versioned)"
    ver = record.get("package_version")
    commit = record.get("git_commit")
    dirty = record.get("git_dirty")
    where = (f"commit {str(commit)[:12]}" + (" (dirty)" if dirty else "")) if commit else "not a git checkout"
    return f"umiable-bench {ver if ver is not None else '(unrecorded)'}, {where}"


def describe(record: dict) -> str:
    """``umiable-bench 0.1.0, commit 6e83ce6a1b2c (dirty), config 1a2b3c4d5e6f`` for a record
    or a :func:`stamp`; fields it lacks read as unrecorded."""
    if not any(k in record for k in FIELDS):
        return describe_code(record)
    return f"{describe_code(record)}, config {record.get('config_hash') or '(unrecorded)'}"


def same_version(record: dict, current: dict) -> bool:
    """Same package version, commit and configuration hash (``git_dirty`` is not compared: it
    says the tree had edits, not which)."""
    return all(k in record and record[k] == current[k] for k in ("package_version", "git_commit", "config_hash"))
