"""Stateful fuzzing: schemathesis follows the schema's OpenAPI links (service/api/openapi.py's `LINKS`)
to chain calls on real ids (create a policy -> decide -> reward, alone or in a batch -> read the
history; create a job -> follow its events -> read its history ...), on both databases. Every answer
must be below 500 and match the schema it documents (status, content type, body).

The data is generated from the schema (valid data only: the stateless run, tests/test_openapi_fuzz.py,
sends invalid data), with two corrections a real client would make, or the chains would stop at the
first 422: a decision's state gets the length of its policy's state (known from the answer that
created the policy), a batch of rewards names only decisions it was given, and a job asks for at
most the epochs and steps this app allows. A job worker
runs beside the app (a thread), so that jobs end and their event streams close; the app's limits
are small so that each job ends within a second or so.

Bounded: PGS_FUZZ_SCENARIOS scenarios (default 15) of at most PGS_FUZZ_STEPS calls each (default 8).
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, Phase, settings
from hypothesis.errors import Flaky
from schemathesis.checks import not_a_server_error
from schemathesis.config import SchemathesisConfig
from schemathesis.specs.openapi.checks import content_type_conformance, response_schema_conformance

from service.app import create_app
from service.config import Settings
from service.jobs.task import TRAINING
from service.queue.worker import Worker

pytestmark = pytest.mark.slow  # schemathesis scenarios over the whole API, with a job worker

SCENARIOS = int(os.environ.get("PGS_FUZZ_SCENARIOS", "15"))
STEPS = int(os.environ.get("PGS_FUZZ_STEPS", "8"))
CHECKS = [not_a_server_error, response_schema_conformance, content_type_conformance]
# Only the links the schema declares (schemathesis would otherwise add links it infers itself):
# the ones clients see are the ones tested.
CONFIG = {
    "phases": {
        "stateful": {"max-steps": STEPS, "inference": {"algorithms": []}, "generation": {"mode": "positive"}}
    }
}
LIMITS: dict[str, Any] = {"max_epochs": 30, "max_episode_steps": 300, "max_trajectories_per_update": 2}
MAX_RUNS = 10  # Hypothesis runs to reach SCENARIOS (see the test)
STARTS = ("POST_v1_policies", "POST_v1_jobs")  # the root rules' names end with their operation's
JOB_STATE_SIZE = {"hello_world": 1, "puck_world": 4}


@pytest.fixture
def worker(database_url: str) -> Iterator[Worker]:
    """A job worker on the test's database, in a thread, stopped (within a poll) at the end."""
    worker = Worker(Settings(database_url=database_url, **LIMITS), {"training": TRAINING}, name="fuzz-worker")
    thread = threading.Thread(target=worker.run, name="fuzz-worker", daemon=True)
    thread.start()
    yield worker
    worker.stopping = True
    thread.join(timeout=30)
    assert not thread.is_alive()


def realistic(case: schemathesis.Case, state_sizes: dict[str, int], decisions: set[str]) -> None:
    """What a client would send: a state of its policy's length, a batch of the decisions it was
    given (a link puts one in the batch; the generated others are unknown ids), a job within the
    server's limits."""
    body = case.body if isinstance(case.body, dict) else None
    if body is None:
        return
    if case.operation.label == "POST /v1/policies/{policy_id}/decisions":
        size = state_sizes.get(case.path_parameters.get("policy_id", "") if case.path_parameters else "")
        if size is not None and isinstance(body.get("state"), list):
            body["state"] = (body["state"] * size)[:size] or [0.0] * size
    elif case.operation.label == "POST /v1/policies/{policy_id}/rewards" and isinstance(
        body.get("rewards"), list
    ):
        known = [r for r in body["rewards"] if isinstance(r, dict) and r.get("decision_id") in decisions]
        body["rewards"] = known or body["rewards"]
    elif case.operation.label == "POST /v1/jobs":
        for name, most in (("epochs", LIMITS["max_epochs"]), ("max_steps", LIMITS["max_episode_steps"])):
            if isinstance(body.get(name), int):
                body[name] = 1 + body[name] % most
        if isinstance(body.get("trajectories_per_update"), int):
            body["trajectories_per_update"] = 1 + body["trajectories_per_update"] % 2


@dataclass
class Tally:
    scenarios: int = 0
    failures: list[str] = field(default_factory=list)  # each check that failed, with its curl command
    answers: Counter[str] = field(default_factory=Counter)  # "operation status" -> count
    state_sizes: dict[str, int] = field(default_factory=dict)  # policy id -> its state's length
    decisions: set[str] = field(default_factory=set)  # ids of the decisions made


def machine_for(app: Any, tally: Tally) -> type:
    """The schema's state machine with this test's checks, corrections and records."""
    schema = schemathesis.openapi.from_asgi("/openapi.json", app, config=SchemathesisConfig.from_dict(CONFIG))
    base = schema.as_state_machine()

    class Machine(base):  # type: ignore[valid-type, misc]
        def before_call(self, case: schemathesis.Case) -> None:
            realistic(case, tally.state_sizes, tally.decisions)

        def after_call(self, response: Any, case: schemathesis.Case) -> None:
            super().after_call(response, case)
            tally.answers[f"{case.operation.label} {response.status_code}"] += 1
            body = response.json() if "json" in response.headers.get("content-type", [""])[0] else None
            if isinstance(body, dict) and "features" in body and "id" in body:
                tally.state_sizes[body["id"]] = body["features"]
            elif isinstance(body, dict) and body.get("environment") in JOB_STATE_SIZE:
                tally.state_sizes[body["policy_id"]] = JOB_STATE_SIZE[body["environment"]]
            elif isinstance(body, dict) and "heads" in body and isinstance(body.get("id"), str):
                tally.decisions.add(body["id"])  # a decision (recorded: it has an id)

        def validate_response(
            self, response: Any, case: schemathesis.Case, additional_checks: Any = None, **kwargs: Any
        ) -> None:
            try:
                case.validate_response(
                    response, checks=CHECKS, transport_kwargs=kwargs or None, recorder=self.recorder
                )
            except Exception as exc:  # recorded here: Hypothesis may fail to replay a stateful scenario
                tally.failures.append(
                    f"{case.operation.label} -> {response.status_code}: {exc}\n{case.as_curl_command()}"
                )
                raise

        def teardown(self) -> None:
            tally.scenarios += 1
            super().teardown()

    # Scenarios start where a client's do, by creating a policy or a job: schemathesis would also
    # start them with any other POST, on a random id, which ends at a 404 (the stateless run covers
    # those) and spends the budget. A rule set to None is no rule for Hypothesis.
    for name in base.root_rules:
        if not name.endswith(STARTS):
            setattr(Machine, name, None)
    assert any(name.endswith(STARTS) for name in base.root_rules)  # policies and jobs still start them
    return Machine


def test_linked_calls_never_fail_and_answers_match_the_schema(database_url: str, worker: Worker) -> None:
    app = create_app(Settings(database_url=database_url, **LIMITS))
    tally = Tally()
    with TestClient(app):  # runs the lifespan: the writer is up
        machine = machine_for(app, tally)
        for _ in range(MAX_RUNS):
            if tally.scenarios >= SCENARIOS or tally.failures:
                break
            # A scenario whose answers changed when Hypothesis ran it again (a job that ended in
            # between, a decision sampled otherwise) is "flaky" to Hypothesis: start a new run, as
            # schemathesis's own runner does. A failed check is in `tally.failures` either way.
            with contextlib.suppress(Flaky):
                machine.run(
                    settings=settings(
                        max_examples=SCENARIOS - tally.scenarios,
                        stateful_step_count=STEPS,
                        phases=[Phase.generate],  # no shrinking: the failure is recorded as it happened
                        deadline=None,
                        database=None,
                        suppress_health_check=list(HealthCheck),
                    )
                )
    assert not tally.failures, "\n\n".join(tally.failures)
    assert tally.scenarios >= SCENARIOS, f"{tally.scenarios} scenarios in {MAX_RUNS} runs"
    print(f"{tally.scenarios} scenarios:", ", ".join(f"{k}: {n}" for k, n in sorted(tally.answers.items())))
