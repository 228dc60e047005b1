"""The one definition of learner settings, for `/v1` policies and Personalizer loops alike.

`LearnerSpec` is the request and response form of `service.rl.learner.LearnerSettings` (the maths'
frozen dataclass): a `/v1` policy's `learner` field (create, patch, out, theta export and import),
a Personalizer loop's `learner` in `configurations/service`, and what `configurations/policy`'s Vowpal
Wabbit arguments map to (service/personalizer/vw_arguments.py). It imports `service.rl` only.

Which learner a policy gets (docs/engine.md, "Learners"):

* `{"kind": "article"}`: the article's rule, bit for bit, with the policy's own `learning_rate`,
  `objective`, `derivative`, `baseline`, `min_probability` and `reward_model`. The templates
  (`hello_world`, `puck_world`) and policies trained by jobs have it; so has every policy stored
  before learners existed (migration 0018 wrote it down), and a new policy that sets any of the
  article rule's own settings (those five fields) without a `learner`: it asked for that rule.
* otherwise, the recommended learner, `RECOMMENDED` (chosen on bench/learning.py's suite).
"""

from __future__ import annotations

import dataclasses
from typing import Annotated, Any, Literal

from pydantic import Field

from service.rl.learner import LearnerSettings
from service.schemas import Body

RECOMMENDED = LearnerSettings()
"""The learner of a new policy or loop that names none: softmax_regression at its defaults."""
ARTICLE = LearnerSettings(kind="article")
ARTICLE_OPTIONS = ("learning_rate", "objective", "derivative", "baseline", "reward_model")
"""A policy's fields that only the article's rule reads: setting one asks for that rule."""


class LearnerSpec(Body):
    """How rewards move theta (service/rl/learner.py). Omitted fields take their defaults."""

    kind: Literal["article", "softmax_regression", "policy_gradient"] = Field(
        RECOMMENDED.kind,
        description="softmax_regression (recommended): theta is a reward model at temperature, "
        "fitted by normalised adaptive steps; policy_gradient: REINFORCE with a running-mean baseline "
        "and normalised adaptive steps; article: the article's rule with the policy's learning_rate.",
    )
    learning_rate: Annotated[float, Field(gt=0, le=1e6, allow_inf_nan=False)] = Field(
        RECOMMENDED.learning_rate,
        description="eta of the normalised adaptive step (VW's -l; unused by article, whose alpha is "
        "the policy's or challenger's learning_rate).",
    )
    temperature: Annotated[float, Field(gt=0, le=1e6, allow_inf_nan=False)] = Field(
        RECOMMENDED.temperature,
        description="softmax_regression: lambda, logits = lambda x predicted reward (VW's --lambda).",
    )
    epsilon: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] = Field(
        RECOMMENDED.epsilon,
        description="Uniform mixing of the largest head: every action gets at least epsilon / K_max "
        "(VW's --epsilon; unused by article, whose floor is min_probability).",
    )
    baseline_rate: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)] = Field(
        RECOMMENDED.baseline_rate, description="policy_gradient: beta of the running-mean baseline."
    )

    def settings(self) -> LearnerSettings:
        return LearnerSettings(**self.model_dump())

    @classmethod
    def of(cls, settings: LearnerSettings) -> LearnerSpec:
        return cls(**dataclasses.asdict(settings))  # the same fields, by name


def settings_from_json(stored: dict[str, Any] | None) -> LearnerSettings:
    """A stored learner (a `LearnerSpec`'s JSON); None (a row from before learners) is the article's."""
    return ARTICLE if stored is None else LearnerSpec.model_validate(stored).settings()


def settings_to_json(settings: LearnerSettings) -> dict[str, Any]:
    return LearnerSpec.of(settings).model_dump()
