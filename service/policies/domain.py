"""A stored policy as the learning engine sees it, and the checks that guard its maths.

This is the only place of the policies package that touches `service.rl`: it turns a
row into a `SoftmaxLinearPolicy` plus a feature map, and theta to and from bytes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.errors import InvalidInput
from service.rl.features import FeatureMap, FeatureMapName, make_feature_map
from service.rl.policy import Derivative, Objective, SoftmaxLinearPolicy
from service.rl.reinforce import DivergenceError, apply_update

FloatArray = NDArray[np.float64]


def theta_to_bytes(theta: FloatArray) -> bytes:
    return np.ascontiguousarray(theta, dtype="<f8").tobytes()


def theta_from_bytes(data: bytes, shape: tuple[int, int]) -> FloatArray:
    return np.frombuffer(data, dtype="<f8").reshape(shape).copy()


@dataclass
class LivePolicy:
    """A policy row loaded for computing: decisions read it, rewards update it in place."""

    id: str
    version: int
    state_size: int
    feature_map: FeatureMapName
    bias: bool
    n_features: int
    heads: list[dict[str, Any]]
    learning_rate: float
    objective: Objective
    derivative: Derivative
    theta: FloatArray
    locked: bool = False
    owner_id: str | None = None  # the API key that owns it; see service.auth.caller
    dirty: bool = field(default=False, compare=False)

    @classmethod
    def from_row(cls, row: dict[str, Any]) -> LivePolicy:
        n_outputs = sum(len(h["actions"]) for h in row["heads"])
        return cls(
            id=row["id"], version=row["version"], state_size=row["state_size"],
            feature_map=row["feature_map"],
            bias=bool(row["bias"]), n_features=row["n_features"], heads=row["heads"],
            learning_rate=row["learning_rate"], objective=row["objective"], derivative=row["derivative"],
            theta=theta_from_bytes(row["theta"], (row["n_features"], n_outputs)),
            locked=row["training_job_id"] is not None, owner_id=row.get("owner_id"),
        )  # fmt: skip

    @cached_property
    def math(self) -> SoftmaxLinearPolicy:
        return SoftmaxLinearPolicy(tuple(len(h["actions"]) for h in self.heads), self.n_features)

    @cached_property
    def phi(self) -> FeatureMap:
        return make_feature_map(self.feature_map, bias=self.bias)

    def check_state(self, state: list[float]) -> None:
        if len(state) != self.state_size:
            raise InvalidInput(
                f"state has {len(state)} numbers but this policy takes {self.state_size}",
                errors=[
                    {
                        "loc": ["body", "state"],
                        "pointer": "/state",
                        "message": f"expected {self.state_size} numbers, got {len(state)}",
                        "type": "state_length",
                    }
                ],
            )

    def features(self, states: FloatArray) -> FloatArray:
        phi = self.phi(states)
        if not np.all(np.isfinite(phi)):
            raise InvalidInput("the state's features are not finite numbers (are the values too large?)")
        return phi

    def decide(
        self, states: FloatArray, greedy: NDArray[np.bool_], rng: np.random.Generator
    ) -> tuple[NDArray[np.bool_], list[FloatArray], NDArray[np.int64], FloatArray]:
        """Decisions for a batch of states at once: (ok rows, probabilities per head (B, k_i),
        actions (B, n_heads), joint probabilities (B,)). A row whose logits overflow is not ok."""
        with np.errstate(all="ignore"):
            phi = self.phi(states)
            z = phi @ self.theta
        ok = np.asarray(np.isfinite(z).all(axis=1) & np.isfinite(phi).all(axis=1), dtype=np.bool_)
        phi = phi[ok]
        prs = self.math.probabilities(self.theta, phi)
        actions = self.math.sample(self.theta, phi, rng)
        if greedy[ok].any():
            argmax = np.stack([pr.argmax(axis=1) for pr in prs], axis=1)
            actions = np.where(greedy[ok][:, None], argmax, actions)
        joint: FloatArray = np.prod(
            [pr[np.arange(len(pr)), actions[:, i]] for i, pr in enumerate(prs)], axis=0
        )
        return ok, prs, actions, joint

    def reward_update(
        self, states: FloatArray, actions: NDArray[np.int64], rewards: FloatArray
    ) -> FloatArray:
        """theta + alpha * mean_t(R_t * grad pr_{a_t}); the new theta, or 422 if it is not finite."""
        phi = self.features(states)
        grads = self.math.gradient(
            self.theta,
            phi,
            actions,
            objective=self.objective,
            derivative=self.derivative,
        )
        try:
            return apply_update(self.theta, grads, rewards, self.learning_rate)
        except DivergenceError as exc:
            raise InvalidInput(
                f"this update would make theta non-finite (learning rate {self.learning_rate}); "
                "it was refused and theta is unchanged. Use a smaller reward or learning rate."
            ) from exc
