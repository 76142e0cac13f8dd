"""Camera and plane math shared by the builder and the tracker.

Conventions (see schemas/README.md): world->camera poses X_c = R X_w + t,
quaternions (w, x, y, z) as COLMAP stores them, camera x right, y down, z forward,
pixel centres at +0.5.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def look_at(centre: np.ndarray, target: np.ndarray, roll: float = 0.0, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World->camera rotation of a camera at ``centre`` looking at ``target`` (COLMAP axes)."""
    z = np.asarray(target, float) - np.asarray(centre, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    if roll:
        c, s = np.cos(roll), np.sin(roll)
        R = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) @ R
    return R


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z) with w >= 0."""
    x, y, z, w = Rotation.from_matrix(np.asarray(R, float)).as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def qvec_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> rotation matrix."""
    w, x, y, z = np.asarray(q, float)
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def project(K: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) -> pixels (N, 2) and z-depth (N,)."""
    Xc = X @ R.T + t
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (Xc[:, :2] / z[:, None]) * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
    return uv, z


def cuboid_corners(xy, yaw: float, dims) -> np.ndarray:
    """The 8 corners (8, 3) of a box of dims (length, width, height) standing on the plane z = 0 at xy, its length
    along yaw."""
    L, W, H = dims
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[xy[0] + c * a - s * b, xy[1] + s * a + c * b, z] for a in (-L / 2, L / 2)
                     for b in (-W / 2, W / 2) for z in (0.0, H)])


def pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Camera-frame ray directions with z = 1 through pixel centres: (H, W, 3) float32."""
    u = (np.arange(width, dtype=np.float32) + 0.5 - K[0, 2]) / K[0, 0]
    v = (np.arange(height, dtype=np.float32) + 0.5 - K[1, 2]) / K[1, 1]
    d = np.empty((height, width, 3), np.float32)
    d[..., 0] = u[None, :]
    d[..., 1] = v[:, None]
    d[..., 2] = 1.0
    return d


def pixel_to_plane(K: np.ndarray, R: np.ndarray, t: np.ndarray, uv: np.ndarray, plane=(0.0, 0.0, 1.0, 0.0)):
    """Intersect pixel rays with the world plane n·X = d (SPEC eqs. 4-6, done in world coordinates).

    Returns world points (N, 3) and z-depth (N,); rays that miss (parallel or behind) give NaN.
    """
    n = np.asarray(plane[:3], float)
    d = float(plane[3])
    C = -R.T @ t
    rc = np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))])
    rw = rc @ R  # world directions, camera-z component 1
    den = rw @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (d - n @ C) / den
    s = np.where(s > 0, s, np.nan)
    return C + s[:, None] * rw, s
