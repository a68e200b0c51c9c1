"""sb3-uambrl: uncertainty-aware model-based RL (Wu, Huang, Lv) for Stable-Baselines3."""

from sb3_uambrl.envs import register_envs
register_envs()
from sb3_uambrl.uambrl import UAMBRLSAC

__all__ = ["UAMBRLSAC"]
__version__ = "0.1.0"
