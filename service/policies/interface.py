"""What other features use of policies besides its service and schemas: a training job's hold.

A training job (service/jobs) holds its policy while it runs (`training_job_id`, set when the job is
created): the policy takes no rewards, the job writes its theta into it at each checkpoint, and the
job's end gives it back. These are the statements of that hold, run on the job's connection.
`Policy` is the row `service.get_policy` returns, re-exported for other features' type hints.

Safe rollout (service/rollout) reads the log and the maths of a policy row, and writes a promoted
champion's learner, floor, theta and state into it: `Decision` and `RewardLogEntry` (read only),
`LivePolicy` (the served policy's maths on a row) and the stored forms of theta and of a learner's
state (domain.by_output), re-exported here.
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np
from sqlalchemy import ColumnElement, Connection, Table, Update, bindparam, select, update

from service.db import utcnow
from service.policies.domain import FloatArray as FloatArray
from service.policies.domain import LivePolicy as LivePolicy
from service.policies.domain import live_state_from_bytes as live_state_from_bytes
from service.policies.domain import live_state_to_bytes as live_state_to_bytes
from service.policies.domain import state_from_bytes as state_from_bytes
from service.policies.domain import state_to_bytes as state_to_bytes
from service.policies.domain import theta_from_bytes as theta_from_bytes
from service.policies.domain import theta_to_bytes as theta_to_bytes
from service.policies.models import Decision as Decision
from service.policies.models import Policy as Policy
from service.policies.models import RewardLogEntry as RewardLogEntry

policies = cast(Table, Policy.__table__)


def write_theta(conn: Connection, policy_id: str, theta: np.ndarray) -> None:
    """The job's latest theta into its policy, one version more, so decisions use it at once.

    Called only in a transaction that has just confirmed the job's lease (the policy is the job's)."""
    conn.execute(
        update(policies)
        .where(policies.c.id == policy_id)
        .values(theta=theta_to_bytes(theta), version=policies.c.version + 1, updated_at=utcnow())
    )


def read_theta(conn: Connection, policy_id: str) -> np.ndarray:
    row = conn.execute(
        select(policies.c.theta, policies.c.n_features, policies.c.heads).where(policies.c.id == policy_id)
    ).one()
    return theta_from_bytes(row.theta, (row.n_features, sum(len(h["actions"]) for h in row.heads)))


def release(policy_id: ColumnElement[Any]) -> Update:
    """The statement that gives a policy back to rewards: the policy `policy_id` (an expression, the
    job's own subquery), if the job bound as `:job` still holds it."""
    return (
        update(policies)
        .where(policies.c.id == policy_id, policies.c.training_job_id == bindparam("job"))
        .values(training_job_id=None)
    )
