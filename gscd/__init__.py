"""gscd: 3D Gaussian Splatting change detection (3DGS-CD) as a stage-cached DAG workflow tool."""

__version__ = "0.1.0"
