"""PostgreSQL stopped and restarted under a running service: clients get 503 problem+json with
`Retry-After` within the bound, never a 500 or a hang; `/readyz` says not ready; the API and the
worker reconnect by themselves; a worker whose lease could not be renewed stops training the job,
which is resumed after the outage where an uninterrupted run would be; and every write that got a
2xx is in the database. And `pg_dump` taken while the service runs, restored into a new database,
holds every write acknowledged before it began (the commands of docs/deployment.md).

Each test runs its own PostgreSQL (tests/private_postgres.py): the shared server is never stopped.
"""

from __future__ import annotations

import itertools
import re
import subprocess
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import create_engine, text

from service.config import Settings
from service.migrate import head_revision
from service.rl.reinforce import Trainer, TrainingConfig
from tests.conftest import Server
from tests.private_postgres import PrivatePostgres, ShutdownMode
from tests.waiting import wait_until

pytestmark = pytest.mark.slow  # a PostgreSQL of its own, a real server, restarts

BOUND = Settings.model_fields["database_timeout_seconds"].default  # PGS_DATABASE_TIMEOUT_SECONDS
# A refusal takes a fraction of the bound; it is asserted with a large margin, so that a loaded
# 2-core machine never fails the test, while a request left waiting on the database still does.
REFUSED_WITHIN = 10 * BOUND
# The client waits longer than that, so that a hang shows as a timeout, not as a slow 503.
CLIENT_TIMEOUT = REFUSED_WITHIN + 10
WAIT = 90  # the fail-safe deadline of every wait for an event (it never passes on a healthy run)
LEASE = 3.0
SERVICE_ENV = {
    "PGS_LEASE_SECONDS": str(LEASE),
    "PGS_CHECKPOINT_INTERVAL": "0.2",
    "PGS_POLL_INTERVAL": "0.05",
    "PGS_RETRY_BACKOFF_SECONDS": "0.05",
    "PGS_LOG_LEVEL": "warning",
}
START_TIMEOUT = 90  # `pgs serve` starting on a 2-core machine shared with other test runs
UNKNOWN = "may or may not have been applied"  # service.errors.commit_unknown


def assert_unavailable(response: httpx.Response, elapsed: float, what: str) -> None:
    """503 problem+json with Retry-After, answered within the bound (with its margin)."""
    assert response.status_code == 503, (what, response.status_code, response.text)
    assert response.headers["content-type"] == "application/problem+json", what
    assert int(response.headers["retry-after"]) >= 1, what
    assert elapsed <= REFUSED_WITHIN, (what, elapsed)


@dataclass
class Tally:
    """What the clients were told. Only 2xx, 503 and (for a reward sent again) 409 are expected."""

    decisions: dict[str, float] = field(default_factory=dict)  # decision id -> when acknowledged
    rewards: dict[str, tuple[float, float]] = field(default_factory=dict)  # id -> (reward, when)
    policies: dict[str, float] = field(default_factory=dict)  # made during the traffic
    unknown_decisions: int = 0  # 503s saying a COMMIT's outcome is unknown
    unknown_rewards: set[str] = field(default_factory=set)
    confirmed_by_409: set[str] = field(default_factory=set)  # sent again after an unknown outcome
    refused: int = 0
    slowest_refusal: float = 0.0
    unexpected: list[str] = field(default_factory=list)  # 500s, hangs, other statuses
    lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def acknowledged(self) -> int:
        return len(self.decisions) + len(self.rewards) + len(self.policies)


class Traffic:
    """Client threads deciding and rewarding on hello-world policies, reading them, and making new
    ones, as fast as they are answered, until stopped."""

    def __init__(self, base_url: str, policies: list[str], threads: int = 4) -> None:
        self.base_url = base_url
        self.policies = policies
        self.tally = Tally()
        self.stop_flag = threading.Event()
        self.threads = [threading.Thread(target=self._client, args=(i,), daemon=True) for i in range(threads)]

    def start(self) -> Traffic:
        for thread in self.threads:
            thread.start()
        return self

    def stop(self) -> Tally:
        self.stop_flag.set()
        for thread in self.threads:
            thread.join(CLIENT_TIMEOUT * 5)
            assert not thread.is_alive(), "a client thread is stuck"
        return self.tally

    def _send(self, client: httpx.Client, method: str, path: str, **kwargs: Any) -> httpx.Response | None:
        """The response if it was 2xx, 409 or a well-formed 503; None (and noted) otherwise."""
        start = time.monotonic()
        try:
            response = client.request(method, path, **kwargs)
        except httpx.TimeoutException:
            self.tally.unexpected.append(f"{method} {path}: no answer in {CLIENT_TIMEOUT} s")
            return None
        elapsed = time.monotonic() - start
        if response.status_code == 503:
            try:
                assert_unavailable(response, elapsed, f"{method} {path}")
            except AssertionError as exc:
                self.tally.unexpected.append(str(exc))
                return None
            with self.tally.lock:
                self.tally.refused += 1
                self.tally.slowest_refusal = max(self.tally.slowest_refusal, elapsed)
        elif response.status_code >= 300 and response.status_code != 409:
            self.tally.unexpected.append(f"{method} {path}: {response.status_code} {response.text[:300]}")
            return None
        return response

    def _client(self, index: int) -> None:
        tally = self.tally
        with httpx.Client(base_url=self.base_url, timeout=CLIENT_TIMEOUT) as client:
            i = 0
            while not self.stop_flag.is_set():
                i += 1
                policy = self.policies[(index + i) % len(self.policies)]
                if i % 7 == 0:
                    self._send(client, "GET", f"/v1/policies/{policy}")  # an ORM read
                if i % 11 == 0:  # an ORM write
                    made = self._send(client, "POST", "/v1/policies", json={"template": "hello_world"})
                    if made is not None and made.status_code == 201:
                        tally.policies[made.json()["id"]] = time.monotonic()
                decided = self._send(
                    client, "POST", f"/v1/policies/{policy}/decisions", json={"state": [1.0]}
                )
                if decided is None or decided.status_code != 201:
                    if decided is not None and UNKNOWN in decided.json()["detail"]:
                        tally.unknown_decisions += 1
                    time.sleep(0.05)
                    continue
                decision = decided.json()["id"]
                tally.decisions[decision] = time.monotonic()
                self._reward(client, decision, reward=float(i % 3) - 1.0)

    def _reward(self, client: httpx.Client, decision: str, reward: float) -> None:
        """Send the reward until it is answered: 200, or 409 when an earlier try whose outcome was
        unknown had applied it. A 409 after plain refusals only would be a refused write that
        changed something. Refusals end with the outage; the deadline is only a fail-safe."""
        deadline = time.monotonic() + 4 * WAIT
        while time.monotonic() < deadline:
            response = self._send(client, "POST", f"/v1/decisions/{decision}/reward", json={"reward": reward})
            if response is None:
                return
            if response.status_code == 200:
                self.tally.rewards[decision] = (reward, time.monotonic())
                return
            if response.status_code == 409:
                if decision not in self.tally.unknown_rewards:
                    self.tally.unexpected.append(f"409 for {decision} after refusals that changed nothing")
                self.tally.confirmed_by_409.add(decision)
                self.tally.rewards[decision] = (reward, time.monotonic())
                return
            if UNKNOWN in response.json()["detail"]:
                self.tally.unknown_rewards.add(decision)
            time.sleep(0.1)
        self.tally.unexpected.append(f"the reward of {decision} was refused for {4 * WAIT} s")


def stored_writes(
    url: str, policies: list[str]
) -> tuple[set[str], dict[str, float], set[str], dict[str, int]]:
    """The database's decisions and rewards of `policies`, all its policies, and their versions."""
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(
                text("SELECT id, reward FROM decisions WHERE policy_id = ANY(:p)"), {"p": policies}
            ).all()
            versions = dict(conn.execute(text("SELECT id, version FROM policies")).all())
    finally:
        engine.dispose()
    return {r[0] for r in rows}, {r[0]: r[1] for r in rows if r[1] is not None}, set(versions), versions


def assert_acknowledged_writes_stored(url: str, policies: list[str], tally: Tally, *, before: float) -> None:
    """Every write acknowledged before `before` (time.monotonic) is in the database at `url`."""
    decisions, rewards, all_policies, _ = stored_writes(url, policies)
    acked = {d for d, at in tally.decisions.items() if at < before}
    assert acked <= decisions, f"{len(acked - decisions)} acknowledged decisions are missing"
    for decision, (reward, at) in tally.rewards.items():
        if at < before:
            assert rewards.get(decision) == reward, decision
    assert {p for p, at in tally.policies.items() if at < before} <= all_policies


def check_readiness_while_down(client: httpx.Client, until: Callable[[], bool], what: str) -> int:
    """Probe /readyz until `until()` holds (at least once): each answer must be 503 problem+json
    within the bound."""
    probes = 0
    deadline = time.monotonic() + WAIT
    while probes == 0 or not until():
        assert time.monotonic() < deadline, f"{what}: not within {WAIT} s of the database going down"
        start = time.monotonic()
        response = client.get("/readyz")
        assert_unavailable(response, time.monotonic() - start, "/readyz")
        probes += 1
        time.sleep(0.2)
    return probes


def ready(client: httpx.Client) -> bool:
    return client.get("/readyz").status_code == 200


def outage(
    pg: PrivatePostgres,
    traffic: Traffic,
    client: httpx.Client,
    mode: ShutdownMode,
    until: Callable[[], bool] = lambda: True,
    what: str = "",
) -> dict[str, Any]:
    """Stop the server (`mode`), keep it down while clients and probes run until a client has been
    refused and `until()` holds (`what`), start it, and wait until the service serves again, on
    its own (no restart of `pgs serve`)."""
    refused, acked = traffic.tally.refused, traffic.tally.acknowledged
    stopped = time.monotonic()
    pg.stop(mode)
    probes = check_readiness_while_down(
        client,
        lambda: traffic.tally.refused > refused and until(),
        f"a client refused during the {mode} outage{what and ', and ' + what}",
    )
    pg.start()
    wait_until(lambda: ready(client), what=f"/readyz after the {mode} restart")
    back = traffic.tally.acknowledged
    wait_until(lambda: traffic.tally.acknowledged >= back + 20, what=f"writes after the {mode} restart")
    return {
        "mode": mode,
        "down_seconds": round(time.monotonic() - stopped, 1),
        "readyz_503": probes,
        "writes_refused": traffic.tally.refused - refused,
        "writes_acknowledged_before": acked,
    }


def print_log_summary(log: Path) -> None:
    """The server's log lines, each kind once with its count (ids masked), for a failed run."""
    kinds = Counter(re.sub(r"[0-9a-f]{8}-[0-9a-f-]{27}", "ID", line)[:200]
                    for line in log.read_text().splitlines() if not line.startswith(" "))  # fmt: skip
    print("\nserver log:", *(f"{n:5d} {kind}" for kind, n in kinds.most_common(40)), sep="\n")


def job_row(client: httpx.Client, job_id: str) -> dict[str, Any]:
    response = client.get(f"/v1/jobs/{job_id}")
    return response.json() if response.status_code == 200 else {}


def test_postgres_restarted_twice_under_load_answers_503_loses_no_acknowledged_write_and_the_job_resumes(
    private_postgres: PrivatePostgres, tmp_path: Path
) -> None:
    pg = private_postgres
    url = pg.create_database("pgs")
    log = tmp_path / "serve.log"
    epochs, seed = 1500, 7
    server = Server(url, env=SERVICE_ENV, log=log).start(START_TIMEOUT)  # the API and one worker process
    try:
        client = httpx.Client(base_url=server.url, timeout=CLIENT_TIMEOUT)
        policies = [
            client.post("/v1/policies", json={"template": "hello_world"}).json()["id"] for _ in range(3)
        ]
        traffic = Traffic(server.url, policies).start()
        wait_until(lambda: traffic.tally.acknowledged >= 30, what="traffic before the outage")
        job = client.post(
            "/v1/jobs", json={"environment": "puck_world", "epochs": epochs, "seed": seed, "max_attempts": 5}
        ).json()
        wait_until(
            lambda: (job_row(client, job["id"]).get("progress") or {}).get("epoch", 0) >= 1,
            what="the job's first checkpoint",
        )  # fmt: skip

        # Down until the lease has run out unrenewed and the worker has stopped training the job.
        assert job_row(client, job["id"])["status"] == "running", "the job ended before the outage"
        figures = [
            outage(
                pg, traffic, client, "immediate",
                until=lambda: gave_up(log, job["id"]), what="the worker giving up the job",
            )
        ]  # fmt: skip
        # Down only until a client met it: well within a lease, so the work goes on where it was.
        figures.append(outage(pg, traffic, client, "fast"))
        tally = traffic.stop()
        wait_until(
            lambda: job_row(client, job["id"]).get("status") in ("succeeded", "failed"),
            timeout=300, what="the job's end",
        )  # fmt: skip
        assert ready(client)
        assert server.proc is not None and server.proc.poll() is None  # never restarted
    except BaseException:
        print_log_summary(log)
        raise
    finally:
        server.stop()

    assert tally.unexpected == [], tally.unexpected[:10]
    assert_acknowledged_writes_stored(url, policies, tally, before=float("inf"))
    decisions, rewards, _, versions = stored_writes(url, policies)
    # Nothing refused was written: beyond the acknowledged decisions, at most those whose COMMIT's
    # outcome was unknown; and the rewarded decisions are exactly those the clients were told of.
    assert len(decisions) - len(tally.decisions) <= tally.unknown_decisions
    assert set(rewards) == set(tally.rewards)
    for policy in policies:  # each reward applied exactly once: the version counts them
        assert versions[policy] == sum(1 for d in decisions_of(url, policy) if d in rewards)

    engine = create_engine(url)
    with engine.connect() as conn:
        status, attempts = conn.execute(
            text("SELECT status, attempts FROM jobs WHERE id = :j"), {"j": job["id"]}
        ).one()
        points = conn.execute(
            text(
                "SELECT count(*), count(DISTINCT epoch), min(epoch), max(epoch) FROM job_history "
                "WHERE job_id = :j"
            ),
            {"j": job["id"]},
        ).one()
        runs = conn.execute(
            text(
                "SELECT worker, started_at, lease_expires_at, outcome FROM job_executions WHERE job_id = :j "
                "ORDER BY started_at"
            ),
            {"j": job["id"]},
        ).all()
        theta = conn.execute(
            text(
                "SELECT p.theta FROM training_jobs j JOIN policies p ON p.id = j.policy_id "
                "WHERE j.job_id = :j"
            ),
            {"j": job["id"]},
        ).scalar_one()
    engine.dispose()
    assert status == "succeeded"
    assert tuple(points) == (epochs, epochs, 1, epochs)  # every epoch once
    # Fencing: the worker gave the job up when its lease could not be renewed, and the job was
    # claimed again only once that lease had expired; the same worker process, which survived the
    # outages, took it up again.
    assert len(runs) >= 2 and attempts == len(runs), runs
    assert [r.outcome for r in runs] == [None] * (len(runs) - 1) + ["succeeded"], runs
    for earlier, later in itertools.pairwise(runs):
        assert earlier.lease_expires_at <= later.started_at, (earlier, later)
    assert len({r.worker for r in runs}) == 1, runs
    assert gave_up(log, job["id"]), "the worker did not say it gave up"
    # Resumed from its checkpoint, it ended exactly where an uninterrupted run ends.
    trainer = Trainer(TrainingConfig(environment="puck_world", epochs=epochs), seed=seed)
    for _ in trainer.run():
        pass
    assert bytes(theta) == trainer.theta.astype("<f8").tobytes()
    # No 500, no write or job failed by the outage, no crash: the outage is logged in one-line
    # warnings (a traceback is logged only for errors that are not the database being away).
    lines = log.read_text().splitlines()
    for marker in ("unhandled error", "a write failed", "failed on attempt", "Traceback"):
        at = next((i for i, line in enumerate(lines) if marker in line), None)
        assert at is None, "\n".join(lines[max(0, at - 3) : at + 30])
    print(
        "\npostgres outages:", figures,
        {"acknowledged": tally.acknowledged, "refused": tally.refused,
         "slowest_refusal_s": round(tally.slowest_refusal, 2), "unknown_outcome": tally.unknown_decisions
         + len(tally.unknown_rewards), "job_executions": len(runs)},
    )  # fmt: skip


def gave_up(log: Path, job_id: str) -> bool:
    """Whether the server's log says its worker gave up `job_id`: when renewing the lease failed for
    its whole length (the heartbeat saw it), or (the training loop saw it first) as a lost lease."""
    served = log.read_text()
    return any(f"job {job_id}: {why}" in served for why in ("its lease could not be renewed", "lease lost"))


def decisions_of(url: str, policy: str) -> set[str]:
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            return {
                r[0]
                for r in conn.execute(text("SELECT id FROM decisions WHERE policy_id = :p"), {"p": policy})
            }
    finally:
        engine.dispose()


def test_pg_dump_while_serving_and_pg_restore_into_a_new_database_keep_every_acknowledged_write(
    private_postgres: PrivatePostgres, tmp_path: Path
) -> None:
    pg = private_postgres
    url = pg.create_database("pgs")
    dump = tmp_path / "pgs.dump"
    server = Server(url, env=SERVICE_ENV, log=tmp_path / "serve.log").start(START_TIMEOUT)
    try:
        client = httpx.Client(base_url=server.url, timeout=CLIENT_TIMEOUT)
        policies = [
            client.post("/v1/policies", json={"template": "hello_world"}).json()["id"] for _ in range(3)
        ]
        job = client.post("/v1/jobs", json={"environment": "hello_world", "epochs": 200, "seed": 3}).json()
        traffic = Traffic(server.url, policies).start()
        wait_until(lambda: traffic.tally.acknowledged >= 100, what="traffic before the dump")
        wait_until(lambda: job_row(client, job["id"]).get("status") == "succeeded", what="the job")
        dump_began = time.monotonic()
        acked_at_dump = traffic.tally.acknowledged
        # docs/deployment.md's command, with the server's own version of the tool.
        subprocess.run(
            [pg.tool("pg_dump"), "--format=custom", "--file", str(dump), pg.libpq_url("pgs")],
            check=True, capture_output=True, timeout=120,
        )  # fmt: skip
        wait_until(lambda: traffic.tally.acknowledged >= acked_at_dump + 20, what="writes after the dump")
        tally = traffic.stop()
    finally:
        server.stop()
    assert tally.unexpected == [], tally.unexpected[:10]

    restored = pg.create_database("pgs_restored")
    subprocess.run(
        [pg.tool("pg_restore"), "--clean", "--if-exists", "--no-owner",
         "--dbname", pg.libpq_url("pgs_restored"), str(dump)],
        check=True, capture_output=True, timeout=120,
    )  # fmt: skip
    assert_acknowledged_writes_stored(restored, policies, tally, before=dump_began)
    engine = create_engine(restored)
    with engine.connect() as conn:
        revision = conn.execute(text("SELECT version_num FROM alembic_version")).scalar_one()
        job_status = conn.execute(
            text("SELECT status FROM jobs WHERE id = :j"), {"j": job["id"]}
        ).scalar_one()
        history = conn.execute(
            text("SELECT count(DISTINCT epoch) FROM job_history WHERE job_id = :j"), {"j": job["id"]}
        ).scalar_one()
        # The dump is one snapshot: each policy's version counts exactly the rewards it holds.
        for policy in policies:
            version, rewarded = conn.execute(
                text(
                    "SELECT p.version, (SELECT count(*) FROM decisions d WHERE d.policy_id = p.id "
                    "AND d.reward IS NOT NULL) FROM policies p WHERE p.id = :p"
                ),
                {"p": policy},
            ).one()
            assert version == rewarded, policy
    engine.dispose()
    assert revision == head_revision(restored)
    assert (job_status, history) == ("succeeded", 200)

    # The restored database serves: a service started on it reads what the dump held.
    server = Server(restored, env=SERVICE_ENV, args=["--workers", "0"]).start(START_TIMEOUT)
    try:
        client = httpx.Client(base_url=server.url, timeout=CLIENT_TIMEOUT)
        assert ready(client)
        for policy in policies:
            assert client.get(f"/v1/policies/{policy}").status_code == 200
        assert client.post(f"/v1/policies/{policies[0]}/decisions", json={"state": [1.0]}).status_code == 201
    finally:
        server.stop()
