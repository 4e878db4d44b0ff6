"""Controllers of the paper: nominal PD control (Section IV-A)."""

from dbb_gym.control.nominal import NominalController, NominalGains, Target

__all__ = ["NominalController", "NominalGains", "Target"]
