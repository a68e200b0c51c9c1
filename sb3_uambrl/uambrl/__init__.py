"""The UA-MBRL algorithm (Sec. IV, Table I)."""

from sb3_uambrl.uambrl.uambrl_sac import UAMBRLSAC

__all__ = ["UAMBRLSAC"]
