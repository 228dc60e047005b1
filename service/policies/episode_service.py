"""Episodes through the ORM: creating one and reading it. Ends go through the writer (episodes.py)."""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from service.auth.caller import Caller
from service.db import utcnow
from service.errors import NotFound
from service.policies import repository as repo
from service.policies.models import Episode
from service.policies.service import get_policy
from service.policies.writes import time_ordered_id


def create_episode(
    session: Session, policy_id: str, metadata: dict[str, Any] | None, *, caller: Caller
) -> Episode:
    """A new open episode of the caller's policy."""
    get_policy(session, policy_id, caller=caller)
    now = utcnow()
    episode = Episode(
        id=time_ordered_id(), policy_id=policy_id, status="open", steps=0, metadata_=metadata,
        created_at=now, last_activity_at=now,
    )  # fmt: skip
    session.add(episode)
    session.flush()
    return episode


def get_episode(session: Session, episode_id: str, *, caller: Caller) -> Episode:
    """The episode, if its policy is the caller's; another key's episode is not found either."""
    episode = session.get(Episode, episode_id)
    policy = repo.get_policy(session, episode.policy_id) if episode is not None else None
    if episode is None or policy is None or not caller.owns(policy.owner_id):
        raise NotFound(f"There is no episode {episode_id}.")
    return episode
