"""Applications of the change-detection results (paper section VI): the robot workspace-reset
plan (`gscd.apps.reset_plan`) and the fast sparse-view 3DGS update (`gscd.apps.update`)."""
