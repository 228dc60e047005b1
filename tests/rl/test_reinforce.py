"""REINFORCE: the update rule, the trainer, checkpoints, divergence, and the article's own code."""

from __future__ import annotations

import importlib.util
import json
import random
from pathlib import Path
from types import ModuleType
from typing import Any, cast

import numpy as np
import pytest

from service.rl.hello_world import HelloWorldParams
from service.rl.policy import stable_softmax
from service.rl.puck_world import PUCK_WORLD_BAD_THETA, PuckWorldParams
from service.rl.reinforce import (
    DivergenceError,
    EpochRecord,
    Trainer,
    TrainingConfig,
    apply_update,
    learning_terms,
    rollout,
)
from service.rl.rollouts import TrajectoryBatch, evaluate

ARTICLE_PORT = Path(__file__).resolve().parents[3] / "shared" / "reference" / "article_port.py"


def train(config: TrainingConfig, seed: int = 0) -> tuple[Trainer, list[EpochRecord]]:
    trainer = Trainer(config, seed=seed)
    return trainer, list(trainer.run())


# -- the update rule ---------------------------------------------------------------------------


def test_apply_update_is_theta_plus_alpha_times_the_reward_weighted_mean_gradient() -> None:
    rng = np.random.default_rng(0)
    theta, grads, rewards = rng.normal(size=(2, 6)), rng.normal(size=(5, 2, 6)), rng.normal(size=5)
    before = theta.copy()
    new = apply_update(theta, grads, rewards, 0.5)
    expected = theta + 0.5 * sum(rewards[t] * grads[t] for t in range(5)) / 5
    np.testing.assert_allclose(new, expected, atol=1e-15)
    np.testing.assert_array_equal(theta, before)  # not mutated
    assert new is not theta


def test_apply_update_refuses_to_return_a_non_finite_theta() -> None:
    theta = np.full((1, 3), 1.7e308)
    with pytest.raises(DivergenceError, match=r"update.*learning rate 1e\+308") as info:
        apply_update(theta, np.ones((1, 1, 3)), np.ones(1), 1e308)
    assert info.value.epoch is None and info.value.learning_rate == 1e308
    np.testing.assert_array_equal(theta, 1.7e308)


def test_learning_terms_follow_the_articles_rule_and_the_options() -> None:
    states = np.array(
        [[[0.0, 0, 250, 250]], [[2.0, 0, 250, 250]], [[4.0, 0, 250, 250]], [[6.0, 0, 250, 250]]]
    )
    batch = TrajectoryBatch(
        states=states,
        actions=np.array([[[2, 1]], [[2, 1]], [[2, 1]]]),
        rewards=np.array([[1.0], [2.0], [3.0]]),
        lengths=np.array([3]),
        reached=np.array([True]),
    )
    plain = learning_terms(batch, TrainingConfig())
    np.testing.assert_allclose(plain.weights, [1 / 3, 2 / 3, 1.0])
    np.testing.assert_array_equal(plain.states, states[:3, 0])
    assert plain.returns.tolist() == [6.0] and plain.steps.tolist() == [3]
    to_go = learning_terms(batch, TrainingConfig(reward_to_go=True, gamma=0.5))
    np.testing.assert_allclose(to_go.weights, np.array([1 + 1 + 0.75, 2 + 1.5, 3]) / 3)
    baseline = learning_terms(batch, TrainingConfig(baseline=True))
    np.testing.assert_allclose(baseline.weights, np.array([-1.0, 0.0, 1.0]) / 3)
    quirks = learning_terms(batch, TrainingConfig(article_quirks=True))  # reaching step dropped, state after
    np.testing.assert_allclose(quirks.weights, [1 / 2, 2 / 2])
    np.testing.assert_array_equal(quirks.states, states[1:3, 0])
    assert quirks.returns.tolist() == [3.0] and quirks.steps.tolist() == [2]


# -- learning ------------------------------------------------------------------------------------


@pytest.mark.parametrize("target", [0, 1, 2])
def test_hello_world_target_probability_passes_0_9_within_300_rewarded_steps(target: int) -> None:
    trainer = Trainer(
        TrainingConfig(environment="hello_world", epochs=300, hello_world=HelloWorldParams(target)),
        seed=target,
    )
    assert trainer.config.alpha == 0.1
    assert np.all((trainer.theta >= -0.5) & (trainer.theta < 0.5))
    for _ in trainer.run():
        if stable_softmax(trainer.theta[0])[target] > 0.9:
            break
    assert stable_softmax(trainer.theta[0])[target] > 0.9, trainer.epoch


def test_puck_world_with_the_articles_defaults_learns_from_the_bad_theta() -> None:
    bad = evaluate(
        TrainingConfig().make_policy(), np.array(PUCK_WORLD_BAD_THETA), np.random.default_rng(1), episodes=200
    )
    trainer, records = train(TrainingConfig(epochs=100), seed=0)
    assert trainer.config.alpha == 0.5
    assert records[-1].mean_return_10 > records[9].mean_return_10 + 100
    late_reached = np.mean([r.reached for r in records[-30:]])
    assert late_reached > bad.reached_fraction
    assert late_reached >= 0.9


def test_log_probability_with_16_trajectories_per_update_learns_quickly() -> None:
    config = TrainingConfig(epochs=20, objective="log_probability", trajectories_per_update=16)
    _, records = train(config, seed=0)
    assert records[-1].trajectories == 16
    assert np.mean([r.reached_fraction for r in records[-5:]]) > 0.9


def test_training_with_a_seed_is_deterministic() -> None:
    a, ra = train(TrainingConfig(epochs=15), seed=3)
    b, rb = train(TrainingConfig(epochs=15), seed=3)
    c, _ = train(TrainingConfig(epochs=15), seed=4)
    assert ra == rb
    np.testing.assert_array_equal(a.theta, b.theta)
    assert not np.array_equal(a.theta, c.theta)


CHECKPOINT_CONFIGS = [
    TrainingConfig(epochs=30),
    TrainingConfig(
        epochs=12,
        trajectories_per_update=8,
        objective="log_probability",
        reward_to_go=True,
        gamma=0.99,
        baseline=True,
    ),
    TrainingConfig(epochs=12, derivative="finite_difference", article_quirks=True),
    TrainingConfig(
        environment="hello_world",
        epochs=40,
        trajectories_per_update=3,
        hello_world=HelloWorldParams(target=0),
    ),
]


@pytest.mark.parametrize("config", CHECKPOINT_CONFIGS)
def test_resuming_from_a_checkpoint_gives_bit_identical_theta_and_history(config: TrainingConfig) -> None:
    straight, history = train(config, seed=11)
    first = Trainer(config, seed=11)
    k = config.epochs // 3
    resumed_history = list(first.run(epochs=k))
    checkpoint = json.loads(json.dumps(first.state_dict()))
    del first
    second = Trainer.from_state_dict(config, checkpoint)
    assert second.epoch == k
    resumed_history += list(second.run())
    assert resumed_history == history
    assert second.theta.tobytes() == straight.theta.tobytes()
    assert second.total_steps == straight.total_steps


def test_a_checkpoint_from_another_config_is_refused() -> None:
    state = Trainer(TrainingConfig(epochs=5), seed=0).state_dict()
    with pytest.raises(ValueError, match="different training config"):
        Trainer.from_state_dict(TrainingConfig(epochs=6), state)


def test_divergence_stops_training_naming_the_epoch_and_learning_rate_and_keeps_the_last_theta() -> None:
    config = TrainingConfig(environment="hello_world", epochs=10, learning_rate=1e308)
    theta = np.full((1, 3), 1.7e308)
    trainer = Trainer(config, seed=0, theta=theta)
    with pytest.raises(DivergenceError, match=r"epoch 1\b.*learning rate 1e\+308") as info:
        list(trainer.run())
    assert (info.value.epoch, info.value.learning_rate) == (1, 1e308)
    np.testing.assert_array_equal(trainer.theta, theta)
    assert trainer.epoch == 0 and np.all(np.isfinite(trainer.theta))


# -- configuration and records ---------------------------------------------------------------------


def test_config_round_trips_through_json_and_refuses_bad_values() -> None:
    config = TrainingConfig(
        epochs=7, puck_world=PuckWorldParams(target=(100.0, 200.0)), reward_to_go=True, gamma=0.9
    )
    assert TrainingConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    hello = TrainingConfig(environment="hello_world", hello_world=HelloWorldParams("left", reward_miss=-2.0))
    assert hello.to_dict()["hello_world_reward_miss"] == -2.0
    assert TrainingConfig.from_dict(json.loads(json.dumps(hello.to_dict()))) == hello
    bad_values: list[dict[str, Any]] = [
        {"epochs": -1},
        {"learning_rate": 0.0},
        {"learning_rate": float("nan")},
        {"gamma": 1.5},
        {"trajectories_per_update": 0},
        {"environment": "chess"},
        {"objective": "value"},
    ]
    for bad in bad_values:
        with pytest.raises(ValueError):
            TrainingConfig(**bad)
    for bad_world in [{"max_steps": 0}, {"hello_world_target": "up"}]:
        with pytest.raises(ValueError):
            TrainingConfig.from_dict(bad_world)
    with pytest.raises(ValueError, match="unknown training options"):
        TrainingConfig.from_dict({"epoch": 3})
    with pytest.raises(ValueError, match="unknown training options"):
        TrainingConfig.from_dict({"puck_world": {"max_steps": 10}})  # the stored form is flat


# The flat form that jobs stored before the worlds' constants were nested (a job queued then, or its
# checkpoint, must still load after an upgrade), and that GET /v1/jobs/{id} serves as "config".
STORED_CONFIG = {
    "environment": "puck_world", "epochs": 50, "learning_rate": None, "objective": "probability",
    "derivative": "analytic", "trajectories_per_update": 1, "reward_to_go": False, "gamma": 1.0,
    "baseline": False, "article_quirks": False, "features": None, "bias": False, "mean_window": 10,
    "world_size": 500.0, "target": None, "spawn_min_distance": 10.0, "step_size": 2.0, "max_steps": 40,
    "reach_distance": 5.0, "hello_world_target": "middle",
}  # fmt: skip


def test_a_config_stored_in_the_flat_form_loads_nested_and_is_written_back_unchanged() -> None:
    config = TrainingConfig.from_dict(STORED_CONFIG)
    assert config.puck_world == PuckWorldParams(max_steps=40) and config.hello_world == HelloWorldParams()
    assert list(config.to_dict().items()) == list(STORED_CONFIG.items())  # same keys, values and order
    state = Trainer(config, seed=5).state_dict()
    assert state["config"] == STORED_CONFIG
    assert Trainer.from_state_dict(config, json.loads(json.dumps(state))).config == config


def test_epoch_record_json_calls_the_return_return() -> None:
    _, records = train(TrainingConfig(epochs=1))
    d = records[0].to_dict()
    assert d["return"] == records[0].return_ and "return_" not in d
    assert json.loads(json.dumps(d)) == d


def test_rollout_from_a_seed_is_reproducible_and_serialisable() -> None:
    policy = TrainingConfig().make_policy()
    a = rollout(policy, np.array(PUCK_WORLD_BAD_THETA), seed=5)
    b = rollout(policy, np.array(PUCK_WORLD_BAD_THETA), seed=5)
    assert a.states.shape == (a.steps + 1, 4) and a.actions.shape == (a.steps, 2)
    assert json.dumps(a.to_dict()) == json.dumps(b.to_dict())
    np.testing.assert_array_equal(np.diff(a.states[:, :2], axis=0), (a.actions - 1) * 2.0)


# -- the article's own code ------------------------------------------------------------------------


def load_article_port() -> ModuleType:
    if not ARTICLE_PORT.exists():
        pytest.skip(f"{ARTICLE_PORT} is not there")
    spec = importlib.util.spec_from_file_location("article_port", ARTICLE_PORT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class RandomShim:
    """A Generator stand-in that draws from ``random.Random``, as the article port does."""

    def __init__(self, seed: int):
        self._random = random.Random(seed)

    def random(self) -> float:
        return self._random.random()


@pytest.mark.parametrize("seed", [0, 1])
def test_article_quirks_with_finite_differences_reproduce_the_article_port(seed: int) -> None:
    port = load_article_port()
    theta, returns, reached, steps = port.train(15, seed)
    config = TrainingConfig(epochs=15, derivative="finite_difference", article_quirks=True)
    trainer = Trainer(config, seed=seed, rng=cast(Any, RandomShim(seed)))
    records = list(trainer.run())
    assert [r.reached for r in records] == reached
    assert sum(r.steps for r in records) == steps
    np.testing.assert_allclose([r.return_ for r in records], returns, rtol=0, atol=1e-9)
    np.testing.assert_allclose(trainer.theta, theta, rtol=0, atol=1e-9)
    analytic = Trainer(
        TrainingConfig(epochs=15, article_quirks=True), seed=seed, rng=cast(Any, RandomShim(seed))
    )
    list(analytic.run())
    np.testing.assert_allclose(analytic.theta, theta, rtol=0, atol=1e-6)  # h = 0.001 truncation error only
