"""Vectorised rendering with Open3D's ray caster: colour, z-depth and per-object masks in one pass.

Static geometry (ground, trees, buildings) lives in one scene built once;
the vehicles of a frame go into a small scene built per frame; per pixel the
nearer hit wins. Colour lookup is done in bulk (cv2.remap for the ground's
mip-mapped texture, per-triangle materials for the rest).
"""

from __future__ import annotations

import cv2
import numpy as np

from aatrack_core.geometry import pixel_rays
from aatrack_core.o3d import INVALID_ID, RayScene

from .scene import Mesh

SUN = np.array([0.45, -0.35, 0.82]) / np.linalg.norm([0.45, -0.35, 0.82])
GLASS = np.array([0.10, 0.13, 0.17])
CAR_TRIS = 24  # two boxes


def car_mesh(dims) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices (16, 3), triangles (24, 3) and material per triangle (0 body, 1 glass, 2 roof) of a vehicle at the origin."""
    L, W, H = dims
    cab = 0.5 if L < 5 else 0.85

    def box(x0, x1, y0, y1, z0, z1):
        v = np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)], np.float32)
        f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
        return v, f

    zb = 0.62 * H if L < 5 else 0.45 * H
    v1, f1 = box(-L / 2, L / 2, -W / 2, W / 2, 0.28, zb)
    v2, f2 = box(-L / 2 * cab - (0.1 * L if L < 5 else -0.05 * L), L / 2 * cab - (0.1 * L if L < 5 else -0.05 * L),
                 -W / 2 * 0.92, W / 2 * 0.92, zb, H)
    v = np.vstack([v1, v2])
    f = np.vstack([f1, f2 + 8])
    mat = np.zeros(24, np.int8)
    mat[12:] = 1
    n2 = np.cross(v[f[12:, 1]] - v[f[12:, 0]], v[f[12:, 2]] - v[f[12:, 0]])
    mat[12:][n2[:, 2] > 0.5] = 2
    return v, f, mat


def remap_points(src: np.ndarray, mx: np.ndarray, my: np.ndarray, border: int) -> np.ndarray:
    """Bilinear lookup of src at (mx, my) for a flat list of points (cv2.remap wants a 2D map < 32767 rows)."""
    n = len(mx)
    cols = 1024
    rows = -(-n // cols)
    pad = rows * cols - n
    X = np.pad(mx.astype(np.float32), (0, pad)).reshape(rows, cols)
    Y = np.pad(my.astype(np.float32), (0, pad)).reshape(rows, cols)
    out = cv2.remap(src, X, Y, cv2.INTER_LINEAR, borderMode=border)
    return out.reshape(rows * cols, -1)[:n] if src.ndim == 3 else out.reshape(-1)[:n]


class Renderer:
    def __init__(self, K: np.ndarray, width: int, height: int, texture: np.ndarray, tex_extent: float, tex_res: float,
                 trees: Mesh, buildings: Mesh, ground_extent: float, detail: np.ndarray):
        self.K, self.w, self.h = K, width, height
        self.rays_c = pixel_rays(K, width, height).reshape(-1, 3)
        self.static = RayScene()
        E = ground_extent
        self.g_ground = self.static.add(np.array([[-E, -E, 0], [E, -E, 0], [E, E, 0], [-E, E, 0]]), np.array([[0, 1, 2], [0, 2, 3]]))
        self.g_trees = self.static.add(trees.vertices, trees.triangles)
        self.g_build = self.static.add(buildings.vertices, buildings.triangles)
        self.trees, self.buildings = trees, buildings
        self.mips = [texture.astype(np.float32)]
        for _ in range(3):
            self.mips.append(cv2.pyrDown(self.mips[-1]))
        self.tex_extent, self.tex_res = tex_extent, tex_res
        self.detail = detail.astype(np.float32)  # (N, N) noise tile in [0, 1], wraps
        self._car_cache: dict[tuple, tuple] = {}

    def _ground_colour(self, X: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        E, res = self.tex_extent, self.tex_res
        col = ((X[:, 0] + E) / res - 0.5).astype(np.float32)
        row = ((E - X[:, 1]) / res - 0.5).astype(np.float32)
        lvl = np.clip(np.log2(np.maximum(footprint / res, 1e-6)), 0, len(self.mips) - 1)
        out = np.zeros((len(X), 3), np.float32)
        lo = np.floor(lvl).astype(int)
        frac = (lvl - lo)[:, None]
        for k, tex in enumerate(self.mips):
            sel = (lo == k) | (lo == k - 1)
            if not sel.any():
                continue
            s = 2.0 ** k
            c = remap_points(tex, (col[sel] + 0.5) / s - 0.5, (row[sel] + 0.5) / s - 0.5, cv2.BORDER_REFLECT_101)
            wgt = np.where((lo[sel] == k)[:, None], 1 - frac[sel], frac[sel])
            out[sel] += wgt * c
        return out

    def _detail(self, a: np.ndarray, b: np.ndarray, scale: float) -> np.ndarray:
        n = self.detail.shape[0]
        return remap_points(self.detail, (a / scale) % n, (b / scale) % n, cv2.BORDER_WRAP)

    def vehicles_scene(self, cars: list[tuple[int, tuple, np.ndarray, float, float, float]]):
        """cars: (oid, dims, colour, x, y, yaw). Returns the scene and per-car arrays, or None."""
        if not cars:
            return None
        vs, fs, mats = [], [], []
        for i, (_, dims, _, x, y, yaw) in enumerate(cars):
            key = tuple(np.round(dims, 3))
            if key not in self._car_cache:
                self._car_cache[key] = car_mesh(dims)
            v, f, m = self._car_cache[key]
            c, s = np.cos(yaw), np.sin(yaw)
            Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)
            vs.append(v @ Rz.T + np.array([x, y, 0], np.float32))
            fs.append(f + 16 * i)
            mats.append(m)
        sc = RayScene()
        sc.add(np.vstack(vs), np.vstack(fs))
        return sc, np.concatenate(mats)

    def render(self, R: np.ndarray, t: np.ndarray, cars: list, rng: np.random.Generator, noise_sigma: float):
        """Returns rgb (H, W, 3) uint8, z-depth (H, W) float32, visible car index (H, W) int32 (-1 none),
        unoccluded car index (H, W) int32."""
        C = -R.T @ t
        dirs = self.rays_c @ R.astype(np.float32)
        rays = np.concatenate([np.broadcast_to(C.astype(np.float32), dirs.shape), dirs], 1)
        hs = self.static.cast(rays)
        depth = hs["t"].copy()
        n = len(depth)
        car_vis = np.full(n, -1, np.int32)
        car_all = np.full(n, -1, np.int32)
        normal = hs["normal"]
        geom = hs["geom"].astype(np.int64)
        prim = hs["prim"].astype(np.int64)
        dyn = self.vehicles_scene(cars)
        if dyn is not None:
            sc, mats = dyn
            hd = sc.cast(rays)
            hit = hd["geom"] != INVALID_ID
            car_all[hit] = (hd["prim"][hit] // CAR_TRIS).astype(np.int32)
            nearer = hit & (hd["t"] < depth)
            car_vis[nearer] = car_all[nearer]
            depth[nearer] = hd["t"][nearer]
            normal = np.where(nearer[:, None], hd["normal"], normal)
            geom[nearer] = 100
            prim[nearer] = hd["prim"][nearer]
        X = C[None, :].astype(np.float32) + depth[:, None] * dirs
        rgb = np.zeros((n, 3), np.float32)
        # ground
        m = geom == self.g_ground
        if m.any():
            ray_len = np.linalg.norm(dirs[m], axis=1)
            cosi = np.abs(dirs[m, 2]) / ray_len
            foot = depth[m] * ray_len / self.K[0, 0] / np.maximum(cosi, 0.05)
            rgb[m] = self._ground_colour(X[m], foot)
        # trees
        m = geom == self.g_trees
        if m.any():
            base = self.trees.colour[prim[m]] * 255
            d = self._detail(X[m, 0] + 0.6 * X[m, 2], X[m, 1] - 0.4 * X[m, 2], 0.06)
            rgb[m] = base * (0.55 + 0.9 * d[:, None])
        # buildings
        m = geom == self.g_build
        if m.any():
            base = self.buildings.colour[prim[m]] * 255
            kind = self.buildings.kind[prim[m]]
            d = self._detail(X[m, 0] + X[m, 2], X[m, 1] - X[m, 2], 0.04)
            col = base * (0.8 + 0.35 * d[:, None])
            wall = kind == 2
            hor = X[m, 0] * normal[m, 1] - X[m, 1] * normal[m, 0]
            win = wall & ((hor / 2.6) % 1.0 > 0.35) & ((hor / 2.6) % 1.0 < 0.8) & ((X[m, 2] / 3.0) % 1.0 > 0.35) \
                & ((X[m, 2] / 3.0) % 1.0 < 0.8) & (X[m, 2] > 1.0)
            col[win] = np.array([45, 55, 70]) + 40 * d[win, None]
            roof = kind == 3
            col[roof] = (90 + 60 * d[roof])[:, None] * np.array([1.0, 0.98, 0.95])
            rgb[m] = col
        # vehicles
        m = geom == 100
        if m.any():
            idx = car_vis[m]
            colours = np.array([c[2] for c in cars], np.float32) * 255
            mat = mats[prim[m]]
            col = colours[idx]
            col[mat == 1] = GLASS * 255
            rgb[m] = col
        # sky (rarely seen)
        m = geom == INVALID_ID
        rgb[m] = np.array([170, 195, 225])
        depth[m] = np.inf
        lam = np.clip(normal @ SUN.astype(np.float32), 0, 1)
        rgb *= (0.5 + 0.55 * lam)[:, None]
        img = rgb.reshape(self.h, self.w, 3)
        # lens: slight blur and vignetting; sensor: noise
        img = cv2.GaussianBlur(img, (0, 0), 0.6)
        yy, xx = np.mgrid[0:self.h, 0:self.w]
        r2 = ((xx - self.w / 2) / self.w) ** 2 + ((yy - self.h / 2) / self.h) ** 2
        img *= (1 - 0.35 * r2)[..., None].astype(np.float32)
        img += rng.normal(0, noise_sigma, img.shape).astype(np.float32)
        rgb8 = np.clip(img, 0, 255).astype(np.uint8)
        return (rgb8, depth.reshape(self.h, self.w).astype(np.float32), car_vis.reshape(self.h, self.w),
                car_all.reshape(self.h, self.w))
