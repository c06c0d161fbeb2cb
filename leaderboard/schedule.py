"""Which unit runs next and what a failure costs: one rule for every executor."""
from __future__ import annotations

from umiable_bench.leaderboard.plan import Unit
from umiable_bench.leaderboard.records import error_record

RETRIES = 1


def _describe(e: BaseException) -> str:
    text = f"{type(e).__name__}: {e}"
    return text if len(text) <= 500 else text[:497] + "..."


_DIED = "its worker process died (killed or crashed) twice"


class _Schedule:
    """Which unit starts next, and what a failure costs; one rule for every executor.

    The units start in order, at most ``workers`` at a time. A unit that failed (it raised, or
    the worker that ran it died) waits until nothing else is in flight and then runs alone, so
    that a second death is its own; after ``1 + RETRIES`` failures an episode becomes an error
    row, and a batch is split into its episodes, each a unit of its own (with its own
    attempts), so that one bad episode does not cost its batch-mates theirs. The caller asks
    :meth:`next` for a unit, submits it, and only then calls :meth:`started` (a submission
    refused by a broken pool leaves the unit where it was)."""

    def __init__(self, units: list[Unit], workers: int) -> None:
        self.workers = workers
        self.queue = list(units)[::-1]  # pop() from the end: the units in order
        self.retries: list[Unit] = []  # each runs alone
        self.failures: dict[Unit, int] = {}
        self.alone = False  # a retry is in flight: nothing may start beside it
        self._from: list[Unit] | None = None

    def pending(self) -> bool:
        return bool(self.queue or self.retries)

    def next(self, running: int) -> Unit | None:
        if not running:
            self.alone = False
        self._from = None
        if self.retries:
            self._from = None if running else self.retries
        elif not self.alone and self.queue and running < self.workers:
            self._from = self.queue
        return self._from[-1] if self._from else None

    def started(self) -> None:
        self.alone = self._from is self.retries
        self._from.pop()
        self._from = None

    def failed(self, unit: Unit, why: str) -> list[dict]:
        """Charge ``unit`` an attempt: the error rows of a single episode that has none left
        (a spent batch is split and queued next, episode by episode), else none (it reruns)."""
        self.failures[unit] = self.failures.get(unit, 0) + 1
        if self.failures[unit] <= RETRIES:
            self.retries.append(unit)
            return []
        if len(unit.jobs) > 1:  # its members on disk already are not run again
            self.queue += [Unit((j,), unit.batch_envs) for j in reversed(unit.jobs) if j.seed in unit.write]
            return []
        return [error_record(unit.jobs[0], why, unit)]

