"""The one internal camera convention, and converters from and to nerfstudio/OpenGL and COLMAP.

Internal convention (used by every stage and artifact):

- Axes: OpenCV camera frame, x right, y down, z forward (looking along +z).
- Pose: ``w2c`` is a 4x4 float64 world-to-camera rigid transform, ``X_cam = w2c @ X_world``.
- Pixels: continuous image coordinates with the *top-left pixel's centre at (0.5, 0.5)*
  (the COLMAP / gsplat / nerfstudio convention). A pinhole ``K`` maps camera points to these
  coordinates: ``u = fx * x / z + cx``. An image of width W spans u in [0, W]. To index the
  pixel holding continuous point (u, v) use ``(floor(v), floor(u))``; the centre of array pixel
  (row i, col j) is ``(j + 0.5, i + 0.5)``. OpenCV functions that use integer pixel centres
  need ``-0.5`` on the way in and ``+0.5`` on the way out.

A set of cameras travels between stages as a Parquet table (`CameraSet.to_table`), one row per
image, schema ``gscd.cameras``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Flip between OpenGL camera axes (x right, y up, z backward) and OpenCV axes.
_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def check_rigid(T: np.ndarray, what: str = "pose", tol: float = 1e-4) -> np.ndarray:
    """Validate a 4x4 rigid transform; return it as float64.

    Raises ValueError naming ``what`` when it is not finite, not 4x4, not orthonormal or not
    a proper rotation (det = +1), or when its last row is not (0, 0, 0, 1).
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{what}: expected a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{what}: matrix has non-finite entries")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > tol:
        raise ValueError(f"{what}: last row must be (0, 0, 0, 1), got {T[3].tolist()}")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > tol or np.linalg.det(R) < 0:
        raise ValueError(f"{what}: rotation part is not a proper rotation (non-rigid pose)")
    return T


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Exact inverse of a 4x4 rigid transform (or a stack ``(..., 4, 4)``)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def opengl_c2w_to_w2c(c2w_gl: np.ndarray) -> np.ndarray:
    """nerfstudio ``transform_matrix`` (OpenGL camera-to-world) -> internal world-to-camera."""
    c2w_cv = np.asarray(c2w_gl, dtype=np.float64) @ _GL_TO_CV
    return invert_rigid(c2w_cv)


def w2c_to_opengl_c2w(w2c: np.ndarray) -> np.ndarray:
    """Internal world-to-camera -> nerfstudio ``transform_matrix`` (OpenGL camera-to-world)."""
    return invert_rigid(w2c) @ _GL_TO_CV


def quat_wxyz_to_R(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> 3x3 rotation matrix (normalises first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def R_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """3x3 rotation -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def colmap_to_w2c(qvec_wxyz: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """COLMAP image pose (qvec in w, x, y, z order as in images.txt; tvec) -> 4x4 world-to-camera.

    COLMAP already uses OpenCV axes and world-to-camera, so only the layout changes. (pycolmap's
    ``Rotation3d.quat`` is x, y, z, w: reorder before calling this.)
    """
    T = np.eye(4)
    T[:3, :3] = quat_wxyz_to_R(qvec_wxyz)
    T[:3, 3] = np.asarray(tvec, dtype=np.float64)
    return T


def w2c_to_colmap(w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """4x4 world-to-camera -> COLMAP (qvec wxyz, tvec)."""
    w2c = np.asarray(w2c, dtype=np.float64)
    return R_to_quat_wxyz(w2c[:3, :3]), w2c[:3, 3].copy()


def camera_center(w2c: np.ndarray) -> np.ndarray:
    """Camera centre(s) in world coordinates: ``-R^T t``. Shape (..., 3)."""
    w2c = np.asarray(w2c, dtype=np.float64)
    return -np.einsum("...ji,...j->...i", w2c[..., :3, :3], w2c[..., :3, 3])


def project(points: np.ndarray, K: np.ndarray, w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points (N, 3) -> pixels (N, 2) in the +0.5 convention and depths (N,)."""
    P = np.asarray(points, dtype=np.float64)
    Xc = P @ w2c[:3, :3].T + w2c[:3, 3]
    z = Xc[:, 2]
    uv = (Xc[:, :2] / z[:, None]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return uv, z


def backproject_depth(depth: np.ndarray, K: np.ndarray, w2c: np.ndarray) -> np.ndarray:
    """Z-depth map (H, W) -> world points (H, W, 3) through pixel centres (+0.5 convention)."""
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    Xc = np.stack([x, y, depth], -1)
    c2w = invert_rigid(w2c)
    return Xc @ c2w[:3, :3].T + c2w[:3, 3]


def look_at_w2c(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World-to-camera (4, 4), OpenCV axes, camera at ``eye`` (3,) looking at ``target`` (3,).

    ``up`` is the world direction that appears upwards in the image (-y of the camera); when it is
    parallel to the viewing direction, world +y is used instead.
    """
    eye, target = np.asarray(eye, np.float64), np.asarray(target, np.float64)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def make_K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@dataclass
class CameraSet:
    """Cameras of one image stack (row i describes frame i of the matching image array).

    Fields are numpy arrays of length N (or N x ... for K and w2c).
    """

    names: list[str]
    """Frame names: the image path relative to the scene folder, e.g. ``rgb/frame_00001.png``."""
    width: np.ndarray
    """(N,) int image widths in pixels."""
    height: np.ndarray
    """(N,) int image heights in pixels."""
    K: np.ndarray
    """(N, 3, 3) float64 pinhole intrinsics in the +0.5 pixel convention."""
    w2c: np.ndarray
    """(N, 4, 4) float64 world-to-camera poses (OpenCV axes); identity where ``has_pose`` is False."""
    has_pose: np.ndarray
    """(N,) bool: whether the pose is known (from the scene, SfM or localization)."""
    split: list[str] = field(default_factory=list)
    """Per frame: ``pre``, ``det`` (post-change detection view) or ``eval`` (post-change evaluation view)."""
    distortion: np.ndarray | None = None
    """(N, 4) float64 k1, k2, p1, p2 (zero for undistorted images); None means all zero."""

    def __post_init__(self) -> None:
        n = len(self.names)
        self.width = np.asarray(self.width, dtype=np.int64).reshape(n)
        self.height = np.asarray(self.height, dtype=np.int64).reshape(n)
        self.K = np.asarray(self.K, dtype=np.float64).reshape(n, 3, 3)
        self.w2c = np.asarray(self.w2c, dtype=np.float64).reshape(n, 4, 4)
        self.has_pose = np.asarray(self.has_pose, dtype=bool).reshape(n)
        if not self.split:
            self.split = ["pre"] * n
        if len(self.split) != n:
            raise ValueError(f"CameraSet: {len(self.split)} split labels for {n} frames")
        self.distortion = (
            np.zeros((n, 4)) if self.distortion is None else np.asarray(self.distortion, np.float64).reshape(n, 4)
        )

    def __len__(self) -> int:
        return len(self.names)

    def subset(self, idx) -> "CameraSet":
        """Rows ``idx`` (a list/array of integer indices or a boolean mask) as a new CameraSet."""
        idx = np.arange(len(self))[np.asarray(idx)] if len(self) else np.zeros(0, int)
        return CameraSet(
            names=[self.names[i] for i in idx],
            width=self.width[idx],
            height=self.height[idx],
            K=self.K[idx],
            w2c=self.w2c[idx],
            has_pose=self.has_pose[idx],
            split=[self.split[i] for i in idx],
            distortion=self.distortion[idx],
        )

    def to_table(self):
        """As a pyarrow Table (schema metadata ``gscd.schema = gscd.cameras``)."""
        import pyarrow as pa

        n = len(self)
        cols = {
            "name": pa.array(self.names, pa.string()),
            "split": pa.array(self.split, pa.string()),
            "width": pa.array(self.width, pa.int64()),
            "height": pa.array(self.height, pa.int64()),
            "fx": pa.array(self.K[:, 0, 0]),
            "fy": pa.array(self.K[:, 1, 1]),
            "cx": pa.array(self.K[:, 0, 2]),
            "cy": pa.array(self.K[:, 1, 2]),
            "k1": pa.array(self.distortion[:, 0]),
            "k2": pa.array(self.distortion[:, 1]),
            "p1": pa.array(self.distortion[:, 2]),
            "p2": pa.array(self.distortion[:, 3]),
            "has_pose": pa.array(self.has_pose, pa.bool_()),
            "w2c": pa.FixedSizeListArray.from_arrays(pa.array(self.w2c.reshape(n * 16)), 16),
        }
        return pa.table(cols, metadata={"gscd.schema": "gscd.cameras", "gscd.schema_version": "1"})

    @classmethod
    def from_table(cls, table) -> "CameraSet":
        """Inverse of `to_table`. Raises ValueError naming a missing column."""
        need = ["name", "split", "width", "height", "fx", "fy", "cx", "cy", "has_pose", "w2c"]
        missing = [c for c in need if c not in table.column_names]
        if missing:
            raise ValueError(f"camera table: missing column(s) {missing}; has {table.column_names}")
        d = table.to_pydict()
        n = table.num_rows
        K = np.zeros((n, 3, 3))
        K[:, 0, 0], K[:, 1, 1] = d["fx"], d["fy"]
        K[:, 0, 2], K[:, 1, 2] = d["cx"], d["cy"]
        K[:, 2, 2] = 1.0
        dist = np.stack([np.asarray(d.get(k, [0.0] * n), np.float64) for k in ("k1", "k2", "p1", "p2")], -1)
        w2c = np.asarray(table.column("w2c").combine_chunks().flatten(), np.float64).reshape(n, 4, 4)
        return cls(
            names=list(d["name"]),
            width=d["width"],
            height=d["height"],
            K=K,
            w2c=w2c,
            has_pose=d["has_pose"],
            split=list(d["split"]),
            distortion=dist,
        )


def crop_intrinsics(K, x0, y0):
    """A copy of the (..., 3, 3) intrinsics ``K`` (numpy or torch) for the crop whose top-left
    pixel is (x0, y0): the principal point moves by (-x0, -y0); rendering the crop with it gives
    the full image's pixels there."""
    K = K.clone() if hasattr(K, "clone") else np.array(K, copy=True)
    K[..., 0, 2] -= x0
    K[..., 1, 2] -= y0
    return K
