"""The one periodic-chore runner: the loop, the batch sizes, the lock order and the figures.

A sweep is `sweep(session, batch) -> int`: in the session's transaction it handles at most `batch`
rows (applies a default reward, deletes a closed decision, ...) and returns how many it handled.
A chore is a name, a batch size (a field of Settings) and its sweeps: one per API that keeps such
rows (the /v1 policies' decisions, the Personalizer loops' events), under one name and one setting.
The runner runs each sweep in one short transaction after another until one handles fewer than
`batch` (nothing more is due now), so that no transaction holds SQLite's write lock or
PostgreSQL's row locks for long, and returns the total. Every worker process runs every chore, one
round every `PGS_DEFAULT_REWARD_INTERVAL_SECONDS` (service/chores/schedule.py).

Locks: several workers sweep at once, and clients write the same rows. Every sweep keeps two rules,
with two helpers of service/db.py (there so that the features' sweeps import nothing of this
package, which imports them), which are the writer's order too (service/policies/writes.py prefetch:
decisions, episodes, then policies, each table in id order), so no two transactions ever wait for
each other in a cycle:

* `take`: the rows a sweep handles are taken `FOR UPDATE SKIP LOCKED` on PostgreSQL. A row another
  transaction holds (another worker's batch, a client's reward in flight) is skipped, never waited
  for: each row is handled by one worker, once, and taking can never deadlock. SQLite has one
  writer (every transaction begins IMMEDIATE), so sweeps and requests simply take turns.
* `add_counts`: the rows a sweep must wait for, its parents' aggregates (a policy's
  `pruned_decisions`, `abandoned_episodes`), are updated one parent at a time in sorted id order.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from service.db import make_sessionmaker, transaction
from service.errors import Unavailable, database_refusal

log = logging.getLogger("service.chores")

Sweep = Callable[..., int]
"""`sweep(session, batch, **options) -> int`: at most `batch` rows handled in the session's
transaction; the number handled."""


@dataclass(frozen=True)
class Chore:
    name: str
    """What the logs call it."""
    batch: int
    """Most rows one transaction of a sweep handles (a field of Settings)."""
    sweeps: tuple[Sweep, ...]
    """One per API with rows to sweep, run in this order, each until it runs short."""


def once(engine: Engine | sessionmaker[Session], sweep: Sweep, batch: int, **options: Any) -> int:
    """One transaction of `sweep`: how many rows it handled (at most `batch`)."""
    sessions = make_sessionmaker(engine) if isinstance(engine, Engine) else engine
    with transaction(sessions) as session:
        done: int = sweep(session, batch, **options)
    return done


def run(engine: Engine | sessionmaker[Session], chore: Chore) -> int:
    """Every sweep of `chore`, a transaction after another until one handles fewer than the batch;
    the number of rows handled in all."""
    total = 0
    for sweep in chore.sweeps:
        while (done := once(engine, sweep, chore.batch)) >= chore.batch:
            total += done
        total += done
    return total


def run_all(engine: Engine, chores: Iterable[Chore]) -> int:
    """One round: each chore in turn, logged with what it did; a chore that fails (the database
    away, say) is logged and the others still run. The number of rows handled in all."""
    sessions = make_sessionmaker(engine)
    total = 0
    for chore in chores:
        started = time.perf_counter()
        try:
            done = run(sessions, chore)
        except Exception as exc:
            # The database away is one line, not a traceback every round of an outage.
            away = isinstance(database_refusal(exc, retry_after=1), Unavailable)
            log.warning("chore %s failed (%s); retrying next round", chore.name, exc, exc_info=not away)
            continue
        if done:
            log.info("chore %s: %d in %.3f s", chore.name, done, time.perf_counter() - started)
        total += done
    return total
