"""The pure-numpy learning engine: policies, feature maps, environments and the REINFORCE trainer.

It imports neither the HTTP nor the database layer and is usable as a library on its own;
Gymnasium is optional (``PuckWorld`` is a ``gymnasium.Env`` only when it is installed).
"""

from service.rl.features import FeatureMap, FeatureMapName, make_feature_map, n_features_for
from service.rl.hello_world import HELLO_WORLD_ACTIONS, HelloWorld, HelloWorldParams
from service.rl.policy import Derivative, Objective, SoftmaxLinearPolicy, stable_softmax
from service.rl.puck_world import (
    PUCK_WORLD_BAD_THETA,
    PUCK_WORLD_HEADS,
    PuckWorld,
    PuckWorldParams,
    VectorPuckWorld,
)
from service.rl.reinforce import (
    DivergenceError,
    EpochRecord,
    Trainer,
    TrainingConfig,
    apply_update,
    rollout,
)
from service.rl.rollouts import Evaluation, Trajectory, TrajectoryBatch, evaluate, run_episode, run_episodes

__all__ = [
    "HELLO_WORLD_ACTIONS",
    "PUCK_WORLD_BAD_THETA",
    "PUCK_WORLD_HEADS",
    "Derivative",
    "DivergenceError",
    "EpochRecord",
    "Evaluation",
    "FeatureMap",
    "FeatureMapName",
    "HelloWorld",
    "HelloWorldParams",
    "Objective",
    "PuckWorld",
    "PuckWorldParams",
    "SoftmaxLinearPolicy",
    "Trainer",
    "TrainingConfig",
    "Trajectory",
    "TrajectoryBatch",
    "VectorPuckWorld",
    "apply_update",
    "evaluate",
    "make_feature_map",
    "n_features_for",
    "rollout",
    "run_episode",
    "run_episodes",
    "stable_softmax",
]
