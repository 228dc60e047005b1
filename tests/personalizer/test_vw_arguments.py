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
