"""A stored policy as the learning engine sees it, and the checks that guard its maths.

This is the only place of the policies package that touches `service.rl`: it turns a
row into a `SoftmaxLinearPolicy` plus a feature map, and theta to and from bytes. Every
formula comes from `service.rl`; a call on few states of a tiny policy takes its plain-Python
path (`service.rl.policy.plain_pays`: the same formulas, without numpy's cost per call).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from itertools import chain
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.errors import InvalidInput
from service.learners import ARTICLE, settings_from_json
from service.rl.baseline import advantages, running_mean
from service.rl.features import (
    FeatureMap,
    FeatureMapName,
    PlainFeatureMap,
    make_feature_map,
    make_plain_feature_map,
)
from service.rl.learner import DenseLearner, LearnerSettings, LearnerState
from service.rl.policy import (
    Derivative,
    Objective,
    PlainTheta,
    SoftmaxLinearPolicy,
    mask_from_indices,
    plain_argmax,
    plain_finite,
    plain_inverse_cdf,
    plain_logits,
    plain_pays,
    plain_pr_a,
    plain_probabilities,
    plain_weighted_gradient_sum,
)
from service.rl.reinforce import DivergenceError, apply_update, checked_step, plain_apply_update
from service.rl.reward_model import DEFAULT_RATE, expected_reward_gradient, fit, natural_step, predict

FloatArray = NDArray[np.float64]
Mask = list[list[int]] | None
"""The allowed action indices of each head of one decision; None: every action."""
# (ok per state; per ok state: probabilities per head, action per head, joint probability)
Decisions = tuple[list[bool], list[list[list[float]]], list[list[int]], list[float]]
# The same as arrays: (ok per state; per head its (ok states, k_i) probabilities; the (ok states,
# heads) actions; the (ok states,) joint probabilities), each C-contiguous
DecisionColumns = tuple[list[bool], list[FloatArray], NDArray[np.int64], FloatArray]
NOT_FINITE_FEATURES = "the state's features are not finite numbers (are the values too large?)"


def _mask_error(head: str, message: str) -> InvalidInput:
    return InvalidInput(
        f"allowed.{head}: {message}",
        errors=[{"loc": ["body", "allowed", head], "pointer": f"/allowed/{head}", "message": message,
                 "type": "allowed_actions"}],
    )  # fmt: skip


PAGE_NUMBERS = 512
"""float64 numbers in a 4 KiB page (SQLite's default page size): up to this many, the stored order of
a policy's arrays cannot change how many pages a write touches."""


def by_output(shape: tuple[int, int]) -> bool:
    """Whether a policy's arrays of `shape` (n_features, n_outputs) are stored by output (each
    action's weights together) rather than in C order (each feature's together).

    The recommended learner's reward moves one column per head of theta and of its state (the taken
    actions' weights); in C order that column has a number in every page of the array, so every
    page of the row was rewritten: 2.4 MB a batch at 100,000 parameters. Stored by output, a
    column is n_features numbers in a row, and SQLite rewrites only the pages of a same-sized blob
    whose bytes changed (its overwrite of an unchanged-size cell): a batch of 16 rewards wrote 567
    KB instead of 2,362 (docs/benchmarks.md, issue 24). The article's rule and policy_gradient move
    every column of the non-zero features (a dense state: all of them), which no order avoids.
    Arrays of one page or less keep C order, the order of every row stored before (migration 0024
    reordered only the larger ones)."""
    return shape[0] * shape[1] > PAGE_NUMBERS


def theta_to_bytes(theta: FloatArray) -> bytes:
    """theta (or the reward model's W, its shape) as stored: little-endian float64, by output when
    `by_output` says so, else in C order."""
    array = np.asarray(theta, dtype="<f8")
    return (array.T if by_output(array.shape) else array).tobytes()  # tobytes: C order of what it is given


def theta_from_bytes(data: bytes, shape: tuple[int, int]) -> FloatArray:
    """Invert `theta_to_bytes`: a C-contiguous array of `shape`."""
    flat = np.frombuffer(data, dtype="<f8")
    if by_output(shape):
        return flat.reshape(shape[1], shape[0]).T.copy()
    return flat.reshape(shape).copy()


def state_to_bytes(state: LearnerState, shape: tuple[int, int]) -> bytes:
    """A normalised learner's state of a policy of `shape`, in theta's C order (as the API exports
    and imports it: `LearnerState.to_dict`), as stored: `LearnerState.to_bytes`'s numbers, its
    scales and accumulators in theta's stored order. A `LivePolicy`'s state is in the stored order
    already (`live_state_to_bytes`)."""
    if not by_output(shape):
        return state.to_bytes()
    head = np.array([state.norm_sum, state.count, state.baseline], dtype="<f8")
    return (
        head.tobytes() + theta_to_bytes(state.scale.reshape(shape)) + theta_to_bytes(state.g2.reshape(shape))
    )


def state_from_bytes(data: bytes, shape: tuple[int, int]) -> LearnerState:
    """Invert `state_to_bytes` (theta's C order); ValueError for a blob of another size."""
    n = shape[0] * shape[1]
    if not by_output(shape):
        return LearnerState.from_bytes(data, n)
    flat = np.frombuffer(data, dtype="<f8")
    if flat.shape != (3 + 2 * n,):
        raise ValueError(f"stored learner state has {flat.shape[0]} numbers, expected {3 + 2 * n}")
    scale = flat[3 : 3 + n].reshape(shape[1], shape[0]).T.reshape(-1)  # reshape(-1) of a transpose copies
    g2 = flat[3 + n :].reshape(shape[1], shape[0]).T.reshape(-1)
    return LearnerState(scale, g2, float(flat[0]), float(flat[1]), float(flat[2]))


def live_state_to_bytes(state: LearnerState) -> bytes:
    """A state as `LivePolicy` holds it (`live_state_from_bytes`) as stored: the same numbers in the
    same order (`LearnerState.to_bytes`)."""
    return state.to_bytes()


def live_state_from_bytes(data: bytes, shape: tuple[int, int]) -> LearnerState:
    """A stored state as `LivePolicy` holds it and its learner updates it: in the stored order, so
    by output above a page (`by_output`, the learner's `DenseLearner.by_output`), where
    `state_from_bytes` gives theta's C order (the API's: `LearnerState.to_dict`, its import)."""
    return LearnerState.from_bytes(data, shape[0] * shape[1])


def _array(value: Any, shape: tuple[int, int]) -> FloatArray:
    """A stored matrix (bytes) as an array, or the array itself if it was read already."""
    return value if isinstance(value, np.ndarray) else theta_from_bytes(bytes(value), shape)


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
    baseline_kind: str = "none"
    baseline_rate: float = 0.1
    baseline_value: float = 0.0
    min_probability: float = 0.0
    reward_model_kind: str = "none"
    reward_model_rate: float = DEFAULT_RATE
    reward_model_step: str = "natural"
    reward_model_weights: FloatArray | None = None
    """W (theta's shape) of the reward model; None until a reward fits it (then zeros to start)."""
    reward_to_go: bool = True
    gamma: float = 1.0
    episode_baseline: str = "none"
    trajectories_per_update: int = 1
    learner: LearnerSettings = ARTICLE
    """How rewards move theta (service/rl/learner.py); the article's rule by default."""
    learner_state: LearnerState | None = None
    """A normalised learner's per-weight scales and accumulators; None until a reward moves them. In
    the stored order (`live_state_from_bytes`: by output above a page), not theta's C order."""
    dirty: bool = field(default=False, compare=False)
    _rows: PlainTheta | None = field(default=None, init=False, repr=False, compare=False)

    @classmethod
    def from_row(cls, row: dict[str, Any]) -> LivePolicy:
        """From a row of the policies table; its arrays (theta, reward_model_weights,
        learner_state) as stored (bytes), or already read (arrays and a LearnerState)."""
        n_outputs = sum(len(h["actions"]) for h in row["heads"])
        shape = (row["n_features"], n_outputs)
        weights, state = row["reward_model_weights"], row.get("learner_state")
        return cls(
            id=row["id"], version=row["version"], state_size=row["state_size"],
            feature_map=row["feature_map"],
            bias=bool(row["bias"]), n_features=row["n_features"], heads=row["heads"],
            learning_rate=row["learning_rate"], objective=row["objective"], derivative=row["derivative"],
            theta=_array(row["theta"], shape),
            locked=row["training_job_id"] is not None, owner_id=row.get("owner_id"),
            baseline_kind=row["baseline_kind"], baseline_rate=row["baseline_rate"],
            baseline_value=row["baseline_value"], min_probability=row["min_probability"],
            reward_model_kind=row["reward_model_kind"], reward_model_rate=row["reward_model_rate"],
            reward_model_step=row["reward_model_step"],
            reward_model_weights=None if weights is None else _array(weights, shape),
            reward_to_go=bool(row["reward_to_go"]), gamma=row["gamma"],
            episode_baseline=row["episode_baseline"], trajectories_per_update=row["trajectories_per_update"],
            learner=settings_from_json(row.get("learner")),
            learner_state=None if state is None else state if isinstance(state, LearnerState)
            else live_state_from_bytes(bytes(state), shape),
        )  # fmt: skip

    @cached_property
    def floor(self) -> float:
        """The exploration floor decisions use: the policy's ``min_probability``, or the learner's
        ``epsilon / K_max`` if that is more (the article's rule has none: the policy's, exactly)."""
        return max(self.min_probability, self.learner.min_probability(self.head_sizes))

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
            raise InvalidInput(NOT_FINITE_FEATURES)
        return phi

    @cached_property
    def head_sizes(self) -> tuple[int, ...]:
        return tuple(len(h["actions"]) for h in self.heads)

    @cached_property
    def plain_phi(self) -> PlainFeatureMap:
        return make_plain_feature_map(self.feature_map, bias=self.bias)

    def plain_python(self, n_states: int, masks: list[Mask] | None = None) -> bool:
        """Whether ``n_states`` states are computed on plain Python floats rather than with numpy
        (the plain twins know neither masks, the exploration floor nor the reward model: those are
        numpy's)."""
        if self.floor or self.reward_model_kind != "none" or self.learner.normalized:
            return False
        if masks is not None and any(m is not None for m in masks):
            return False
        n_parameters = self.n_features * sum(self.head_sizes)
        return self.derivative == "analytic" and plain_pays(n_parameters, n_states)

    def mask_of(self, allowed: dict[str, list[str | int]] | None) -> Mask:
        """A decision's `allowed` (head name -> labels or indices; heads not named allow every
        action) as indices per head, or a 422 naming what is wrong: an unknown head or action, a
        duplicate, an empty list."""
        if allowed is None:
            return None
        names = [h["name"] for h in self.heads]
        for name in allowed:
            if name not in names:
                raise _mask_error(name, f"this policy has no head {name!r}; its heads are {names}")
        mask = []
        for head in self.heads:
            actions: list[str] = head["actions"]
            given = allowed.get(head["name"])
            if given is None:
                mask.append(list(range(len(actions))))
                continue
            if not given:
                raise _mask_error(head["name"], "allows no action; name at least one")
            indices = []
            for a in given:
                index = a if isinstance(a, int) else (actions.index(a) if a in actions else -1)
                if not 0 <= index < len(actions):
                    raise _mask_error(head["name"], f"has no action {a!r}; its actions are {actions}")
                indices.append(index)
            if len(set(indices)) != len(indices):
                raise _mask_error(head["name"], "names an action twice")
            mask.append(sorted(indices))
        return mask

    def allowed(self, masks: list[Mask] | None, n_states: int) -> NDArray[np.bool_] | None:
        """The masks as the engine takes them, ``(B, n_outputs)`` booleans; None if none is given."""
        if masks is None:
            return None
        return mask_from_indices(self.head_sizes, masks)

    @property
    def rows(self) -> PlainTheta:
        """theta as lists of floats, for the plain path."""
        if self._rows is None:
            self._rows = self.theta.tolist()
        return self._rows

    def decide(
        self,
        states: list[list[float]],
        greedy: list[bool],
        rng: np.random.Generator,
        masks: list[Mask] | None = None,
    ) -> Decisions:
        """Decisions for a batch of states at once: (ok per state; then for each ok state in order:
        its probabilities per head, its action per head, its joint probability). A state whose
        features or logits are not finite numbers is not ok. Either path draws
        ``rng.random((ok states, heads))``, so the same stream gives the same actions."""
        if self.plain_python(len(states), masks):
            return self._decide_plain(states, greedy, rng)
        ok, prs, actions, joint = self._decide_numpy(states, greedy, rng, masks)
        per_state = [list(row) for row in zip(*(pr.tolist() for pr in prs), strict=True)]
        return ok, per_state, actions.tolist(), joint.tolist()

    def decide_columns(
        self,
        states: list[list[float]],
        greedy: list[bool],
        rng: np.random.Generator,
        masks: list[Mask] | None = None,
    ) -> DecisionColumns:
        """`decide`'s answer as the engine's arrays rather than one list per state (what a batch's
        answer and rows are built from, in bulk: turning the columns into lists per state cost as
        much again as the maths)."""
        if not self.plain_python(len(states), masks):
            return self._decide_numpy(states, greedy, rng, masks)
        ok, prs, actions, joint = self._decide_plain(states, greedy, rng)
        n = len(prs)
        by_head = [
            np.array([p[i] for p in prs], dtype=np.float64).reshape(n, k)
            for i, k in enumerate(self.head_sizes)
        ]
        a = np.array(actions, dtype=np.int64).reshape(n, len(self.heads))
        return ok, by_head, a, np.array(joint, dtype=np.float64)

    def _decide_numpy(
        self,
        states: list[list[float]],
        greedy: list[bool],
        rng: np.random.Generator,
        masks: list[Mask] | None,
    ) -> DecisionColumns:
        # The states, checked to be `state_size` numbers each: from one flat iterator (numpy's
        # conversion of a list of lists cost three times as much for a batch of short states).
        n, size = len(states), self.state_size
        array = np.fromiter(chain.from_iterable(states), dtype=np.float64, count=n * size).reshape(n, size)
        with np.errstate(all="ignore"):
            phi = self.phi(array)
            z = phi @ self.theta
        ok = np.asarray(np.isfinite(z).all(axis=1) & np.isfinite(phi).all(axis=1), dtype=np.bool_)
        allowed = self.allowed(masks, len(states))
        prs, actions, joint = self.math.decide(
            self.theta, phi[ok], rng, np.asarray(greedy)[ok],
            None if allowed is None else allowed[ok], self.floor,
        )  # fmt: skip
        return ok.tolist(), [np.ascontiguousarray(pr) for pr in prs], np.ascontiguousarray(actions), joint

    def _decide_plain(
        self, states: list[list[float]], greedy: list[bool], rng: np.random.Generator
    ) -> Decisions:
        theta, sizes = self.rows, self.head_sizes
        ok, logits, greedy_ok = [], [], []
        for state, g in zip(states, greedy, strict=True):
            phi = self.plain_phi(state)
            z = plain_logits(theta, phi)
            fine = plain_finite(phi) and plain_finite(z)
            ok.append(fine)
            if fine:
                logits.append(z)
                greedy_ok.append(g)
        u = rng.random((len(logits), len(sizes))).tolist()  # the draws SoftmaxLinearPolicy.decide makes
        prs_out, actions, joints = [], [], []
        for z, g, u_state in zip(logits, greedy_ok, u, strict=True):
            prs = plain_probabilities(z, sizes)
            a = [
                plain_argmax(pr) if g else plain_inverse_cdf(pr, x)
                for pr, x in zip(prs, u_state, strict=True)
            ]
            prs_out.append(prs)
            actions.append(a)
            joints.append(plain_pr_a(prs, a))
        return ok, prs_out, actions, joints

    def apply_rewards(
        self,
        states: list[list[float]],
        actions: list[list[int]],
        rewards: list[float],
        masks: list[Mask] | None = None,
        importance: list[float] | None = None,
    ) -> None:
        """theta <- theta + alpha * mean_t((R_t - b) * grad pr_{a_t}) (b = 0 without a baseline), then
        the baseline moves (service.rl.baseline); with a reward model, its step and fit instead
        (service.rl.reward_model); with a normalised learner, its steps (service.rl.learner). 422
        (nothing changed) if theta would not be finite.

        `importance` (a challenger learning off the champion's log, service/rollout/offpolicy.py):
        each reward's importance weight, 1 when omitted. It scales what depends on the action
        taken: the article's step ``w (R - b) grad pr_a``, the doubly robust step's correction
        ``w (R - qhat(a)) grad f(a)``, a normalised learner's importance-aware step. It does not
        weigh the baseline's running mean or the reward model's fit (both estimate from the rewards,
        whichever policy chose the actions), nor the natural step (the model's alone, at the
        state)."""
        if self.learner.normalized:
            self._learner_update(states, actions, rewards, masks, importance)
            return
        if self.reward_model_kind == "linear":
            self._reward_model_update(states, actions, rewards, masks, importance)
            return
        weights = rewards
        if self.baseline_kind == "running_mean":
            weights = advantages(rewards, self.baseline_value)
        if importance is not None:
            weights = [w * i for w, i in zip(weights, importance, strict=True)]
        self._update(states, actions, weights, masks)
        if self.baseline_kind == "running_mean":
            self.baseline_value = running_mean(self.baseline_value, rewards, self.baseline_rate)

    def _update(
        self,
        states: list[list[float]],
        actions: list[list[int]],
        weights: list[float],
        masks: list[Mask] | None,
    ) -> None:
        if not self.plain_python(len(states), masks):
            self.theta = self.reward_update(
                np.asarray(states, dtype=np.float64),
                np.asarray(actions, dtype=np.int64),
                np.asarray(weights, dtype=np.float64),
                self.allowed(masks, len(states)),
            )
            self._rows = None
            return
        rewards = weights
        phis = [self.plain_phi(state) for state in states]
        if not all(plain_finite(phi) for phi in phis):
            raise InvalidInput(NOT_FINITE_FEATURES)
        theta = self.rows
        gradient_sum = plain_weighted_gradient_sum(
            theta, phis, actions, rewards, self.head_sizes, self.objective
        )
        try:
            new = plain_apply_update(theta, gradient_sum, len(rewards), self.learning_rate)
        except DivergenceError as exc:
            raise InvalidInput(self._diverged()) from exc
        self.theta = np.asarray(new, dtype=np.float64)
        self._rows = new

    def _learner_update(
        self,
        states: list[list[float]],
        actions: list[list[int]],
        rewards: list[float],
        masks: list[Mask] | None,
        importance: list[float] | None = None,
    ) -> None:
        """The normalised learner's steps, reward by reward; theta and its state change together or
        not at all.

        In place, with what the steps touch saved and put back if the result is not finite: copying
        theta and the state whole for every update was the largest part of a large policy's reward
        (100,000 parameters: 656 of 1,704 us a reward in the writer, docs/benchmarks.md), while its steps
        touch a column of theta per head and state. Only touched weights can turn non-finite (theta
        and the state are finite when stored: every way in checks it). The arrays may be the ones
        the writer's connection keeps (writes.KeptArrays): a transaction that fails empties what it
        keeps, so a change in place never outlives its transaction uncommitted."""
        phi = self.features(np.asarray(states, dtype=np.float64))
        learner = DenseLearner(self.learner, self.math, by_output=by_output(self.theta.shape))
        a = np.asarray(actions, dtype=np.int64)
        fresh = self.learner_state is None
        if self.learner_state is None:
            self.learner_state = learner.new_state()
        theta = self.theta
        if not (theta.dtype == np.float64 and theta.flags.c_contiguous and theta.flags.writeable):
            theta = self.theta = np.array(theta, dtype=np.float64)
        state, flat = self.learner_state, theta.reshape(-1)
        idx = learner.touched(phi, a)
        at = learner.state_index(idx)
        saved = (flat[idx], state.scale[at], state.g2[at], state.norm_sum, state.count, state.baseline)
        with np.errstate(over="ignore", invalid="ignore"):
            learner.update(
                theta, state, phi, a, rewards, self.allowed(masks, len(states)), importance, in_place=True
            )
        if not (np.all(np.isfinite(flat[idx])) and np.all(np.isfinite(state.g2[at]))):
            flat[idx], state.scale[at], state.g2[at] = saved[:3]
            state.norm_sum, state.count, state.baseline = saved[3:]
            if fresh:
                self.learner_state = None
            raise InvalidInput(
                "this reward would make theta or the learner's state non-finite (are the rewards too "
                "large?); it was refused and the policy is unchanged."
            )
        self._rows = None

    def _reward_model_update(
        self,
        states: list[list[float]],
        actions: list[list[int]],
        rewards: list[float],
        masks: list[Mask] | None,
        importance: list[float] | None = None,
    ) -> None:
        """The reward model's step from the W before the batch, then W fitted reward by reward
        (`importance` weighs the doubly robust step's correction only: `apply_rewards`)."""
        phi = self.features(np.asarray(states, dtype=np.float64))
        a = np.asarray(actions, dtype=np.int64)
        allowed = self.allowed(masks, len(states))
        weights = self.reward_model_weights
        if weights is None:
            weights = np.zeros_like(self.theta)
        slices = self.math.head_slices
        with np.errstate(over="ignore", invalid="ignore"):
            q = phi @ weights
            prs = self.math.probabilities(self.theta, phi, allowed)
            if self.reward_model_step == "natural":
                dz = natural_step(q, prs, slices, allowed)
            else:
                dz = expected_reward_gradient(q, prs, slices, allowed, self.min_probability)
                residual = np.asarray(rewards, dtype=np.float64) - predict(weights, phi, a, slices)
                if importance is not None:
                    residual = residual * np.asarray(importance, dtype=np.float64)
                dz += residual[:, None] * self.math.logit_gradient(
                    self.theta, phi, a, self.objective, allowed, self.min_probability
                )
            step = phi.T @ dz / len(rewards)
            new_weights = fit(weights, phi, a, rewards, slices, self.reward_model_rate)
        try:
            theta = checked_step(self.theta, step, self.learning_rate)
        except DivergenceError as exc:
            raise InvalidInput(self._diverged()) from exc
        if not np.all(np.isfinite(new_weights)):
            raise InvalidInput(
                "this reward would make the reward model non-finite (are the state's values too large?); "
                "it was refused and the policy is unchanged."
            )
        self.theta, self.reward_model_weights = theta, new_weights
        self._rows = None

    def apply_weighted(
        self,
        states: list[list[float]],
        actions: list[list[int]],
        weights: list[float],
        masks: list[Mask] | None = None,
    ) -> None:
        """theta <- theta + alpha * sum_t w_t grad pr_{a_t} (the trainer's step: the weights carry
        the 1/T and 1/K, service.rl.reinforce.step_weights), with masks and the floor; 422 (theta
        unchanged) if the features or the new theta are not finite."""
        if self.plain_python(len(states), masks):
            phis = [self.plain_phi(state) for state in states]
            if not all(plain_finite(phi) for phi in phis):
                raise InvalidInput(NOT_FINITE_FEATURES)
            gradient_sum = plain_weighted_gradient_sum(
                self.rows, phis, actions, weights, self.head_sizes, self.objective
            )
            try:
                new = plain_apply_update(self.rows, gradient_sum, 1, self.learning_rate)
            except DivergenceError as exc:
                raise InvalidInput(self._diverged()) from exc
            self.theta, self._rows = np.asarray(new, dtype=np.float64), new
            return
        phi = self.features(np.asarray(states, dtype=np.float64))
        with np.errstate(all="ignore"):
            g = self.math.weighted_gradient_sum(
                self.theta, phi, np.asarray(actions, dtype=np.int64), np.asarray(weights, dtype=np.float64),
                objective=self.objective, derivative=self.derivative,
                allowed=self.allowed(masks, len(states)), min_probability=self.min_probability,
            )  # fmt: skip
        try:
            self.theta = checked_step(self.theta, g, self.learning_rate)
        except DivergenceError as exc:
            raise InvalidInput(self._diverged()) from exc
        self._rows = None

    def _diverged(self) -> str:
        return (
            f"this update would make theta non-finite (learning rate {self.learning_rate}); "
            "it was refused and theta is unchanged. Use a smaller reward or learning rate."
        )

    def reward_update(
        self,
        states: FloatArray,
        actions: NDArray[np.int64],
        rewards: FloatArray,
        allowed: NDArray[np.bool_] | None = None,
    ) -> FloatArray:
        """The numpy update: theta + alpha * mean_t(R_t * grad pr_{a_t}), or 422 if not finite."""
        phi = self.features(states)
        grads = self.math.gradient(
            self.theta,
            phi,
            actions,
            objective=self.objective,
            derivative=self.derivative,
            allowed=allowed,
            min_probability=self.min_probability,
        )
        try:
            return apply_update(self.theta, grads, rewards, self.learning_rate)
        except DivergenceError as exc:
            raise InvalidInput(self._diverged()) from exc
