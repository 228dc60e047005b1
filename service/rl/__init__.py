"""The pure-numpy learning engine: policies, feature maps, environments and the REINFORCE trainer.

It imports neither the HTTP nor the database layer and is usable as a library on its own.
"""

from service.rl.features import FeatureMap, FeatureMapName, make_feature_map, n_features_for
from service.rl.policy import Derivative, Objective, SoftmaxLinearPolicy, stable_softmax

__all__ = [
    "Derivative",
    "FeatureMap",
    "FeatureMapName",
    "Objective",
    "SoftmaxLinearPolicy",
    "make_feature_map",
    "n_features_for",
    "stable_softmax",
]
