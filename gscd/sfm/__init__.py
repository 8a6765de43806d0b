"""Pre-change SfM, known-pose triangulation, post-change localization and scene normalisation
with pycolmap 4.x. See docs/sfm.md."""
