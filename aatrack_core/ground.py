"""The local ground: a smooth height field over the ground frame, so terrain that is not one plane is described.

The ground frame's z = 0 is the plane the cloud stage fits; on it lies a height field ``z = h(x, y)``, bilinear on a
regular grid of nodes (metres). A flat ground is the field that is zero everywhere, and every function here then
gives exactly what the plane alone gave (``pixel_to_plane``), bit for bit. Readers take it from
``ground_plane.json``'s ``ground_surface`` (absent in builds made before it: flat).

The cloud stage fits it (``fit``) to the filtered cloud: weighted least squares with a prior on how much the ground
bends, rejecting points farther than a band (the plane's inlier distance) from the current surface: trees and
buildings stand above the band, and relief beyond it is reached round by round.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from .geometry import cuboid_corners, pixel_to_plane


@dataclass(frozen=True)
class Ground:
    """Heights ``z`` (ny, nx) of the nodes at x0 + i·cell, y0 + j·cell (row j, column i), bilinear between them and
    held at the edge value outside."""

    x0: float = 0.0
    y0: float = 0.0
    cell: float = 1.0
    z: np.ndarray = None  # type: ignore[assignment]

    def __post_init__(self):
        if self.z is None:
            object.__setattr__(self, "z", np.zeros((1, 1)))
        object.__setattr__(self, "_flat", not np.any(self.z))  # asked on every projection: once here

    @property
    def flat(self) -> bool:
        return self._flat

    def height(self, xy: np.ndarray) -> np.ndarray:
        """Ground height (metres, ground frame) under points xy (N, 2): bilinear between the nodes, the edge
        nodes' values beyond them (``scipy.ndimage.map_coordinates``, order 1, mode ``nearest``: one call, a third of
        the time of the same sums in numpy for the few points a tracker step asks about)."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        if self.flat:
            return np.zeros(len(xy))
        return ndimage.map_coordinates(self.z, [(xy[:, 1] - self.y0) / self.cell, (xy[:, 0] - self.x0) / self.cell],
                                       order=1, mode="nearest")

    def above(self, X: np.ndarray) -> np.ndarray:
        """Height of points X (N, 3) above the ground under them."""
        X = np.atleast_2d(X)
        return X[:, 2] - self.height(X[:, :2])

    def lift(self, xy: np.ndarray, offset: float | np.ndarray = 0.0) -> np.ndarray:
        """3D points (N, 3) ``offset`` metres above the ground at xy."""
        xy = np.atleast_2d(np.asarray(xy, float))
        return np.column_stack([xy, self.height(xy) + offset])

    def cuboid(self, xy, yaw: float, dims) -> np.ndarray:
        """The 8 corners (8, 3) of a box of dims (length, width, height) standing on the ground at xy (its base at
        the ground's height there), its length along yaw."""
        corners = cuboid_corners(xy, yaw, dims)
        if not self.flat:
            corners[:, 2] += self.height(np.asarray(xy, float)[None])[0]
        return corners

    def intersect(self, K: np.ndarray, R: np.ndarray, t: np.ndarray, uv: np.ndarray, offset: float = 0.0,
                  tol_m: float = 1e-4, iterations: int = 30) -> tuple[np.ndarray, np.ndarray]:
        """Where pixel rays meet the surface ``offset`` metres above the ground: world points (N, 3) and z-depth
        (N,), NaN where a ray misses. Fixed-point iteration from the plane z = offset: a ray's point is moved to the
        height of the ground under it; the step shrinks by the slope times the ray's horizontal-to-vertical ratio,
        so it converges wherever the ray is steeper than the ground (tol_m: the last step's size)."""
        uv = np.atleast_2d(np.asarray(uv, float))
        X, s = pixel_to_plane(K, R, t, uv, (0.0, 0.0, 1.0, offset))
        if self.flat:
            return X, s
        C = -R.T @ t
        at = np.flatnonzero(np.isfinite(s))  # the rays still iterated, and their rays, points and distances
        rw = np.column_stack([(uv[at, 0] - K[0, 2]) / K[0, 0], (uv[at, 1] - K[1, 2]) / K[1, 1], np.ones(len(at))]) @ R
        rn, Xa, sa = np.linalg.norm(rw, axis=1), X[at], s[at]
        for _ in range(iterations):
            if not len(at):
                break
            with np.errstate(divide="ignore", invalid="ignore"):
                s_new = (self.height(Xa[:, :2]) + offset - C[2]) / rw[:, 2]
            s_new = np.where(s_new > 0, s_new, np.nan)
            step = np.abs(s_new - sa) * rn
            sa = s_new
            Xa = C + s_new[:, None] * rw
            s[at], X[at] = sa, Xa
            if not np.nanmax(step, initial=0.0) > tol_m:
                break
            keep = np.isfinite(sa)
            if not keep.all():
                at, rw, rn, Xa, sa = at[keep], rw[keep], rn[keep], Xa[keep], sa[keep]
        return X, s

    def to_json(self) -> dict:
        return {"x0": float(self.x0), "y0": float(self.y0), "cell_m": float(self.cell),
                "heights_m": np.round(self.z, 4).tolist()}

    @classmethod
    def from_json(cls, d: dict | None) -> "Ground":
        if not d:
            return cls()
        return cls(float(d["x0"]), float(d["y0"]), float(d["cell_m"]), np.asarray(d["heights_m"], float))

    @classmethod
    def load(cls, ground_plane_json: Path) -> "Ground":
        """The ground of a build (``ground_plane.json``); flat where the file has no surface."""
        return cls.from_json(json.loads(Path(ground_plane_json).read_text()).get("ground_surface"))


FLAT = Ground()


MIN_SIGMA_M = 0.02
"""No point's height is trusted to better than this (a texture's blur, the ground's own roughness)."""

MAX_NODES = 10_000
"""A field over a wider area gets longer cells, so that it has at most this many nodes: 10 m cells cover 1 km × 1 km
with them, and the fit's twelve sparse solves took 3.9 s there (50,000 points over 6 km × 6 km, 60 m cells; 22.7 s
with 40,000 nodes)."""


def fit(xyz: np.ndarray, cell: float, band_m: float, bend: float, sigma: np.ndarray | None = None,
        rounds: int = 12) -> tuple[Ground, np.ndarray]:
    """A height field through the ground points among xyz (N, 3, ground frame, metres). Returns it and the points
    within the band of it (its support).

    Each round solves the weighted least-squares fit of the nodes to the points within ``band_m`` of the last
    surface (starting from z = 0, the plane): each point weighs 1 / sigma² (its expected height error in metres;
    by default a band's worth, band_m / 2.5), and the bending of the surface, the second differences of
    neighbouring nodes, is held to about ``bend`` × cell (a change of slope of ``bend`` from one cell to the next:
    a thin plate, so slopes cost nothing and bends do, and it bridges the areas without ground points). So the
    surface leaves the plane only where well-measured points say so: noisy points (a hover's) barely move it. Relief
    beyond the band is reached round by round, as the surface follows the points at its edge. The cells are
    ``cell`` long, or longer where the area would need over ``MAX_NODES``."""
    from scipy import sparse
    from scipy.sparse.linalg import spsolve

    xyz = np.asarray(xyz, float)
    lo = np.percentile(xyz[:, :2], 0.5, axis=0)
    hi = np.percentile(xyz[:, :2], 99.5, axis=0)
    cell = max(cell, float(np.sqrt(np.prod(hi - lo + 2 * cell) / MAX_NODES)))
    lo, hi = lo - cell, hi + cell
    nx, ny = (np.ceil((hi - lo) / cell).astype(int) + 1).tolist()
    keep = np.all((xyz[:, :2] >= lo) & (xyz[:, :2] <= lo + cell * (np.array([nx, ny]) - 1)), axis=1)
    P = xyz[keep]
    gx, gy = (P[:, 0] - lo[0]) / cell, (P[:, 1] - lo[1]) / cell
    i, j = np.minimum(gx.astype(int), nx - 2), np.minimum(gy.astype(int), ny - 2)
    a, b = gx - i, gy - j
    n = len(P)
    rows = np.repeat(np.arange(n), 4)
    cols = np.column_stack([j * nx + i, j * nx + i + 1, (j + 1) * nx + i, (j + 1) * nx + i + 1]).ravel()
    vals = np.column_stack([(1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b]).ravel()
    A = sparse.csr_matrix((vals, (rows, cols)), shape=(n, nx * ny))
    D = _second_differences(nx, ny)
    sig = np.full(len(xyz), band_m / 2.5) if sigma is None else np.asarray(sigma, float)
    pw = 1.0 / np.maximum(sig[keep], MIN_SIGMA_M) ** 2
    DtD = (D.T @ D) / (bend * cell) ** 2
    z = np.zeros(nx * ny)
    for _ in range(rounds):
        w = (np.abs(P[:, 2] - A @ z) <= band_m) * pw
        if (w > 0).sum() < 3:
            break
        Aw = A.multiply(w[:, None]).tocsr()
        z = spsolve((A.T @ Aw + DtD + 1e-9 * sparse.eye(nx * ny)).tocsc(), Aw.T @ P[:, 2])
    g = Ground(float(lo[0]), float(lo[1]), float(cell), z.reshape(ny, nx))
    support = np.zeros(len(xyz), bool)
    support[np.flatnonzero(keep)] = np.abs(P[:, 2] - A @ z) <= band_m
    return g, support


def _second_differences(nx: int, ny: int):
    """Sparse operator of the second differences along x and along y of a (ny, nx) node grid, and the mixed one."""
    from scipy import sparse

    idx = np.arange(nx * ny).reshape(ny, nx)
    r, c, v = [], [], []
    k = 0

    def add(nodes, weights):
        nonlocal k
        for m_, wt in zip(nodes, weights):
            r.append(np.full(m_.size, 0) + k + np.arange(m_.size))
            c.append(m_.ravel())
            v.append(np.full(m_.size, wt, float))
        k += nodes[0].size

    if nx >= 3:
        add([idx[:, :-2], idx[:, 1:-1], idx[:, 2:]], [1.0, -2.0, 1.0])
    if ny >= 3:
        add([idx[:-2, :], idx[1:-1, :], idx[2:, :]], [1.0, -2.0, 1.0])
    if nx >= 2 and ny >= 2:
        s = np.sqrt(2.0)
        add([idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]], [s, -s, -s, s])
    if not r:
        return sparse.csr_matrix((0, nx * ny))
    return sparse.csr_matrix((np.concatenate(v), (np.concatenate(r), np.concatenate(c))), shape=(k, nx * ny))
