"""A thin wrapper over PyBullet's CPU TinyRenderer that renders in the gscd camera convention.

TinyRenderer samples each pixel at integer window coordinates and flips y, so the image it
returns for a standard OpenGL projection with principal point (cx, cy) is the pinhole image of
principal point (cx + 0.5, cy - 0.5) in the +0.5 pixel-centre convention. Measured with
fronto-parallel squares (mask centroid minus projected centre, 20 random placements each):
(+0.505, -0.501) px at 320x240, (+0.503, -0.500) at 640x480. `TINY_PIXEL_OFFSET` removes it
inside the projection matrix, so the intrinsics we write are the images' exact intrinsics.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gscd.cameras import R_to_quat_wxyz

TINY_PIXEL_OFFSET = (0.5, -0.5)
"""Where TinyRenderer puts the principal point relative to the projection matrix's, pixels."""

HIDDEN_Z = -100.0
"""Objects absent from a scene are parked this far below the floor (outside every view)."""


def projection_matrix(K: np.ndarray, width: int, height: int, near: float, far: float) -> np.ndarray:
    """OpenGL projection (4, 4) reproducing pinhole ``K`` (+0.5 convention) in TinyRenderer."""
    fx, fy = K[0, 0], K[1, 1]
    cx = K[0, 2] - TINY_PIXEL_OFFSET[0]
    cy = K[1, 2] - TINY_PIXEL_OFFSET[1]
    return np.array(
        [
            [2 * fx / width, 0, 1 - 2 * cx / width, 0],
            [0, 2 * fy / height, 2 * cy / height - 1, 0],
            [0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)],
            [0, 0, -1, 0],
        ]
    )


class TinyRenderer:
    """One PyBullet DIRECT client holding static, untouchable visual bodies (no physics)."""

    def __init__(self, texture_dir: Path, near: float = 0.05, far: float = 12.0):
        import pybullet

        self._p = pybullet
        self.cid = pybullet.connect(pybullet.DIRECT)
        self.texture_dir = Path(texture_dir)
        self.near, self.far = near, far
        self._n_tex = 0

    def close(self) -> None:
        if self.cid is not None:
            self._p.disconnect(physicsClientId=self.cid)
            self.cid = None

    def __enter__(self) -> "TinyRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def add_body(self, mesh, texture: np.ndarray, T: np.ndarray | None) -> int:
        """Add a textured mesh (`meshes.Mesh`) at world pose ``T`` (4x4; None = hidden); body id."""
        import cv2

        assert texture.ndim == 3 and texture.shape[2] == 3 and texture.dtype == np.uint8
        p = self._p
        vs = p.createVisualShape(
            p.GEOM_MESH,
            vertices=mesh.vertices.tolist(),
            indices=[int(i) for i in mesh.indices],
            uvs=mesh.uvs.tolist(),
            normals=mesh.normals.tolist(),
            rgbaColor=[1, 1, 1, 1],
            specularColor=[0, 0, 0],
            physicsClientId=self.cid,
        )
        body = p.createMultiBody(baseMass=0, baseVisualShapeIndex=vs, physicsClientId=self.cid)
        path = self.texture_dir / f"tex_{self._n_tex:03d}.png"
        self._n_tex += 1
        cv2.imwrite(str(path), texture[..., ::-1])
        tex = p.loadTexture(str(path), physicsClientId=self.cid)
        p.changeVisualShape(body, -1, textureUniqueId=tex, physicsClientId=self.cid)
        self.set_pose(body, T)
        return body

    def set_pose(self, body: int, T: np.ndarray | None) -> None:
        """Place ``body`` at world pose ``T`` (4x4 rigid), or hide it when ``T`` is None."""
        if T is None:
            pos, quat_xyzw = [0.0, 0.0, HIDDEN_Z], [0.0, 0.0, 0.0, 1.0]
        else:
            w, x, y, z = R_to_quat_wxyz(T[:3, :3])
            pos, quat_xyzw = T[:3, 3].tolist(), [x, y, z, w]
        self._p.resetBasePositionAndOrientation(body, pos, quat_xyzw, physicsClientId=self.cid)

    def render(
        self, K: np.ndarray, w2c: np.ndarray, width: int, height: int, light_dir=(0.4, -0.3, 1.0)
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render one view. K (3, 3) +0.5 convention, w2c (4, 4) OpenCV axes.

        Returns rgb (H, W, 3) uint8, z-depth (H, W) float32 metres (``far`` where empty) and
        body ids (H, W) int32 (-1 where empty).
        """
        assert K.shape == (3, 3) and w2c.shape == (4, 4)
        p = self._p
        view = np.diag([1.0, -1.0, -1.0, 1.0]) @ w2c  # OpenCV -> OpenGL camera axes
        proj = projection_matrix(K, width, height, self.near, self.far)
        _, _, rgba, zbuf, seg = p.getCameraImage(
            width,
            height,
            viewMatrix=view.T.reshape(-1).tolist(),  # PyBullet wants column-major
            projectionMatrix=proj.T.reshape(-1).tolist(),
            renderer=p.ER_TINY_RENDERER,
            lightDirection=list(light_dir),
            lightColor=[1.0, 1.0, 1.0],
            lightAmbientCoeff=0.55,
            lightDiffuseCoeff=0.5,
            lightSpecularCoeff=0.0,
            shadow=0,
            physicsClientId=self.cid,
        )
        rgb = np.asarray(rgba, np.uint8).reshape(height, width, 4)[..., :3].copy()
        zbuf = np.asarray(zbuf, np.float64).reshape(height, width)
        # OpenGL depth-buffer value -> z-depth along the optical axis.
        depth = self.far * self.near / (self.far - (self.far - self.near) * zbuf)
        seg = np.asarray(seg, np.int32).reshape(height, width)
        return rgb, depth.astype(np.float32), seg
