"""Scenes: readers for the 3DGS-CD layout, COLMAP models and bare folders, with validation, and
the synthetic scene generator (`gscd.scene.synth`)."""

from gscd.scene.loader import Scene, load_scene

__all__ = ["Scene", "load_scene"]
