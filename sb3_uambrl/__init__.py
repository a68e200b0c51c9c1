"""sb3-uambrl: uncertainty-aware model-based RL (Wu, Huang, Lv) for Stable-Baselines3."""

from sb3_uambrl.baselines import MABSAC, MVESAC
from sb3_uambrl.envs import register_envs
from sb3_uambrl.uambrl import UAMBRLSAC

register_envs()  # the paper's driving scenarios as gymnasium ids (idempotent)

__all__ = ["MABSAC", "MVESAC", "UAMBRLSAC", "register_envs"]
__version__ = "0.2.0a0"  # CHANGELOG.md's 0.2.0, in development (PEP 440)
