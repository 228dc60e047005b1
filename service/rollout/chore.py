"""The workers' rollout chore (service/chores/schedule.py): challengers learn and are scored off the
log, promote themselves when allowed, and the rollback guard watches promoted champions.

Challengers never touch the hot path: a decision and its reward are written as before, and this
chore reads them afterwards, each challenger after its own cursor in the reward log's
(update_version, id) order (service/rollout/log.py says why that order), `PGS_ROLLOUT_BATCH`
decisions per challenger a transaction. For each decision, in order: the
challenger's weight ``pi / mu`` (service/rollout/offpolicy.py), its scores and its champion's
(service/rollout/scoring.py, sampled decisions only), then its importance-weighted update. Theta,
state, baseline value, reward model weights, cursor and scores are written in the chore's
transaction, so a worker killed mid-batch leaves the batch unread, and the next sweep reads it
again from the same cursor.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.db import take, utcnow
from service.learners import settings_from_json
from service.policies.interface import (
    Policy,
    live_state_from_bytes,
    live_state_to_bytes,
    theta_from_bytes,
    theta_to_bytes,
)
from service.rollout.guard import watch
from service.rollout.log import Cursor, basis_of, live_policy, range_holding, rewarded_after, scale_of, widen
from service.rollout.models import Challenger, PolicyRollout
from service.rollout.offpolicy import ChallengerModel, ControlVariates, observe
from service.rollout.promotion import board_of, control_of, lock, promote, rollback, store_board
from service.rollout.score_history import ScoreRecorder, ScoreSchedule

WORKER = "worker"


def model_of(challenger: Challenger, policy: Policy) -> ChallengerModel:
    champion = live_policy(policy)
    shape = champion.theta.shape
    stored = challenger.learner_state
    state = None if stored is None else live_state_from_bytes(stored, shape)
    columns: dict[str, Any] = control_of(challenger)  # W's bytes, decoded to theta's shape
    weights = columns["reward_model_weights"]
    columns["reward_model_weights"] = None if weights is None else theta_from_bytes(weights, shape)
    control = ControlVariates(**columns)
    return ChallengerModel(
        champion,
        settings_from_json(challenger.learner),
        challenger.min_probability,
        theta_from_bytes(challenger.theta, shape),
        state,
        control,
        challenger.learning_rate,
    )


def learn_and_score(
    session: Session, batch: int, *, clip: float, history: ScoreSchedule | None = None
) -> int:
    """One transaction: every active challenger reads at most `batch` decisions after its cursor,
    is scored on them and learns from them (its scores recorded over time on `history`'s schedule:
    service/rollout/score_history.py); one whose rule allows it and has `auto_promote` is
    promoted. The most decisions one challenger read (the runner sweeps again while it is `batch`)."""
    # A loop's challengers are service/personalizer/chores.py's (learn_and_score).
    mine = (Challenger.status == "active", Challenger.policy_id.is_not(None))
    challengers = session.scalars(
        take(session, select(Challenger).where(*mine).order_by(Challenger.id))
    ).all()
    most = 0
    for challenger in challengers:
        if challenger.status != "active":  # promoted by an earlier one of this sweep? (not its own)
            continue
        policy = session.get(Policy, challenger.policy_id)
        rollout = session.get(PolicyRollout, challenger.policy_id)
        if policy is None or rollout is None:
            continue
        rows = rewarded_after(session, policy.id, (challenger.cursor_version, challenger.cursor_id), batch)
        most = max(most, len(rows))
        rewards = [d.reward for d, _ in rows]
        if rows and not rollout.reward_range_declared:
            wider = range_holding(rollout.reward_low, rollout.reward_high, rewards)
            if wider != (rollout.reward_low, rollout.reward_high):
                lock(session, rollout)  # the challenger's lock is held: the module order
                widen(rollout, rewards)
        basis = basis_of(session, rollout)
        board = board_of(challenger, basis, rollout.confidence)
        if rows:
            scale = scale_of(rollout, clip)
            model = model_of(challenger, policy)
            learned = 0
            recorder = ScoreRecorder(session, challenger, basis, scale, history or ScoreSchedule())
            for decision, cursor in rows:
                learned += observe(model, board, scale, decision)[1]
                recorder.observe(board, cursor[0])
            challenger.theta = theta_to_bytes(np.asarray(model.theta))
            state = model.learner_state
            challenger.learner_state = None if state is None else live_state_to_bytes(state)
            challenger.baseline_value = model.baseline_value
            weights = model.reward_model_weights
            challenger.reward_model_weights = None if weights is None else theta_to_bytes(weights)
            challenger.learned += learned
            challenger.version += 1
            challenger.cursor_version, challenger.cursor_id = rows[-1][1]
            challenger.updated_at = utcnow()
            store_board(challenger, basis, board)
            recorder.close(board)
        if challenger.auto_promote and board.eligible(scale_of(rollout, clip), rollout.rule):
            lock(session, rollout)
            lock(session, policy)
            if policy.training_job_id is None:
                promote(session, challenger, rollout, policy, board, clip=clip, trigger="auto", actor=WORKER)
    return most


def guard_champions(session: Session, batch: int, *, clip: float) -> int:
    """One transaction: each armed guard reads at most `batch` of its champion's rewarded decisions;
    every `window` sampled ones are one look, and a look whose upper bound (at the guard's
    confidence) is below the previous champion's lower bound rolls the champion back. The most
    decisions one guard read."""
    rollouts = session.scalars(
        take(
            session,
            select(PolicyRollout)
            .where(PolicyRollout.guard_bound.is_not(None), PolicyRollout.guard_window.is_not(None))
            .order_by(PolicyRollout.policy_id),
        )
    ).all()
    most = 0
    for rollout in rollouts:
        policy = session.get(Policy, rollout.policy_id)
        if policy is None or rollout.guard_bound is None or rollout.guard_window is None:
            continue
        rows = rewarded_after(
            session, policy.id, (rollout.guard_cursor_version, rollout.guard_cursor_id), batch
        )
        most = max(most, len(rows))
        if not rows:
            continue

        def advance(cursor: Cursor, rollout: PolicyRollout = rollout) -> None:
            rollout.guard_cursor_version, rollout.guard_cursor_id = cursor

        fired = watch(rollout, scale_of(rollout, clip), rows, advance)
        if fired is not None:
            lock(session, policy)
            if policy.training_job_id is None:
                rollback(session, rollout, policy, trigger="guard", actor=WORKER, details=fired)
    return most
