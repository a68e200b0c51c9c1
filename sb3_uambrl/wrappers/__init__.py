"""Reward shaping of Sec. V-C (eqs. 24-27) as gymnasium wrappers."""

from sb3_uambrl.wrappers.ngu_networks import NGUEmbeddingNet
from sb3_uambrl.wrappers.ngu_reward import NGUReward
from sb3_uambrl.wrappers.potential_shaping import PotentialShaping
from sb3_uambrl.wrappers.shaped_reward import ObjectiveReward, make_shaped_env

__all__ = ["NGUEmbeddingNet", "NGUReward", "ObjectiveReward", "PotentialShaping", "make_shaped_env"]
