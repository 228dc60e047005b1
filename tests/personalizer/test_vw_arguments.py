"""Personalizer policies' Vowpal Wabbit arguments, read as this service's learner settings."""

from __future__ import annotations

import re

import pytest

from service.personalizer.vw_arguments import ArgumentsError, format_arguments, parse_arguments


def test_personalizer_s_default_policy_arguments_are_read() -> None:
    settings = parse_arguments("--cb_explore_adf --epsilon 0.2 --power_t 0 -l 0.001 --cb_type mtr -q ::")
    assert settings == {"bits": 18, "interactions": [["*", "*"]], "epsilon": 0.2, "learning_rate": 0.001}


def test_vw_s_defaults_apply_and_no_q_means_no_interactions() -> None:
    assert parse_arguments("--cb_explore_adf") == {
        "bits": 18, "interactions": [], "epsilon": 0.05, "learning_rate": 0.5,
    }  # fmt: skip
    assert parse_arguments("--learning_rate=0.25 -b 12")["learning_rate"] == 0.25
    assert parse_arguments("--bit_precision 12")["bits"] == 12


def test_formatted_arguments_read_back_the_same() -> None:
    settings = {"bits": 10, "interactions": [["*", "*"]], "epsilon": 0.1, "learning_rate": 2.0}
    assert parse_arguments(format_arguments(settings)) == settings


@pytest.mark.parametrize(
    ("arguments", "words"),
    [
        ("--cb_explore_adf --nn 3", "--nn is not supported"),
        ("-q ab", "only `-q ::`"),
        ("--power_t 0.5", "must be 0"),
        ("-l", "needs a value"),
        ("-l fast", "needs a number"),
        ("-l -1", "above 0"),
        ("-l nan", "finite"),
        ("-b 40", "from 1 to 28"),
        ("--epsilon 1.5", "between 0 and 1"),
        ("--cb_explore_adf=1", "takes no value"),
        ("--epsilon 'unclosed", "cannot be split"),
    ],
)
def test_arguments_this_service_cannot_learn_with_are_refused_naming_why(arguments: str, words: str) -> None:
    with pytest.raises(ArgumentsError, match=re.escape(words)):
        parse_arguments(arguments)


def test_both_users_of_the_one_reader_agree_on_l_cb_adf_and_epsilon() -> None:
    """configurations/policy and the evaluations' candidates read one parser (they used to differ)."""
    from service.personalizer.policy import parse_arguments as policy_arguments

    line = "--cb_explore_adf --cb_adf --epsilon 0.3 -l 0.02 -b 12 -q ::"
    policy, candidate = policy_arguments(line), parse_arguments(line)
    assert policy.learner == {"learning_rate": 0.02} and candidate["learning_rate"] == 0.02
    assert policy.exploration_percentage == 30.0 and candidate["epsilon"] == 0.3
    assert (
        (policy.bits, policy.interactions)
        == (candidate["bits"], candidate["interactions"])
        == (12, [["*", "*"]])
    )
    assert policy_arguments("--cb_explore_adf").exploration_percentage is None  # absent: the loop's stays


def test_softmax_and_lambda_name_the_regression_learner_and_other_explorers_are_refused() -> None:
    from service.personalizer.policy import PolicyError
    from service.personalizer.policy import parse_arguments as policy_arguments

    assert policy_arguments("--cb_explore_adf --softmax --lambda 3").learner == {
        "kind": "softmax_regression", "temperature": 3.0,
    }  # fmt: skip
    for explorer in ("--squarecb", "--regcb", "--bag 5", "--cover 3"):
        with pytest.raises(PolicyError, match="not served"):
            policy_arguments(f"--cb_explore_adf {explorer}")
