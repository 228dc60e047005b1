"""HTTP routes of episodes: start one, read it, end it (its rewards become one update)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Response, status

from service.api.deps import PolicyId, SessionDep
from service.auth.caller import CallerDep
from service.observability.metrics import count_update
from service.policies import episode_service
from service.policies.deps import WriterDep
from service.policies.episodes import EpisodeEnded
from service.policies.models import Episode
from service.policies.router import PROBLEMS, DecisionId
from service.policies.schemas import EpisodeCreate, EpisodeEnd, EpisodeOut
from service.policies.writes import EndEpisode

router = APIRouter(prefix="/v1", tags=["episodes"])
EpisodeId = DecisionId  # the same alphabet; the description names a decision, the path an episode


def episode_out(episode: Episode) -> EpisodeOut:
    return episode_body({
        "id": episode.id, "policy_id": episode.policy_id, "status": episode.status, "steps": episode.steps,
        "total_reward": episode.total_reward, "update_version": episode.update_version,
        "reward_to_go": episode.reward_to_go, "gamma": episode.gamma, "baseline": episode.baseline,
        "metadata": episode.metadata_, "created_at": episode.created_at,
        "last_activity_at": episode.last_activity_at, "ended_at": episode.ended_at,
    })  # fmt: skip


def episode_body(row: dict[str, Any]) -> EpisodeOut:
    """An episode's columns (the ORM's, or the writer's: episode_sql.py) as the wire shows them."""
    return EpisodeOut(
        id=row["id"], policy_id=row["policy_id"], status=row["status"], steps=row["steps"],
        return_=row["total_reward"], update_version=row["update_version"], reward_to_go=row["reward_to_go"],
        gamma=row["gamma"], episode_baseline=row["baseline"], metadata=row["metadata"],
        created_at=row["created_at"], last_activity_at=row["last_activity_at"], ended_at=row["ended_at"],
    )  # fmt: skip


@router.post(
    "/policies/{policy_id}/episodes",
    status_code=status.HTTP_201_CREATED,
    response_model=EpisodeOut,
    summary="Start an episode",
    responses={404: PROBLEMS[404], 422: PROBLEMS[422]},
)
def create_episode(
    policy_id: PolicyId,
    session: SessionDep,
    caller: CallerDep,
    response: Response,
    body: EpisodeCreate | None = None,
) -> EpisodeOut:
    """An open episode: decisions join it with `"episode_id"`, in order; `POST /v1/episodes/{id}/end`
    with their rewards makes the update."""
    episode = episode_service.create_episode(
        session, policy_id, body.metadata if body is not None else None, caller=caller
    )
    response.headers["Location"] = f"/v1/episodes/{episode.id}"
    return episode_out(episode)


@router.get(
    "/episodes/{episode_id}",
    response_model=EpisodeOut,
    summary="Read an episode",
    responses={404: PROBLEMS[404]},
)
def get_episode(episode_id: EpisodeId, session: SessionDep, caller: CallerDep) -> EpisodeOut:
    return episode_out(episode_service.get_episode(session, episode_id, caller=caller))


@router.post(
    "/episodes/{episode_id}/end",
    response_model=EpisodeOut,
    summary="End an episode: its rewards become one update",
    responses={404: PROBLEMS[404], 409: PROBLEMS[409], 422: PROBLEMS[422]},
)
async def end_episode(
    episode_id: EpisodeId, body: EpisodeEnd, writer: WriterDep, caller: CallerDep
) -> EpisodeOut:
    """theta <- theta + alpha * (1/K) sum_k (1/T_k) sum_t w_{k,t} grad pr_{a_t}, with w the returns
    (to go, discounted) less the baseline, once the policy's `trajectories_per_update` episodes have
    ended (`status: applied`; before, `ended`). All or nothing; a second end gets 409."""
    ended = await writer.commit(
        EndEpisode(
            episode_id, rewards=body.rewards, reward_to_go=body.reward_to_go, gamma=body.gamma,
            baseline=body.episode_baseline, caller=caller,
        ),
        EpisodeEnded,
    )  # fmt: skip
    if ended.episode["update_version"] is not None:
        count_update(ended.episode["steps"])
    return episode_body(ended.episode)
