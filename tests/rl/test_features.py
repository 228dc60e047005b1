"""Feature maps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.rl.features import make_feature_map, n_features_for


def test_puck_direction_is_the_articles_normalised_offset_to_the_target() -> None:
    phi = make_feature_map("puck_direction")
    x = np.array([100.0, 400.0, 250.0, 250.0])
    dx, dy = 150.0, -150.0
    mag = math.sqrt(dx * dx + dy * dy) + 0.1
    np.testing.assert_array_equal(phi(x), [dx / mag, dy / mag])
    np.testing.assert_array_equal(phi(np.array([x, x]))[1], [dx / mag, dy / mag])


def test_puck_direction_is_finite_on_the_target() -> None:
    on_target = np.array([250.0, 250.0, 250.0, 250.0])
    np.testing.assert_array_equal(make_feature_map("puck_direction")(on_target), [0.0, 0.0])


def test_identity_with_and_without_bias() -> None:
    x = np.array([[1.0, 2.0], [3.0, 4.0]])
    np.testing.assert_array_equal(make_feature_map("identity")(x), x)
    np.testing.assert_array_equal(make_feature_map("identity", bias=True)(x), [[1, 2, 1], [3, 4, 1]])
    np.testing.assert_array_equal(make_feature_map("identity", bias=True)(x[0]), [1, 2, 1])


@pytest.mark.parametrize(
    ("name", "dim", "bias", "expected"),
    [
        ("identity", 1, False, 1),
        ("identity", 4, True, 5),
        ("puck_direction", 4, False, 2),
        ("puck_direction", 4, True, 3),
    ],
)
def test_n_features_matches_the_map_output(name: str, dim: int, bias: bool, expected: int) -> None:
    assert n_features_for(name, dim, bias=bias) == expected  # type: ignore[arg-type]
    assert make_feature_map(name, bias=bias)(np.zeros(dim) + 1.0).shape == (expected,)  # type: ignore[arg-type]


def test_unknown_feature_map_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown feature map"):
        make_feature_map("polynomial")  # type: ignore[arg-type]
