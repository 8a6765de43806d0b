"""PyBullet (TinyRenderer, CPU) synthetic change-detection scenes with exact ground truth."""

from gscd.scene.synth.generate import synthesize
from gscd.scene.synth.layout import SCENARIOS

__all__ = ["synthesize", "SCENARIOS"]
