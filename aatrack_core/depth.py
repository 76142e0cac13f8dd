"""Reading baked depth maps: depth at arbitrary pixels without loading more than one frame's arrays.

A frame's NPZ holds the composite z-depth on a grid (pixel centres at
stride·i + stride/2), a structure mask and a validity mask. Where the grid cell
is ground, the reader recomputes depth exactly from the ground (the plane, and the
local height field on it, ``aatrack_core.ground``) and the frame's pose, so ground
depth is exact at any pixel; structure uses the grid.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from . import schema
from .geometry import intrinsics_matrix, qvec_to_rotmat
from .ground import FLAT, Ground


class DepthMaps:
    """``DepthMaps(layout.depth).at(frame, uv)`` -> z-depth in metres (NaN where unknown)."""

    def __init__(self, folder: Path, cache_frames: int = 8, ground: Ground | None = None):
        """``ground``: the build's local ground; by default the one in ``ground_plane.json`` beside the folder."""
        self.folder = Path(folder)
        if ground is None:
            gp = self.folder.parent / "ground_plane.json"
            ground = Ground.load(gp) if gp.exists() else FLAT
        self.ground = ground
        idx = schema.read_parquet(self.folder / "depth_index.parquet", "depth_index").to_pydict()
        self.index = {f: i for i, f in enumerate(idx["frame"])}
        self.rows = idx
        self._load = lru_cache(maxsize=cache_frames)(self._load_uncached)

    def frames(self) -> list[int]:
        return list(self.rows["frame"])

    def _load_uncached(self, frame: int) -> dict:
        i = self.index.get(frame)
        if i is None:
            raise KeyError(f"{self.folder}: no depth map for frame {frame} (unregistered?)")
        path = self.folder / self.rows["file"][i]
        with np.load(path) as z:
            depth = z["depth"].astype(np.float32)
            shape = depth.shape
            structure = np.unpackbits(z["structure"])[: shape[0] * shape[1]].reshape(shape).astype(bool)
            valid = np.unpackbits(z["valid"])[: shape[0] * shape[1]].reshape(shape).astype(bool)
        if depth.shape != (self.rows["grid_height"][i], self.rows["grid_width"][i]):
            raise ValueError(f"{path}: depth map is {depth.shape}, index says "
                             f"{(self.rows['grid_height'][i], self.rows['grid_width'][i])}")
        r = {k: self.rows[k][i] for k in ("stride", "fx", "fy", "cx", "cy")}
        return {"depth": depth, "structure": structure, "valid": valid, "R": qvec_to_rotmat(self.rows["qvec"][i]),
                "t": np.asarray(self.rows["tvec"][i]), "K": intrinsics_matrix(r["fx"], r["fy"], r["cx"], r["cy"]),
                "stride": r["stride"]}

    def grid(self, frame: int) -> dict:
        """The frame's arrays (depth, structure, valid) and camera (R, t, K, stride)."""
        return self._load(frame)

    def structure_depth(self, frame: int) -> tuple[np.ndarray, float]:
        """The grid's depth where structure is seen and +inf elsewhere (float32), and its smallest value: made once
        per loaded frame, for the occlusion masks of every object tracked through it."""
        g = self._load(frame)
        if "structure_depth" not in g:
            g["structure_depth"] = structure_depth(g)
        return g["structure_depth"]

    def at(self, frame: int, uv: np.ndarray) -> np.ndarray:
        """z-depth at pixel positions uv (N, 2) (image frame, continuous coordinates)."""
        return self._lookup(frame, uv, exact_ground=True)

    def structure_at(self, frame: int, uv: np.ndarray) -> np.ndarray:
        """Like ``at``, but +inf where the ground is seen: the depth of what stands on it, for occlusion tests. A
        point above the ground is never hidden by the ground itself wherever the pixel's ray is steeper than the
        ground (where ``Ground.intersect`` converges: the ray meets the surface once, behind the point), so such a
        test needs no ray-surface intersection for the ground's pixels."""
        return self._lookup(frame, uv, exact_ground=False)

    def _lookup(self, frame: int, uv: np.ndarray, exact_ground: bool) -> np.ndarray:
        g = self._load(frame)
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        s = g["stride"]
        H, W = g["depth"].shape
        ci = np.clip(np.floor(uv[:, 0] / s).astype(int), 0, W - 1)
        ri = np.clip(np.floor(uv[:, 1] / s).astype(int), 0, H - 1)
        inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < W * s) & (uv[:, 1] < H * s)
        out = g["depth"][ri, ci].copy()
        ground = ~g["structure"][ri, ci]
        if ground.any():
            out[ground] = ground_depth(g["K"], g["R"], g["t"], uv[ground], self.ground) if exact_ground else np.inf
        out[~(inside & g["valid"][ri, ci])] = np.nan
        return out


def structure_depth(grid: dict) -> tuple[np.ndarray, float]:
    """A depth grid's depth where structure is seen and +inf elsewhere (float32), and its smallest value."""
    sd = np.where(grid["structure"] & grid["valid"], grid["depth"], np.inf).astype(np.float32)
    return sd, float(sd.min(initial=np.inf))


def ground_depth(K: np.ndarray, R: np.ndarray, t: np.ndarray, uv: np.ndarray, ground: Ground = FLAT) -> np.ndarray:
    """z-depth of the ground at pixels uv: the plane z = 0 (ground frame) in closed form, SPEC eqs. 4-6, or the
    local height field on it (``Ground.intersect``).

    With the plane n_c·X = d_c in camera coordinates, z_c = f d_c / (a_c x_i + b_c y_i + c_c f)
    for image coordinates (x_i, y_i) relative to the principal point (fx and fy handled separately).
    """
    if not ground.flat:
        return ground.intersect(K, R, t, uv)[1]
    n_c = R @ np.array([0.0, 0.0, 1.0])  # plane normal in camera coordinates
    d_c = float(n_c @ t)  # n_w·X_w = 0  ->  n_c·(X_c - t) = 0  ->  n_c·X_c = n_c·t
    x = (uv[:, 0] - K[0, 2]) / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    den = n_c[0] * x + n_c[1] * y + n_c[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = d_c / den
    return np.where(z > 0, z, np.nan)
