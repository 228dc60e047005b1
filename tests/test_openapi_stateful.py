"""Stateful fuzzing: schemathesis follows the schema's OpenAPI links (service/openapi.py's `LINKS`)
to chain calls on real ids (create a policy -> decide -> reward, alone or in a batch -> read the
history; create a job -> follow its events -> read its history ...), on both databases. Every answer
must be below 500 and match the schema it documents (status, content type, body).

The data is generated from the schema (valid data only: the stateless run, tests/test_openapi_fuzz.py,
sends invalid data), with two corrections a real client would make, or the chains would stop at the
first 422: a decision's state gets the length of its policy's state (known from the answer that
created the policy), and a job asks for at most the epochs and steps this app allows. A job worker
runs beside the app (a thread), so that jobs end and their event streams close; the app's limits
are small so that each job ends within a second or so.

Bounded: PGS_FUZZ_SCENARIOS scenarios (default 15) of at most PGS_FUZZ_STEPS calls each (default 8).
"""

from __future__ import annotations

import os
import threading
from collections import Counter
from collections.abc import Iterator
from typing import Any

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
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
JOB_STATE_SIZE = {"hello_world": 1, "puck_world": 4}


@pytest.fixture
def worker(database_url: str) -> Iterator[Worker]:
    """A job worker on the test's database, in a thread, stopped (within a poll) at the end."""
    worker = Worker(Settings(database_url=database_url, **LIMITS), TRAINING, name="fuzz-worker")
    thread = threading.Thread(target=worker.run, name="fuzz-worker", daemon=True)
    thread.start()
    yield worker
    worker.stopping = True
    thread.join(timeout=30)
    assert not thread.is_alive()


def realistic(case: schemathesis.Case, state_sizes: dict[str, int]) -> None:
    """What a client would send: a state of its policy's length, a job within the server's limits."""
    body = case.body if isinstance(case.body, dict) else None
    if body is None:
        return
    if case.operation.label == "POST /v1/policies/{policy_id}/decisions":
        size = state_sizes.get(case.path_parameters.get("policy_id", "") if case.path_parameters else "")
        if size is not None and isinstance(body.get("state"), list):
            body["state"] = (body["state"] * size)[:size] or [0.0] * size
    elif case.operation.label == "POST /v1/jobs":
        for name, most in (("epochs", LIMITS["max_epochs"]), ("max_steps", LIMITS["max_episode_steps"])):
            if isinstance(body.get(name), int):
                body[name] = 1 + body[name] % most
        if isinstance(body.get("trajectories_per_update"), int):
            body["trajectories_per_update"] = 1 + body["trajectories_per_update"] % 2


def test_linked_calls_never_fail_and_answers_match_the_schema(database_url: str, worker: Worker) -> None:
    app = create_app(Settings(database_url=database_url, **LIMITS))
    state_sizes: dict[str, int] = {}  # policy id -> length of its state, from the answers seen
    seen: Counter[str] = Counter()
    with TestClient(app):  # runs the lifespan: the writer is up
        schema = schemathesis.openapi.from_asgi(
            "/openapi.json", app, config=SchemathesisConfig.from_dict(CONFIG)
        )

        class Machine(schema.as_state_machine()):  # type: ignore[misc]
            def before_call(self, case: schemathesis.Case) -> None:
                realistic(case, state_sizes)

            def after_call(self, response: Any, case: schemathesis.Case) -> None:
                super().after_call(response, case)
                seen[f"{case.operation.label} {response.status_code}"] += 1
                body = response.json() if "json" in response.headers.get("content-type", [""])[0] else None
                if isinstance(body, dict) and "features" in body and "id" in body:
                    state_sizes[body["id"]] = body["features"]
                elif isinstance(body, dict) and body.get("environment") in JOB_STATE_SIZE:
                    state_sizes[body["policy_id"]] = JOB_STATE_SIZE[body["environment"]]

            def validate_response(
                self, response: Any, case: schemathesis.Case, additional_checks: Any = None, **kwargs: Any
            ) -> None:
                case.validate_response(
                    response, checks=CHECKS, transport_kwargs=kwargs or None, recorder=self.recorder
                )

        Machine.run(
            settings=settings(
                max_examples=SCENARIOS,
                stateful_step_count=STEPS,
                deadline=None,
                database=None,
                suppress_health_check=list(HealthCheck),
            )
        )
    print(sorted(seen.items()))
