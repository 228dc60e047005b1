"""Episodes in the writer: decisions join them in order, rewards are attached, an end makes the update.

An episode's end turns its rewards into one update of its policy, all or nothing, with the
policy's objective: ``theta <- theta + alpha G``, ``G = (1/K) sum_k (1/T_k) sum_t w_{k,t} grad pr_{a_{k,t}}``
over the K = ``trajectories_per_update`` ended episodes the update waits for, where ``w`` is each
step's return (``r_t``, or with ``reward_to_go`` the discounted ``sum_{k>=t} gamma^(k-t) r_k``) less
the update's baseline (``none``, ``mean``, ``normalize``): ``service.rl.reinforce.step_weights``, the
trainer's own weighting. The gradient is that of the policy's theta when the update is made, with
each decision's mask and the policy's exploration floor (as a reward's is).

What the issue left open, decided here (and in docs/api.md):

* The returns of an episode (``reward_to_go``, ``gamma``) are its own: the end's overrides, else the
  policy's options at its end. The baseline is the update's, over all its steps (as the trainer's):
  that of the end completing the update.
* The policy's running-mean ``baseline`` (of single rewards) is not applied to episode updates, nor
  moved by them: the episode baseline takes its place.
* An episode's decisions have no reward window and no default reward (they are never activated),
  and cannot be activated. A reward sent to one of them (``POST /v1/decisions/{id}/reward``) is
  attached to its step and makes no update; the end then takes the attached rewards.
* An end completing an update applies every ended episode waiting (more than K if K was lowered).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any, Protocol

import numpy as np

from service.auth.identity import Caller
from service.db import iso_z
from service.errors import Conflict, InvalidInput, NotFound
from service.policies.domain import LivePolicy
from service.policies.episode_sql import ended_episodes
from service.policies.repository import load_decisions
from service.policies.schemas import MAX_EPISODE_STEPS
from service.rl.reinforce import step_weights
from service.writes.operation import Answer
from service.writes.sql import WriteSql

TIMEOUT = "PGS_EPISODE_TIMEOUT_SECONDS"


class Ending(Protocol):
    """What this module reads of an episode's end (writes.EndEpisode, the writer's operation)."""

    @property
    def episode_id(self) -> str: ...
    @property
    def rewards(self) -> list[float] | None: ...
    @property
    def reward_to_go(self) -> bool | None: ...
    @property
    def gamma(self) -> float | None: ...
    @property
    def baseline(self) -> str | None: ...
    @property
    def caller(self) -> Caller: ...


@dataclass(frozen=True, slots=True)
class EpisodeEnded(Answer):
    episode: dict[str, Any]
    """The episode's columns after its end (``status`` ``ended``, or ``applied`` with its
    ``update_version``), as episode_sql.py reads them."""
    policy_version: int


class UnitOfWork(Protocol):
    """What this module reads and changes of the writer's unit of work (writes.UnitOfWork)."""

    sql: WriteSql
    policies: dict[str, LivePolicy]
    decisions: dict[str, dict[str, Any]]
    episodes: dict[str, dict[str, Any]]
    changed_episodes: set[str]
    rewarded: dict[str, tuple[float, str, int | None]]
    logged: list[tuple[str, str, int, float, str]]  # (decision id, policy id, version, reward, source)


def closed(episode: dict[str, Any]) -> Conflict:
    """The 409 of an episode that takes nothing more."""
    when = f" at {iso_z(episode['ended_at'])}" if episode["ended_at"] is not None else ""
    if episode["status"] == "abandoned":
        return Conflict(
            f"Episode {episode['id']} was abandoned{when}: it was idle longer than {TIMEOUT}, and no "
            "update was made from it. Start a new episode. Nothing was applied."
        )
    return Conflict(f"Episode {episode['id']} ended{when}; an episode ends once. Nothing was applied.")


def check_join(uow: UnitOfWork, episode_id: str, policy: LivePolicy, *, record: bool) -> None:
    """A decision may join the episode it names: an open episode of its policy, recorded."""
    episode = uow.episodes.get(episode_id)
    if episode is None or episode["policy_id"] != policy.id:
        raise NotFound(f"There is no episode {episode_id} of policy {policy.id}.")
    if not record:
        raise InvalidInput(
            "A dry run (record: false) cannot be a step of an episode; record it, or leave out episode_id.",
            errors=[{"loc": ["body", "record"], "pointer": "/record", "type": "episode_dry_run",
                     "message": "must be true with episode_id"}],
        )  # fmt: skip
    if episode["status"] != "open":
        raise closed(episode)
    if episode["steps"] >= MAX_EPISODE_STEPS:
        raise InvalidInput(
            f"Episode {episode_id} has {MAX_EPISODE_STEPS:,} steps, the most an episode takes; end it."
        )


def join(uow: UnitOfWork, episode_id: str, now: datetime) -> int:
    """The next step of the episode, taken: the decision being recorded is it."""
    episode = uow.episodes[episode_id]
    step: int = episode["steps"]
    episode["steps"] = step + 1
    episode["last_activity_at"] = now
    uow.changed_episodes.add(episode_id)
    return step


def attach(uow: UnitOfWork, items: list[tuple[str, float]], now: datetime) -> None:
    """Rewards for decisions of open episodes, kept on their steps for the end (no update)."""
    rows = uow.decisions
    if not all(rows[d]["episode_id"] for d, _ in items):
        raise InvalidInput(
            "These decisions mix steps of episodes with lone decisions; reward them in separate requests. "
            "Nothing was applied."
        )
    for decision_id, _ in items:
        episode = uow.episodes[rows[decision_id]["episode_id"]]
        if episode["status"] != "open":
            raise closed(episode)
    for decision_id, reward in items:
        row = rows[decision_id]
        row["reward"], row["reward_source"] = reward, "episode"
        uow.rewarded[decision_id] = (reward, "episode", None)
        uow.episodes[row["episode_id"]]["last_activity_at"] = now
        uow.changed_episodes.add(row["episode_id"])


def end_episode(uow: UnitOfWork, op: Ending, now: datetime) -> EpisodeEnded:
    """End the episode; with the policy's K ended episodes, make their update. All or nothing:
    every check and the update itself come before anything of the unit of work changes."""
    episode = uow.episodes.get(op.episode_id)
    policy = uow.policies.get(episode["policy_id"]) if episode is not None else None
    if episode is None or policy is None or not op.caller.owns(policy.owner_id):
        raise NotFound(f"There is no episode {op.episode_id}.")
    if episode["status"] != "open":
        raise closed(episode)
    if policy.locked:
        raise Conflict(f"Policy {policy.id} is being trained by a job; end the episode once the job ends.")
    steps = _steps(uow, episode)
    rewards = _rewards(episode, steps, op.rewards)
    baseline = policy.episode_baseline if op.baseline is None else op.baseline
    options: dict[str, Any] = {
        "reward_to_go": policy.reward_to_go if op.reward_to_go is None else op.reward_to_go,
        "gamma": policy.gamma if op.gamma is None else op.gamma,
        "baseline": baseline,
    }
    waiting = _waiting(uow, policy.id, episode["id"])
    group = [*waiting, (episode, options, steps, rewards)]
    applied = len(group) >= policy.trajectories_per_update
    if applied:
        _update(policy, group, baseline)  # raises (nothing changed) on divergence
        policy.version += 1
        policy.dirty = True
    # Nothing below can fail: the episode ends, and the update's episodes are applied.
    episode.update(
        options, status="ended", total_reward=float(sum(rewards)), ended_at=now, last_activity_at=now
    )
    for row, reward in zip(steps, rewards, strict=True):
        if row["reward"] is None:
            row["reward"], row["reward_source"] = reward, "episode"
            uow.rewarded[row["id"]] = (reward, "episode", None)
    uow.changed_episodes.add(episode["id"])
    if applied:
        for ended, _, ended_steps, ended_rewards in group:
            ended.update(status="applied", update_version=policy.version)
            uow.changed_episodes.add(ended["id"])
            uow.logged += [(row["id"], policy.id, policy.version, r, "episode")
                           for row, r in zip(ended_steps, ended_rewards, strict=True)]  # fmt: skip
    return EpisodeEnded(dict(episode), policy.version)


Group = list[tuple[dict[str, Any], dict[str, Any], list[dict[str, Any]], list[float]]]


def _steps(uow: UnitOfWork, episode: dict[str, Any]) -> list[dict[str, Any]]:
    steps = sorted(
        (r for r in uow.decisions.values() if r["episode_id"] == episode["id"]), key=lambda r: r["step"]
    )
    if not steps:
        raise InvalidInput(f"Episode {episode['id']} has no decisions: there is nothing to learn from yet.")
    if [r["step"] for r in steps] != list(range(episode["steps"])):
        raise RuntimeError(
            f"episode {episode['id']}: its decisions are not its steps 0..{episode['steps'] - 1}"
        )
    return steps


def _rewards(episode: dict[str, Any], steps: list[dict[str, Any]], given: list[float] | None) -> list[float]:
    attached = [row["reward"] for row in steps]
    if given is not None:
        if any(r is not None for r in attached):
            raise _rewards_error(
                f"{sum(r is not None for r in attached)} of episode {episode['id']}'s {len(steps)} decisions "
                "carry rewards already (POST /v1/decisions/{id}/reward); end it without `rewards`."
            )
        if len(given) != len(steps):
            raise _rewards_error(
                f"episode {episode['id']} has {len(steps)} decisions, so it takes {len(steps)} rewards "
                f"(one per decision, in order); got {len(given)}."
            )
        return list(given)
    missing = [i for i, r in enumerate(attached) if r is None]
    if missing:
        shown = ", ".join(map(str, missing[:10])) + (", ..." if len(missing) > 10 else "")
        raise _rewards_error(
            f"steps {shown} of episode {episode['id']} have no reward; send `rewards` (one per decision), "
            "or reward those decisions first."
        )
    return [float(r) for r in attached]


def _rewards_error(message: str) -> InvalidInput:
    return InvalidInput(
        f"rewards: {message} Nothing was applied.",
        errors=[
            {"loc": ["body", "rewards"], "pointer": "/rewards", "message": message, "type": "episode_rewards"}
        ],
    )


def _waiting(uow: UnitOfWork, policy_id: str, ending: str) -> Group:
    """The policy's other ended episodes, with their options, steps and rewards: those of the
    database (locked) and those this batch ended already."""
    for row in ended_episodes(uow.sql, policy_id):
        uow.episodes.setdefault(row["id"], row)  # the batch's own copy, if it has one, is the newer
    waiting = sorted(
        (
            e
            for e in uow.episodes.values()
            if e["policy_id"] == policy_id and e["status"] == "ended" and e["id"] != ending
        ),
        key=lambda e: (e["ended_at"], e["id"]),
    )
    unread = [e["id"] for e in waiting if not any(r["episode_id"] == e["id"] for r in uow.decisions.values())]
    if unread:  # no lock: their decisions change only under their episode's lock, which this holds
        for decision_id, row in load_decisions(uow.sql, [], unread, lock=False).items():
            uow.decisions.setdefault(decision_id, row)
    group: Group = []
    for e in waiting:
        steps = _steps(uow, e)
        options = {"reward_to_go": e["reward_to_go"], "gamma": e["gamma"], "baseline": e["baseline"]}
        group.append((e, options, steps, [float(r["reward"]) for r in steps]))
    return group


def _update(policy: LivePolicy, group: Group, baseline: str) -> None:
    """One update from the group's episodes (service.rl.reinforce.step_weights weighs the steps)."""
    lengths = np.array([len(steps) for _, _, steps, _ in group], dtype=np.int64)
    rewards = np.zeros((int(lengths.max()), len(group)))
    for n, (_, _, _, episode_rewards) in enumerate(group):
        rewards[: lengths[n], n] = episode_rewards
    weights = step_weights(
        rewards, lengths,
        reward_to_go=np.array([o["reward_to_go"] for _, o, _, _ in group], dtype=np.bool_),
        gamma=np.array([o["gamma"] for _, o, _, _ in group], dtype=np.float64),
        baseline=baseline,  # type: ignore[arg-type]
    )  # fmt: skip
    rows = [row for _, _, steps, _ in group for row in steps]
    if policy.learner.normalized:  # its steps are scale-free: each step's return is its reward
        returns = weights * (np.maximum(lengths, 1) * len(group))[None, :]
        flat = [float(w) for n, (_, _, steps, _) in enumerate(group) for w in returns[: len(steps), n]]
        policy.apply_rewards(
            [r["state"] for r in rows], [r["actions"] for r in rows], flat, [r["allowed"] for r in rows]
        )
        return
    flat = [float(w) for n, (_, _, steps, _) in enumerate(group) for w in weights[: len(steps), n]]
    policy.apply_weighted(
        [r["state"] for r in rows], [r["actions"] for r in rows], flat, [r["allowed"] for r in rows]
    )
