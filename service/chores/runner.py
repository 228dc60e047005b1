"""The one periodic-chore runner: the loop, the batch sizes, the lock order and the figures.

A sweep is `sweep(session, batch) -> int`: it handles at most `batch` rows in the session's
transaction and says how many. A chore is a name, a batch size from Settings and its sweeps, one per
API with such rows (/v1 decisions, Personalizer events). The runner runs each sweep a transaction
after another until one handles fewer than `batch`, so no transaction holds SQLite's write lock or
PostgreSQL's row locks for long. service/chores/schedule.py says when.

Locks, in the writer's order (service/policies/writes.py: decisions, episodes, policies, each in id
order), so that two workers' sweeps and the clients' writes never wait for each other in a cycle.
The two helpers live in service/db.py, so that the features' sweeps import nothing of this package:
* `take`: the rows a sweep handles are taken `FOR UPDATE SKIP LOCKED` on PostgreSQL: a row another
  worker's batch or a client's write holds is skipped, not waited for, so each row is handled once.
  SQLite has one writer (BEGIN IMMEDIATE): sweeps and requests take turns.
* `add_counts`: the parents' aggregates (a policy's `pruned_decisions`, `abandoned_episodes`), which
  a sweep must wait for, are updated one parent at a time in sorted id order.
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

Sweep = Callable[..., int]  # sweep(session, batch, **options) -> rows handled, at most batch


@dataclass(frozen=True)
class Chore:
    name: str  # what the logs call it
    batch: int  # most rows one transaction of a sweep handles
    sweeps: tuple[Sweep, ...]  # run in this order, each until it runs short


def once(engine: Engine | sessionmaker[Session], sweep: Sweep, batch: int, **options: Any) -> int:
    """One transaction of `sweep`: how many rows it handled (at most `batch`)."""
    sessions = make_sessionmaker(engine) if isinstance(engine, Engine) else engine
    with transaction(sessions) as session:
        done: int = sweep(session, batch, **options)
    return done


def run(engine: Engine | sessionmaker[Session], chore: Chore) -> int:
    """Each sweep of `chore`, batch after batch until one runs short; the rows handled in all."""
    total = 0
    for sweep in chore.sweeps:
        while (done := once(engine, sweep, chore.batch)) >= chore.batch:
            total += done
        total += done
    return total


def run_all(engine: Engine, chores: Iterable[Chore]) -> int:
    """One round of `chores`, each logged with what it did; one that fails (the database away, say)
    is logged, and the others still run. The rows handled in all."""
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
