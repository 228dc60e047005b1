"""Episodes over HTTP, and the update they should make computed directly (its own softmax, floor,
masks, returns, baselines and a numerical gradient: none of the service's code)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from fastapi.testclient import TestClient

HEADS = [{"name": "h", "actions": ["left", "none", "right"]}, {"name": "v", "actions": ["up", "down"]}]
SIZES = [3, 2]
THETA = [[0.3, -0.2, 0.1, 0.4, -0.1], [-0.5, 0.2, 0.3, 0.1, 0.2], [0.05, 0.1, -0.15, -0.2, 0.25]]
ALPHA = 0.1


def make_policy(client: TestClient, **options: Any) -> str:
    """Two heads (3 and 2 actions) over a state of 2 numbers plus a bias: theta is 3 x 5."""
    body = {"name": "episodes", "features": 2, "heads": HEADS, "feature_map": "identity", "bias": True,
            "theta": THETA, "learning_rate": ALPHA, **options}  # fmt: skip
    r = client.post("/v1/policies", json=body)
    assert r.status_code == 201, r.text
    policy: str = r.json()["id"]
    return policy


@dataclass
class Step:
    state: list[float]
    actions: list[int]
    allowed: list[list[int]] = field(default_factory=lambda: [list(range(k)) for k in SIZES])


def start(client: TestClient, policy: str) -> str:
    r = client.post(f"/v1/policies/{policy}/episodes", json={})
    assert r.status_code == 201 and r.json()["status"] == "open", r.text
    episode: str = r.json()["id"]
    return episode


def play(
    client: TestClient, policy: str, episode: str, states: list[list[float]], masks: list[Any] | None = None
) -> tuple[list[Step], list[str]]:
    """One decision per state, joining `episode` in order; the steps as the reference needs them."""
    steps, ids = [], []
    for t, state in enumerate(states):
        allowed = masks[t] if masks else None
        body: dict[str, Any] = {"state": state, "episode_id": episode}
        if allowed is not None:
            body["allowed"] = allowed
        r = client.post(f"/v1/policies/{policy}/decisions", json=body)
        assert r.status_code == 201, r.text
        d = r.json()
        assert (d["episode_id"], d["step"]) == (episode, t)
        mask = [list(range(k)) for k in SIZES]
        for i, head in enumerate(HEADS):
            if allowed is not None and head["name"] in allowed:
                mask[i] = sorted(head["actions"].index(a) for a in allowed[head["name"]])
        steps.append(Step(state, [h["index"] for h in d["heads"]], mask))
        ids.append(d["id"])
    return steps, ids


def theta_of(client: TestClient, policy: str) -> np.ndarray:
    return np.array(client.get(f"/v1/policies/{policy}/theta").json()["theta"])


# -- the reference ------------------------------------------------------------------------------


def probabilities(theta: np.ndarray, step: Step, floor: float) -> list[np.ndarray]:
    z = np.array([*step.state, 1.0]) @ theta
    out, lo = [], 0
    for k, allowed in zip(SIZES, step.allowed, strict=True):
        ok = np.zeros(k, bool)
        ok[allowed] = True
        zi = z[lo : lo + k]
        e = np.where(ok, np.exp(zi - zi[ok].max()), 0.0)
        n = ok.sum()
        out.append(np.where(ok, (1 - n * floor) * e / e.sum() + floor, 0.0))
        lo += k
    return out


def objective(theta: np.ndarray, step: Step, floor: float, kind: str) -> float:
    pr = float(np.prod([p[a] for p, a in zip(probabilities(theta, step, floor), step.actions, strict=True)]))
    return float(np.log(pr)) if kind == "log_probability" else pr


def gradient(theta: np.ndarray, step: Step, floor: float, kind: str) -> np.ndarray:
    h, grad = 1e-6, np.zeros_like(theta)
    for index in np.ndindex(theta.shape):
        plus, minus = theta.copy(), theta.copy()
        plus[index] += h
        minus[index] -= h
        grad[index] = (objective(plus, step, floor, kind) - objective(minus, step, floor, kind)) / (2 * h)
    return grad


def returns(rewards: list[float], to_go: bool, gamma: float) -> list[float]:
    if not to_go:
        return list(rewards)
    return [sum(gamma ** (k - t) * rewards[k] for k in range(t, len(rewards))) for t in range(len(rewards))]


def expected_theta(
    theta: np.ndarray,
    episodes: list[tuple[list[Step], list[float], bool, float]],
    baseline: str,
    *,
    floor: float = 0.0,
    kind: str = "probability",
    alpha: float = ALPHA,
) -> np.ndarray:
    """theta + alpha (1/K) sum_k (1/T_k) sum_t (G_kt - b) grad, b the update's baseline."""
    weights = [returns(r, to_go, gamma) for _, r, to_go, gamma in episodes]
    every = [w for ws in weights for w in ws]
    mean, std = sum(every) / len(every), float(np.sqrt(np.mean((np.array(every) - np.mean(every)) ** 2)))
    if baseline == "mean":
        weights = [[w - mean for w in ws] for ws in weights]
    elif baseline == "normalize":
        weights = [[(w - mean) / (std + 1e-8) for w in ws] for ws in weights]
    g = np.zeros_like(theta)
    for (steps, _, _, _), ws in zip(episodes, weights, strict=True):
        g += sum(w * gradient(theta, s, floor, kind) for s, w in zip(steps, ws, strict=True)) / len(steps)
    return theta + alpha * g / len(episodes)
