"""The worker: claim a job, run its task, repeat; a heartbeat keeps the lease while it runs.

A job's last transaction (the one that ends it) also claims the worker's next job, so a short
job costs one commit, not two, and a worker that finished a job starts the next without a poll.
The poll interval (at most 0.5 s) is only waited when nothing was claimable, and cut short when
a job may have arrived (service/queue/wake.py: LISTEN/NOTIFY on PostgreSQL, file changes on
SQLite). A database error while claiming (a connection the server closed: the worker's engine
does not pre-ping) is logged and the claim retried after a poll interval.

The database going away (stopped, restarting: `transient`) never ends the process. A job's
writes are tried again while its lease lasts; once the lease could not be renewed for its whole
length, the worker stops training the job and writes nothing more for it (another worker may
have claimed it by then: the lease token fences its writes anyway), and claims work again once the
database is back; the job, its lease expired, is claimed again and resumes from its checkpoint.

Shutdown: the first SIGTERM (or SIGINT) sets the stop flag; the task sees it at its next
epoch, checkpoints, hands the job back to the queue without spending an attempt, and the
loop exits. If that takes longer than `shutdown_grace_seconds` the process exits anyway
(the job's lease then expires and another worker resumes it). A second signal exits at once.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from types import FrameType
from typing import Any, Literal

from sqlalchemy import Connection, Engine
from sqlalchemy.exc import DBAPIError

from service.config import Settings
from service.db import make_engine
from service.errors import Unavailable, database_refusal
from service.observability import context
from service.queue import finish, presence
from service.queue.claim import Claimed, NextClaim, claim
from service.queue.finish import OnEnd
from service.queue.lease import LeaseLost, renew
from service.queue.models import JobStatus
from service.queue.retry import retry_or_fail
from service.queue.wake import make_waiter

log = logging.getLogger("service.worker")
StopReason = Literal["shutdown", "cancel", "lost"]


def transient(exc: BaseException) -> bool:
    """Whether `exc` is the database being away or busy (what a client would get a 503 with
    Retry-After for: stopped, restarting, out of connections, locked): worth trying again later,
    not a failure of the job."""
    return isinstance(database_refusal(exc, retry_after=1), Unavailable)


class Execution:
    """What a task is given: the claimed job, a way to write under its lease, and when to stop."""

    def __init__(self, worker: Worker, claimed: Claimed, *, claimed_at: float) -> None:
        self.worker = worker
        self.claimed = claimed
        self.lease = claimed.lease
        self.settings = worker.settings
        self.cancel = False
        self.lost = False
        # The lease as this worker knows it (monotonic clock): it runs out `lease_seconds` after the
        # start of the last transaction that renewed it (the claim's, at first).
        self.lease_valid_until = claimed_at + self.settings.lease_seconds
        self.renewal_failing = False  # the last try to renew it met the database away

    @contextmanager
    def transaction(self) -> Iterator[Connection]:
        with self.worker.engine.begin() as conn:
            yield conn

    @contextmanager
    def final_transaction(self) -> Iterator[Connection]:
        """A transaction that ends the job (succeeded, failed, cancelled) and, before it commits,
        claims the worker's next job: both or neither. An error of that claim rolls the end back
        too, and the attempt is retried like any other failed write."""
        with self.worker.final_transaction() as conn:
            yield conn

    def end(self, conn: Connection, status: JobStatus, *, values: dict[str, Any] | None = None) -> None:
        """Give the job its final status (and run the task's `on_end`), in `conn`'s transaction."""
        self.worker.end(conn, self.claimed, status, values=values)

    def renew(self, conn: Connection, values: dict[str, object] | None = None) -> None:
        """Renew the lease, writing `values` to the job with it; notes a cancel request."""
        if renew(conn, self.lease, self.settings.lease_seconds, values):
            self.cancel = True

    def renewed(self, started: float) -> None:
        """A transaction begun at `started` (time.monotonic) renewed the lease and committed."""
        self.lease_valid_until = max(self.lease_valid_until, started + self.settings.lease_seconds)
        self.renewal_failing = False

    def renewal_failed(self, exc: BaseException) -> None:
        """A renewal met the database away; past the lease's end the job is no longer ours to train."""
        self.renewal_failing = True
        if self.lease_lapsed() and not self.lost:
            self.lost = True
            log.warning(
                "job %s: its lease could not be renewed for %.1f s (%s); stopping it, writing nothing more",
                self.lease.job_id, self.settings.lease_seconds, type(exc).__name__,
            )  # fmt: skip

    def lease_lapsed(self) -> bool:
        """Whether the lease has run out unrenewed, as far as this worker knows."""
        return time.monotonic() >= self.lease_valid_until

    def stop_reason(self) -> StopReason | None:
        # Only while renewals fail: a healthy worker whose heartbeat was merely late keeps its job
        # until another worker actually claims it (its writes then match no row: LeaseLost).
        if self.lost or (self.renewal_failing and self.lease_lapsed()):
            self.lost = True
            return "lost"
        if self.worker.stopping:
            return "shutdown"
        return "cancel" if self.cancel else None


@dataclass(frozen=True)
class Task:
    """What a worker does with the jobs of one task name, supplied by the package that queues them:
    the queue knows nothing of training or policies. Both are module-level functions, so that a
    supervisor can hand the tasks to the processes it spawns."""

    run: Callable[[Execution], None]
    """Runs a claimed job to its end: it must end it (`Execution.end`: succeed, fail, cancel) or
    release it, under the lease, or raise. An exception is retried by the worker; LeaseLost
    means: write nothing more."""
    on_end: OnEnd
    """Written in the transaction that ends a job, however it ends: by `run`, cancelled before it
    started, or failed on its last attempt."""


def _nothing_else(conn: Connection, job_id: str) -> None:
    """The end of a job whose task this worker does not know: only the queue's rows change."""


Chore = Callable[[Engine, Settings], int]
"""Periodic work of a worker process beside its jobs, supplied by another package (the policies'
default rewards): called every `default_reward_interval_seconds` on a thread of its own, so a long
training job does not delay it; returns how many things it did. Module-level functions, like a
Task's, so that a supervisor can hand them to the processes it spawns."""


@dataclass
class _Final:
    """A final transaction under way: its connection, and the next job it claimed (if it did)."""

    conn: Connection
    claimed: Claimed | None = None
    claimed_once: bool = False  # its claim was made (with the job's end): not again at its end


class Worker:
    def __init__(
        self,
        settings: Settings,
        tasks: Mapping[str, Task],
        *,
        chores: tuple[Chore, ...] = (),
        name: str | None = None,
        exit_with_parent: bool = False,
    ) -> None:
        self.settings = settings
        self.tasks = dict(tasks)
        self.chores = chores
        self.name = name or f"{socket.gethostname()}:{os.getpid()}"
        self.engine: Engine = make_engine(
            settings.database_url,
            busy_timeout_ms=settings.sqlite_busy_timeout_ms,
            timeout_seconds=settings.database_timeout_seconds,
            pre_ping=False,  # see make_engine: the claim loop retries on a dead connection instead
        )
        self.stopping = False
        self._signals = 0
        self._wake = threading.Event()
        self._current: Execution | None = None
        self._current_lock = threading.Lock()
        self._parent = os.getppid() if exit_with_parent else None
        self._next: Claimed | None = None  # claimed by the last job's final transaction
        self._final: _Final | None = None  # the final transaction under way
        self._next_at = 0.0  # when that transaction began
        self._may_chain = True  # False once the loop will not run another job
        self._done = 0
        self._stop_chores = threading.Event()

    @contextmanager
    def final_transaction(self) -> Iterator[Connection]:
        """A transaction that ends a job and claims the next one (if the loop goes on) before it commits:
        with the job's end when that is written by `end` (one statement on PostgreSQL), else last."""
        started = time.monotonic()
        with self.engine.begin() as conn:
            self._final = final = _Final(conn)
            try:
                yield conn
                if not final.claimed_once and self._chains():
                    final.claimed = claim(conn, worker=self.name, lease_seconds=self.settings.lease_seconds)
            finally:
                self._final = None
        self._next, self._next_at = final.claimed, started  # only once committed

    def end(
        self, conn: Connection, claimed: Claimed, status: JobStatus, *, values: dict[str, Any] | None = None
    ) -> None:
        """End the claimed job in `conn`'s transaction; in a final transaction, claim the next with it."""
        final = self._final
        chain = final is not None and final.conn is conn and not final.claimed_once and self._chains()
        then = NextClaim(self.name, self.settings.lease_seconds) if chain else None
        next_job = finish.end(
            conn, claimed.lease, status, on_end=self.on_end_of(claimed), values=values, then_claim=then
        )
        if chain and final is not None:
            final.claimed, final.claimed_once = next_job, True

    def _chains(self) -> bool:
        """Whether a job's final transaction claims the next: the loop goes on, and none is claimed yet."""
        return self._next is None and self._may_chain and not self.stopping and not self._orphaned()

    def on_end_of(self, claimed: Claimed) -> OnEnd:
        """The `on_end` of the claimed job's task (nothing, for a task this worker does not know)."""
        task = self.tasks.get(claimed.task)
        return task.on_end if task is not None else _nothing_else

    def _orphaned(self) -> bool:
        return self._parent is not None and os.getppid() != self._parent

    def _claim(self) -> tuple[Claimed | None, float]:
        """The next job and when the transaction that claimed it began (time.monotonic)."""
        claimed, self._next = self._next, None
        if claimed is not None:
            return claimed, self._next_at
        started = time.monotonic()
        with self.engine.begin() as conn:
            return claim(conn, worker=self.name, lease_seconds=self.settings.lease_seconds), started

    # -- the loop ---------------------------------------------------------------------------------

    def run(self, *, burst: bool = False, max_jobs: int | None = None) -> int:
        """Work jobs until stopped (or, with `burst`, until none is claimable); the number run."""
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, self._on_signal)
            signal.signal(signal.SIGINT, self._on_signal)
        self._presence(presence.register)
        heartbeat = threading.Thread(target=self._heartbeat, name="pgs-heartbeat", daemon=True)
        heartbeat.start()
        chores = threading.Thread(target=self._chores, name="pgs-chores", daemon=True)
        if self.chores:
            chores.start()
        waiter = make_waiter(self.engine, self._wake)
        waiter.start()
        done = 0
        log.info("worker %s started", self.name)
        try:
            while not self.stopping and (max_jobs is None or done < max_jobs):
                if self._orphaned():
                    log.warning("worker %s: parent process gone, stopping", self.name)
                    break
                try:
                    claimed, claimed_at = self._claim()
                except Exception as exc:
                    if not (isinstance(exc, DBAPIError) or transient(exc)):
                        raise
                    log.warning("worker %s: claim failed (%s); retrying", self.name, exc.__class__.__name__)
                    self._wake.wait(self.settings.poll_interval)
                    continue
                if claimed is None:
                    if burst:
                        break
                    waiter.wait(self.settings.poll_interval)
                    continue
                self._may_chain = max_jobs is None or done + 1 < max_jobs
                self._execute(claimed, claimed_at)
                done += 1
                self._done = done
        finally:
            self.stopping = True
            self._hand_back_next()
            waiter.close()
            self._wake.set()
            self._stop_chores.set()
            heartbeat.join(timeout=2)
            if chores.is_alive():
                chores.join(timeout=self.settings.shutdown_grace_seconds)
            self._presence(presence.unregister)
            self.engine.dispose()
            log.info("worker %s stopped after %d jobs", self.name, done)
        return done

    def _hand_back_next(self) -> None:
        """A job claimed by the last final transaction that the loop will not run goes back to the queue."""
        claimed, self._next = self._next, None
        if claimed is None:
            return
        try:
            with self.engine.begin() as conn:
                finish.release(conn, claimed.lease)
        except Exception:
            log.warning(
                "job %s: could not hand it back; its lease will expire", claimed.lease.job_id, exc_info=True
            )

    def _execute(self, claimed: Claimed, claimed_at: float) -> None:
        token = context.job_id.set(claimed.lease.job_id)  # every log line of the job carries its id
        try:
            self._execute_job(claimed, claimed_at)
        finally:
            context.job_id.reset(token)

    def _execute_job(self, claimed: Claimed, claimed_at: float) -> None:
        lease = claimed.lease
        try:
            if claimed.cancel_requested:
                with self.final_transaction() as conn:
                    self.end(conn, claimed, JobStatus.CANCELLED)
                return
            if claimed.attempts > claimed.max_attempts:
                # The previous attempt's worker died holding the job: that lost lease was the last attempt.
                error = (
                    f"the worker lost its lease on attempt {claimed.attempts - 1} of {claimed.max_attempts} "
                    "(killed or stalled)" + (f"; earlier: {claimed.error}" if claimed.error else "")
                )
                with self.final_transaction() as conn:
                    self.end(conn, claimed, JobStatus.FAILED, values={"error": error})
                return
            execution = Execution(self, claimed, claimed_at=claimed_at)
            with self._current_lock:
                self._current = execution
            try:
                task = self.tasks.get(claimed.task)
                if task is None:  # a newer service queued it: fail the attempt (retried, then failed)
                    raise RuntimeError(f"this worker cannot run jobs of task {claimed.task!r}")
                task.run(execution)
            finally:
                with self._current_lock:
                    self._current = None
        except LeaseLost:
            log.warning(
                "job %s: lease lost (another worker claimed it); stopped without writing", lease.job_id
            )
        except Exception as exc:
            if transient(exc):
                # Not the job's failure, and nothing can be recorded now: the lease expires, and the
                # job is claimed again (by any worker) once the database is back.
                log.warning(
                    "job %s: the database is away (%s); leaving the job to its lease", lease.job_id, exc
                )
                return
            log.exception("job %s failed on attempt %d", lease.job_id, lease.attempt)
            try:
                with self.final_transaction() as conn:
                    retry_or_fail(
                        conn,
                        lease,
                        max_attempts=claimed.max_attempts,
                        error=f"{type(exc).__name__}: {exc}",
                        base=self.settings.retry_backoff_seconds,
                        cap=self.settings.retry_backoff_max_seconds,
                        on_end=self.on_end_of(claimed),
                    )
            except LeaseLost:
                log.warning("job %s: lease lost before its failure could be recorded", lease.job_id)
            except Exception as record_exc:
                if not transient(record_exc):
                    raise
                log.warning(
                    "job %s: the database is away; its failure will show as a lost lease", lease.job_id
                )

    # -- heartbeat and signals --------------------------------------------------------------------

    def _heartbeat(self) -> None:
        """Renew the running job's lease every third of its length, even while an epoch is slow."""
        interval = self.settings.lease_seconds / 3
        while not self._wake_for_heartbeat(interval):
            with self._current_lock:
                execution = self._current
            job_id = execution.lease.job_id if execution is not None else None
            self._presence(presence.beat, job_id=job_id, jobs_done=self._done)
            if execution is None:
                continue
            started = time.monotonic()
            try:
                with self.engine.begin() as conn:
                    execution.renew(conn)
                execution.renewed(started)
            except LeaseLost:
                execution.lost = True
            except Exception as exc:
                if transient(exc):
                    execution.renewal_failed(exc)
                    log.warning("heartbeat of job %s failed (%s); retrying", execution.lease.job_id, exc)
                else:
                    log.warning("heartbeat of job %s failed; retrying", execution.lease.job_id, exc_info=True)

    def _chores(self) -> None:
        """Each chore, then a pause of `default_reward_interval_seconds`, until the worker stops.
        A chore's failure (the database away, say) is logged and the chore tried again next time."""
        while not self._stop_chores.is_set():
            for chore in self.chores:
                try:
                    chore(self.engine, self.settings)
                except Exception as exc:
                    name = getattr(chore, "__name__", "?")
                    # The database away is one line, not a traceback every interval of an outage.
                    log.warning(
                        "worker %s: chore %s failed (%s); retrying",
                        self.name,
                        name,
                        exc,
                        exc_info=not transient(exc),
                    )
            self._stop_chores.wait(self.settings.default_reward_interval_seconds)

    def _presence(self, write: Callable[..., None], **values: Any) -> None:
        """The worker's row in `workers` (for /metrics); a failure is logged, never fatal."""
        try:
            with self.engine.begin() as conn:
                write(conn, self.name, **values)
        except Exception as exc:
            log.warning(
                "worker %s: could not write its heartbeat row (%s)",
                self.name,
                exc,
                exc_info=not transient(exc),
            )

    def _wake_for_heartbeat(self, interval: float) -> bool:
        deadline = time.monotonic() + interval
        while time.monotonic() < deadline:
            if self.stopping and self._current is None:
                return True
            time.sleep(min(0.1, max(0.0, deadline - time.monotonic())))
        return self.stopping and self._current is None

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        self._signals += 1
        if self._signals > 1:
            os._exit(128 + signum)
        log.info("worker %s: signal %d, handing back the job and stopping", self.name, signum)
        self.stopping = True
        self._wake.set()
        watchdog = threading.Timer(self.settings.shutdown_grace_seconds, os._exit, args=(128 + signum,))
        watchdog.daemon = True
        watchdog.start()
