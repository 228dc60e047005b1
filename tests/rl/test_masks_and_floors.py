"""Action masks and the exploration floor: the maths against a direct computation, and the
analytic gradient against the article's finite difference."""

from __future__ import annotations

import numpy as np
import pytest

from service.rl.policy import SoftmaxLinearPolicy

POLICY = SoftmaxLinearPolicy((3, 4), 2)
THETA = np.random.default_rng(3).normal(size=(2, 7))
PHI = np.array([[0.6, -0.8], [0.1, 0.9], [-1.2, 0.3]])
ALLOWED = np.array(
    [
        [1, 1, 0, 1, 1, 1, 1],  # head 0 without its last action
        [0, 1, 0, 1, 0, 0, 1],  # one action of head 0, two of head 1
        [1, 1, 1, 0, 1, 1, 0],
    ],
    dtype=bool,
)


def direct(theta: np.ndarray, phi: np.ndarray, allowed: np.ndarray | None, floor: float) -> list[np.ndarray]:
    """The masked, floored distribution of each head, written out: softmax over the allowed
    logits, then (1 - K floor) pr + floor on the K allowed actions."""
    z = phi @ theta
    out = []
    for lo, hi in ((0, 3), (3, 7)):
        heads = []
        for b in range(z.shape[0]):
            ok = np.ones(hi - lo, bool) if allowed is None else allowed[b, lo:hi]
            e = np.where(ok, np.exp(z[b, lo:hi] - z[b, lo:hi][ok].max()), 0.0)
            pr = e / e.sum()
            k = ok.sum()
            heads.append(np.where(ok, (1 - k * floor) * pr + floor, 0.0))
        out.append(np.array(heads))
    return out


@pytest.mark.parametrize("allowed", [None, ALLOWED])
@pytest.mark.parametrize("floor", [0.0, 0.05])
def test_probabilities_and_pr_a_are_those_of_the_masked_floored_distribution(
    allowed: np.ndarray | None, floor: float
) -> None:
    rng, greedy = np.random.default_rng(0), np.zeros(3, bool)
    prs, actions, pr_a = POLICY.decide(THETA, PHI, rng, greedy, allowed, floor)
    expected = direct(THETA, PHI, allowed, floor)
    for got, want in zip(prs, expected, strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=0)
        np.testing.assert_allclose(got.sum(axis=1), 1.0, rtol=1e-12)
    joint = expected[0][np.arange(3), actions[:, 0]] * expected[1][np.arange(3), actions[:, 1]]
    np.testing.assert_allclose(pr_a, joint, rtol=1e-12)
    np.testing.assert_allclose(POLICY.pr_a(THETA, PHI, actions, allowed, floor), joint, rtol=1e-12)
    if allowed is not None:
        assert (prs[0][~allowed[:, :3]] == 0.0).all() and (prs[1][~allowed[:, 3:]] == 0.0).all()
    if floor:
        assert min(p[p > 0].min() for p in prs) >= floor - 1e-15


def test_without_mask_or_floor_nothing_changes_to_the_bit() -> None:
    rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)
    a = POLICY.decide(THETA, PHI, rng_a, np.zeros(3, bool))
    b = POLICY.decide(THETA, PHI, rng_b, np.zeros(3, bool), None, 0.0)
    assert all((x == y).all() for x, y in zip(a[0], b[0], strict=True))
    assert (a[1] == b[1]).all() and (a[2] == b[2]).all()
    actions = a[1]
    for objective in ("probability", "log_probability"):
        plain = POLICY.gradient(THETA, PHI, actions, objective)  # type: ignore[arg-type]
        explicit = POLICY.gradient(THETA, PHI, actions, objective, "analytic", None, 0.0)  # type: ignore[arg-type]
        assert (plain == explicit).all()


@pytest.mark.parametrize("objective", ["probability", "log_probability"])
@pytest.mark.parametrize("allowed", [None, ALLOWED])
@pytest.mark.parametrize("floor", [0.0, 0.05])
def test_the_analytic_gradient_agrees_with_finite_differences(
    objective: str, allowed: np.ndarray | None, floor: float
) -> None:
    _, actions, _ = POLICY.decide(THETA, PHI, np.random.default_rng(1), np.zeros(3, bool), allowed, floor)
    analytic = POLICY.gradient(THETA, PHI, actions, objective, "analytic", allowed, floor)  # type: ignore[arg-type]
    numeric = POLICY.gradient(THETA, PHI, actions, objective, "finite_difference", allowed, floor)  # type: ignore[arg-type]
    np.testing.assert_allclose(analytic, numeric, rtol=1e-5, atol=1e-8)
    weights = np.array([1.0, -0.5, 2.0])
    total = POLICY.weighted_gradient_sum(THETA, PHI, actions, weights, objective, "analytic", allowed, floor)  # type: ignore[arg-type]
    np.testing.assert_allclose(total, np.einsum("t,tfo->fo", weights, analytic), rtol=1e-12, atol=1e-15)
    if allowed is not None:  # a disallowed action's logit gets no gradient
        assert (analytic[:, :, :][~allowed[:, None, :].repeat(2, axis=1)] == 0.0).all()


def test_a_masked_action_is_never_sampled_and_the_rest_follow_their_probabilities() -> None:
    """Chi-square test of the allowed actions' frequencies (10,000 draws of one state)."""
    phi = np.repeat(PHI[:1], 10_000, axis=0)
    allowed = np.repeat(ALLOWED[:1], 10_000, axis=0)
    rng, greedy = np.random.default_rng(11), np.zeros(10_000, bool)
    prs, actions, _ = POLICY.decide(THETA, phi, rng, greedy, allowed, 0.02)
    for head, (lo, hi) in enumerate(((0, 3), (3, 7))):
        ok = ALLOWED[0, lo:hi]
        counts = np.bincount(actions[:, head], minlength=hi - lo)
        assert (counts[~ok] == 0).all()
        expected = prs[head][0][ok] * 10_000
        chi2 = float((((counts[ok] - expected) ** 2) / expected).sum())
        assert chi2 < 16.3, chi2  # p = 0.001 at 3 degrees of freedom (fewer here: stricter)


def test_rounding_never_hands_the_remainder_to_a_masked_last_action() -> None:
    """u just below 1 would take the last action by inverse CDF; masked, the last allowed one takes it."""

    class NearlyOne(np.random.Generator):
        def random(self, size=None):  # type: ignore[no-untyped-def, override]
            return np.full(size, np.nextafter(1.0, 0.0))

    allowed = np.array([[1, 1, 0, 1, 1, 1, 0]], dtype=bool)
    rng = NearlyOne(np.random.PCG64(0))
    _, actions, pr_a = POLICY.decide(THETA, PHI[:1], rng, np.zeros(1, bool), allowed)
    assert actions.tolist() == [[1, 2]] and pr_a[0] > 0
