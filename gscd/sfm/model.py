"""Conversions between pycolmap reconstructions and gscd cameras / point tables."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gscd.cameras import CameraSet, make_K


@dataclass
class SparsePoints:
    """A sparse point cloud with colours and track statistics (M points)."""

    xyz: np.ndarray
    """(M, 3) float64 world positions."""
    rgb: np.ndarray
    """(M, 3) uint8 colours."""
    track_length: np.ndarray
    """(M,) int64 number of images observing each point."""
    error: np.ndarray
    """(M,) float64 mean reprojection error in pixels."""

    def __len__(self) -> int:
        return len(self.xyz)

    def to_table(self):
        """As a pyarrow Table with columns ``x y z r g b track_length error``."""
        import pyarrow as pa

        return pa.table(
            {
                "x": self.xyz[:, 0], "y": self.xyz[:, 1], "z": self.xyz[:, 2],
                "r": pa.array(self.rgb[:, 0], pa.uint8()), "g": pa.array(self.rgb[:, 1], pa.uint8()),
                "b": pa.array(self.rgb[:, 2], pa.uint8()),
                "track_length": pa.array(self.track_length, pa.int64()), "error": self.error,
            },
            metadata={"gscd.schema": "gscd.points", "gscd.schema_version": "1"},
        )

    @classmethod
    def from_table(cls, table) -> "SparsePoints":
        need = ["x", "y", "z", "r", "g", "b", "track_length", "error"]
        missing = [c for c in need if c not in table.column_names]
        if missing:
            raise ValueError(f"points table: missing column(s) {missing}; has {table.column_names}")
        col = lambda c: table.column(c).to_numpy()  # noqa: E731
        return cls(
            xyz=np.stack([col("x"), col("y"), col("z")], -1).astype(np.float64).reshape(-1, 3),
            rgb=np.stack([col("r"), col("g"), col("b")], -1).astype(np.uint8).reshape(-1, 3),
            track_length=col("track_length").astype(np.int64),
            error=col("error").astype(np.float64),
        )


def rigid_to_matrix(rigid) -> np.ndarray:
    """pycolmap Rigid3d -> 4x4 float64."""
    T = np.eye(4)
    T[:3] = rigid.matrix()
    return T


def camera_K(cam) -> np.ndarray:
    """pycolmap Camera (PINHOLE or SIMPLE_PINHOLE) -> 3x3 K in the +0.5 pixel convention."""
    p = np.asarray(cam.params, np.float64)
    if cam.model_name == "PINHOLE":
        return make_K(p[0], p[1], p[2], p[3])
    if cam.model_name == "SIMPLE_PINHOLE":
        return make_K(p[0], p[0], p[1], p[2])
    raise ValueError(f"camera {cam.camera_id}: model {cam.model_name} is not an undistorted pinhole")


def cameras_from_reconstruction(rec, names: list[str], out_names: list[str], split: list[str]) -> CameraSet:
    """Cameras of workspace images ``names`` (in order) as a CameraSet named ``out_names``.

    Images absent from or unregistered in ``rec`` get ``has_pose=False`` and identity poses;
    their K is still filled from their camera when the camera exists.
    """
    by_name = {im.name: im for im in rec.images.values()}
    n = len(names)
    K = np.tile(np.eye(3), (n, 1, 1))
    w2c = np.tile(np.eye(4), (n, 1, 1))
    has = np.zeros(n, bool)
    W = np.zeros(n, np.int64)
    H = np.zeros(n, np.int64)
    for i, name in enumerate(names):
        im = by_name.get(name)
        if im is None:
            continue
        cam = rec.cameras[im.camera_id]
        K[i] = camera_K(cam)
        W[i], H[i] = cam.width, cam.height
        if im.has_pose:
            w2c[i] = rigid_to_matrix(im.cam_from_world())
            has[i] = True
    return CameraSet(names=list(out_names), width=W, height=H, K=K, w2c=w2c, has_pose=has, split=list(split))


def points_from_reconstruction(rec) -> SparsePoints:
    """All 3D points of ``rec`` (sorted by point id for a deterministic order)."""
    ids = sorted(rec.points3D.keys())
    pts = [rec.points3D[i] for i in ids]
    if not pts:
        return SparsePoints(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, np.int64), np.zeros(0))
    return SparsePoints(
        xyz=np.array([p.xyz for p in pts], np.float64),
        rgb=np.array([p.color for p in pts], np.uint8),
        track_length=np.array([p.track.length() for p in pts], np.int64),
        error=np.array([p.error for p in pts], np.float64),
    )


def point_position_std(rec) -> np.ndarray:
    """(M,) std of each 3D point along its worst-constrained direction, per pixel of keypoint noise.

    From the point's track with poses and intrinsics fixed: covariance (sum_i J_i^T J_i)^-1 with
    J_i (2, 3) the pinhole projection Jacobian of observation i. Points sorted by id, as in
    `points_from_reconstruction`. Units: the reconstruction's world units per pixel.
    """
    ids = sorted(rec.points3D.keys())
    out = np.empty(len(ids))
    poses = {}
    for k, pid in enumerate(ids):
        p = rec.points3D[pid]
        A = np.zeros((3, 3))
        for e in p.track.elements:
            if e.image_id not in poses:
                im = rec.images[e.image_id]
                poses[e.image_id] = (im.cam_from_world().matrix(), rec.cameras[im.camera_id].mean_focal_length())
            T, f = poses[e.image_id]
            Xc = T[:3, :3] @ p.xyz + T[:3, 3]
            J = (f / Xc[2]) * np.array([[1.0, 0.0, -Xc[0] / Xc[2]], [0.0, 1.0, -Xc[1] / Xc[2]]]) @ T[:3, :3]
            A += J.T @ J
        w = np.linalg.eigvalsh(A)[0]
        out[k] = 1.0 / np.sqrt(w) if w > 0 else np.inf
    return out
