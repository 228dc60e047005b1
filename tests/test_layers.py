"""What the import-linter contracts promise the worker processes, checked at run time: `pgs worker`
trains a job to its end without ever loading a web framework."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from sqlalchemy import select

from service.auth.caller import ANONYMOUS
from service.config import Settings
from service.db import make_engine, make_sessionmaker, transaction
from service.jobs import service
from service.jobs.schemas import JobCreate
from service.policies.interface import policies
from service.queue.tables import jobs
from tests.conftest import FAST_QUEUE_ENV

ROOT = Path(__file__).resolve().parents[1]
WEB_FRAMEWORKS = ("fastapi", "starlette")

# `pgs worker --burst` in this interpreter, then the web frameworks it loaded, as JSON. The
# supervisor's child imports what its task and chores name (service.jobs.task, service.policies.defaults)
# and the supervisor itself.
WORKER = f"""
import json, sys
from service.cli import main
main(["worker", "--burst", "--no-migrate"])
import service.jobs.task, service.policies.defaults, service.queue.supervisor, service.queue.worker
import service.process
print(json.dumps(sorted({{m.split(".")[0] for m in sys.modules}} & set({WEB_FRAMEWORKS!r}))))
"""


@pytest.mark.slow  # a real server or process
def test_pgs_worker_trains_a_job_without_loading_fastapi_or_starlette(
    settings: Settings, database_url: str
) -> None:
    engine = make_engine(database_url)
    with transaction(make_sessionmaker(engine)) as s:
        job = service.create_job(
            s, JobCreate(environment="hello_world", epochs=20, seed=3), settings, caller=ANONYMOUS
        )
        job_id, policy_id = job.id, job.policy_id
    env = {
        **os.environ,
        **FAST_QUEUE_ENV,
        "PGS_DATABASE_URL": database_url,
        "PGS_LOG_LEVEL": "warning",
        "PYTHONPATH": str(ROOT),
    }
    done = subprocess.run(
        [sys.executable, "-c", WORKER], env=env, cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.splitlines()[-1]) == []
    with engine.connect() as conn:
        status = conn.scalar(select(jobs.c.status).where(jobs.c.id == job_id))
        locked_by = conn.scalar(select(policies.c.training_job_id).where(policies.c.id == policy_id))
    engine.dispose()
    assert status == "succeeded" and locked_by is None  # trained, and its end gave the policy back
