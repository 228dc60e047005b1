"""Hello World environment."""

from __future__ import annotations

import numpy as np
import pytest

from service.rl.hello_world import HELLO_WORLD_ACTIONS, HelloWorld, HelloWorldParams


def test_reward_is_plus_one_for_the_target_and_minus_one_otherwise() -> None:
    env = HelloWorld()
    assert env.target == HELLO_WORLD_ACTIONS.index("middle")
    obs, _ = env.reset()
    np.testing.assert_array_equal(obs, [1.0])
    assert [env.step(a)[1] for a in (0, 1, 2)] == [-1.0, 1.0, -1.0]
    assert env.step(1)[2] is True
    np.testing.assert_array_equal(
        HelloWorld(HelloWorldParams(target="right")).rewards(np.array([0, 2, 2])), [-1, 1, 1]
    )


def test_unknown_target_is_refused() -> None:
    with pytest.raises(ValueError):
        HelloWorld(HelloWorldParams(target="up"))
    with pytest.raises(ValueError):
        HelloWorld(HelloWorldParams(target=3))
