"""Scene normalisation (X_norm = s (X_in - c)) and similarity transforms of cameras / points."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gscd.cameras import CameraSet, camera_center


@dataclass
class Normalization:
    """A similarity ``X_norm = scale * (X_in - center)``; rotation is identity."""

    scale: float
    """Positive scale factor s."""
    center: np.ndarray
    """(3,) centre c in input coordinates."""

    @property
    def norm_from_input(self) -> np.ndarray:
        """4x4 matrix mapping homogeneous input points to normalised points."""
        T = np.eye(4)
        T[:3, :3] *= self.scale
        T[:3, 3] = -self.scale * np.asarray(self.center)
        return T

    def to_json(self) -> dict:
        return {"scale": float(self.scale), "center": [float(v) for v in self.center],
                "norm_from_input": self.norm_from_input.tolist()}

    @classmethod
    def from_json(cls, d: dict) -> "Normalization":
        try:
            scale, center = float(d["scale"]), np.asarray(d["center"], np.float64).reshape(3)
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"normalization: expected {{'scale': s, 'center': [3]}}, got {d!r}") from e
        if not (np.isfinite(scale) and scale > 0 and np.all(np.isfinite(center))):
            raise ValueError(f"normalization: scale must be > 0 and centre finite, got {scale}, {center}")
        return cls(scale, center)

    def points(self, xyz: np.ndarray) -> np.ndarray:
        """(M, 3) input points -> normalised points."""
        return self.scale * (np.asarray(xyz, np.float64) - self.center)

    def cameras(self, cams: CameraSet) -> CameraSet:
        """Cameras re-expressed in the normalised frame (rows without a pose stay identity)."""
        return transform_cameras(cams, np.eye(3), -self.scale * self.center, self.scale)


def transform_cameras(cams: CameraSet, R: np.ndarray, t: np.ndarray, s: float) -> CameraSet:
    """Apply the world similarity ``X' = s R X + t`` to world-to-camera poses.

    A camera with ``X_c = R_c X + t_c`` becomes ``X_c = R_c R^T X' + (t_c - R_c R^T t / s)`` up to
    the scale of its translation, which is multiplied by s (camera units follow the world).
    """
    out = cams.subset(np.arange(len(cams)))
    Rc, tc = cams.w2c[:, :3, :3], cams.w2c[:, :3, 3]
    Rn = Rc @ R.T
    tn = s * tc - np.einsum("nij,j->ni", Rn, t)
    w2c = np.tile(np.eye(4), (len(cams), 1, 1))
    w2c[:, :3, :3], w2c[:, :3, 3] = Rn, tn
    out.w2c = np.where(cams.has_pose[:, None, None], w2c, np.eye(4))
    return out


def compute_normalization(points: np.ndarray, centers: np.ndarray, quantile: float = 0.9) -> Normalization:
    """Centre on the median scene point and scale its ``quantile`` distance to 1.

    points: (M, 3) scene points; centers: (N, 3) camera centres, used instead when there are
    fewer than 10 points. The median and quantile make stray triangulations irrelevant.
    """
    P = np.asarray(points, np.float64).reshape(-1, 3)
    if len(P) < 10:
        P = np.asarray(centers, np.float64).reshape(-1, 3)
    if len(P) < 2:
        raise ValueError(f"normalization: need >= 2 points or camera centres, got {len(P)}")
    c = np.median(P, axis=0)
    r = float(np.quantile(np.linalg.norm(P - c, axis=1), quantile))
    if not np.isfinite(r) or r <= 0:
        raise ValueError("normalization: the scene points have zero extent (all identical)")
    return Normalization(1.0 / r, c)


def centers_of(cams: CameraSet) -> np.ndarray:
    """(K, 3) centres of the cameras that have a pose."""
    return camera_center(cams.w2c[cams.has_pose])
