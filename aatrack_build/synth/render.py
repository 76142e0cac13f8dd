"""Vectorised rendering with Open3D's ray caster: colour, z-depth and per-object masks in one pass.

Static geometry (ground, trees, buildings) lives in one scene built once;
the vehicles of a frame go into a small scene built per frame; per pixel the
nearer hit wins. Colour lookup is done in bulk (cv2.remap for the ground's
mip-mapped texture, per-triangle materials for the rest); the sensor noise is
drawn on a second thread while the frame is shaded.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from aatrack_core.geometry import pixel_rays
from aatrack_core.o3d import INVALID_ID, RayScene
from aatrack_core.threads import OneBlasThread

from .scene import Mesh

SUN = np.array([0.45, -0.35, 0.82]) / np.linalg.norm([0.45, -0.35, 0.82])
GLASS = np.array([0.10, 0.13, 0.17])
CAR_TRIS = 24  # two boxes
VEHICLE = 100  # the geometry id a pixel whose nearest hit is a vehicle gets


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


def _rows(a: np.ndarray, at: np.ndarray) -> np.ndarray:
    """a[at] for an index array over the first axis (np.take: a third of the time of fancy indexing on rows)."""
    return np.take(a, at, axis=0)


def _put_rows(dst: np.ndarray, at: np.ndarray, src: np.ndarray) -> None:
    """dst[at] = src for rows of a contiguous (N, k) array, as whole rows (one copy per row, not per element)."""
    row = np.dtype((np.void, dst.dtype.itemsize * dst.shape[1]))
    dst.view(row).reshape(-1)[at] = np.ascontiguousarray(src, dst.dtype).view(row).reshape(-1)


def remap_points(src: np.ndarray, mx: np.ndarray, my: np.ndarray, border: int) -> np.ndarray:
    """Bilinear lookup of src at (mx, my) for a flat list of points (cv2.remap wants a 2D map < 32767 rows)."""
    n = len(mx)
    cols = 1024
    rows = -(-n // cols)
    X = np.zeros(rows * cols, np.float32)
    Y = np.zeros(rows * cols, np.float32)
    X[:n], Y[:n] = mx, my
    X, Y = X.reshape(rows, cols), Y.reshape(rows, cols)
    out = cv2.remap(src, X, Y, cv2.INTER_LINEAR, borderMode=border)
    return out.reshape(rows * cols, -1)[:n] if src.ndim == 3 else out.reshape(-1)[:n]


def terrain_mesh(terrain, extent: float) -> tuple[np.ndarray, np.ndarray]:
    """The ground's triangles over ±extent: the terrain's nodes within it, and a skirt out to it at the edge heights
    where it reaches beyond them (the field holds its edge value outside)."""
    ny, nx = terrain.z.shape
    xs = np.unique(np.clip(np.r_[-extent, terrain.x0 + terrain.cell * np.arange(nx), extent], -extent, extent))
    ys = np.unique(np.clip(np.r_[-extent, terrain.y0 + terrain.cell * np.arange(ny), extent], -extent, extent))
    xx, yy = np.meshgrid(xs, ys)
    V = np.column_stack([xx.ravel(), yy.ravel(), terrain.height(np.column_stack([xx.ravel(), yy.ravel()]))])
    w = len(xs)
    a = (np.arange(len(ys) - 1)[:, None] * w + np.arange(w - 1)[None, :]).ravel()
    F = np.vstack([np.column_stack([a, a + 1, a + w + 1]), np.column_stack([a, a + w + 1, a + w])])
    return V, F


def keep_freed_memory() -> None:
    """Let glibc's allocator keep freed memory for the next frame instead of handing it back to the system: each
    frame allocates and frees the same arrays (Open3D's hit records, the shading's temporaries), and faulting
    their pages in again took a tenth to a sixth of a frame (the renderer before the noise thread with and without
    it, each in its own process side by side: 960x540 151.7 -> 137.0 ms, 1920x1080 475.4 -> 403.6 ms a frame,
    one run). Arrays up to 32 MB come from the heap, which is trimmed only when 1 GB lies free at its top; the
    process keeps its peak. Process-wide, so the renderer's benchmark runs each renderer in its own process. A
    no-op without glibc."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    mallopt(M_TRIM_THRESHOLD, 1 << 30)
    mallopt(M_MMAP_THRESHOLD, 32 << 20)  # glibc's largest


def sensor_noise(rng: np.random.Generator, sigma: float, draws: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``rng.normal(0, sigma, out.shape)`` as float32 in ``out``, drawn into ``draws`` (float64, out's shape):
    NumPy's ``normal(0, s)`` is ``0 + s * standard_normal()`` draw for draw, so the frames do not change
    (``tests/build/test_synth.py`` holds NumPy to it); the buffers are the renderer's own, reused frame to frame."""
    rng.standard_normal(out=draws)
    draws *= sigma
    draws += 0.0  # as normal's 0 + s * z: no negative zeros
    out[...] = draws
    return out


class Renderer:
    def __init__(self, K: np.ndarray, width: int, height: int, texture: np.ndarray, tex_extent: float, tex_res: float,
                 trees: Mesh, buildings: Mesh, ground_extent: float, detail: np.ndarray, terrain=None):
        """``terrain``: the ground's relief (an ``aatrack_core.ground.Ground``); None or flat: the plane z = 0."""
        keep_freed_memory()
        self._one_blas = OneBlasThread()
        self.K, self.w, self.h = K, width, height
        self.rays_c = pixel_rays(K, width, height).reshape(-1, 3)
        self.static = RayScene()
        E = ground_extent
        if terrain is None or terrain.flat:
            self.g_ground = self.static.add(np.array([[-E, -E, 0], [E, -E, 0], [E, E, 0], [-E, E, 0]]),
                                            np.array([[0, 1, 2], [0, 2, 3]]))
        else:
            self.g_ground = self.static.add(*terrain_mesh(terrain, E))
        self.g_trees = self.static.add(trees.vertices, trees.triangles)
        self.g_build = self.static.add(buildings.vertices, buildings.triangles)
        self.trees, self.buildings = trees, buildings
        self.mips = [texture.astype(np.float32)]
        for _ in range(3):
            self.mips.append(cv2.pyrDown(self.mips[-1]))
        self.tex_extent, self.tex_res = tex_extent, tex_res
        self.detail = detail.astype(np.float32)  # (N, N) noise tile in [0, 1], wraps
        self._car_cache: dict[tuple, tuple] = {}
        yy, xx = np.mgrid[0:height, 0:width]
        r2 = ((xx - width / 2) / width) ** 2 + ((yy - height / 2) / height) ** 2
        self._vignette = (1 - 0.35 * r2)[..., None].astype(np.float32)
        self._rays = np.empty((height * width, 6), np.float32)
        self._noise64 = np.empty((height, width, 3))
        self._noise = np.empty((height, width, 3), np.float32)
        self._noise_thread = ThreadPoolExecutor(1)

    def _ground_colour(self, X: np.ndarray, footprint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Trilinear lookup in the texture's mip levels: each point blends its level ``lo`` (weight 1 - frac) and
        the next (weight frac); a point whose frac is 0 (finer than the texture) reads one level only, the other
        term being exactly zero. Returns the order of the points (by level) and their colours in that order, so
        that every level is a contiguous run and the caller places the colours once."""
        E, res = self.tex_extent, self.tex_res
        col = ((X[:, 0] + E) / res - 0.5).astype(np.float32)
        row = ((E - X[:, 1]) / res - 0.5).astype(np.float32)
        lvl = np.clip(np.log2(np.maximum(footprint / res, 1e-6)), 0, len(self.mips) - 1)
        lo = np.floor(lvl).astype(int)
        frac = lvl - lo
        flat = frac == 0
        order = np.argsort((2 * lo + flat).astype(np.int8), kind="stable")
        col, row, frac, key = col[order], row[order], frac[order][:, None], (2 * lo + flat)[order]
        ends = np.searchsorted(key, np.arange(2 * len(self.mips) + 1))
        out = np.empty((len(X), 3), np.float32)
        for k in range(len(self.mips)):
            a, b, c = ends[2 * k], ends[2 * k + 1], ends[2 * k + 2]  # [a, b) blend two levels, [b, c) one
            if c > a:
                np.multiply(1 - frac[a:c], self._mip_lookup(k, col[a:c], row[a:c]), out=out[a:c], casting="same_kind")
            if b > a and k + 1 < len(self.mips):
                out[a:b] += frac[a:b] * self._mip_lookup(k + 1, col[a:b], row[a:b])
        return order, out

    def _mip_lookup(self, k: int, col: np.ndarray, row: np.ndarray) -> np.ndarray:
        s = 2.0 ** k
        return remap_points(self.mips[k], (col + 0.5) / s - 0.5, (row + 0.5) / s - 0.5, cv2.BORDER_REFLECT_101)

    def _detail(self, a: np.ndarray, b: np.ndarray, scale: float) -> np.ndarray:
        n = self.detail.shape[0]
        return remap_points(self.detail, (a / scale) % n, (b / scale) % n, cv2.BORDER_WRAP)

    def vehicles_scene(self, cars: list[tuple[int, tuple, np.ndarray, float, float, float]]):
        """cars: (oid, dims, colour, x, y, yaw[, ground height under it]). Returns the scene, the material per
        triangle and the vertices (world, per car 16), or None."""
        if not cars:
            return None
        vs, fs, mats = [], [], []
        for i, car in enumerate(cars):
            _, dims, _, x, y, yaw = car[:6]
            z0 = car[6] if len(car) > 6 else 0.0
            key = tuple(np.round(dims, 3))
            if key not in self._car_cache:
                self._car_cache[key] = car_mesh(dims)
            v, f, m = self._car_cache[key]
            c, s = np.cos(yaw), np.sin(yaw)
            Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)
            vs.append(v @ Rz.T + np.array([x, y, z0], np.float32))
            fs.append(f + 16 * i)
            mats.append(m)
        sc = RayScene()
        V = np.vstack(vs)
        sc.add(V, np.vstack(fs))
        return sc, np.concatenate(mats), V

    def _rays_near(self, R: np.ndarray, t: np.ndarray, V: np.ndarray) -> np.ndarray:
        """Flat indices of the pixels whose rays can meet the vehicles: those inside a vehicle's projected bounding
        box (two pixels wider, against rounding); none for a vehicle wholly behind the camera (rays go forwards),
        every pixel for one that reaches across the camera's plane. A ray outside them misses every vehicle, so
        casting only these changes nothing but the time."""
        Xc = V.astype(np.float64).reshape(-1, 16, 3) @ R.T + t
        z = Xc[..., 2]
        ahead = (z > 1e-3).all(1)
        if ((z > 1e-3).any(1) & ~ahead).any():
            return np.arange(self.h * self.w)
        Xc = Xc[ahead]
        u = Xc[..., 0] / Xc[..., 2] * self.K[0, 0] + self.K[0, 2]
        v = Xc[..., 1] / Xc[..., 2] * self.K[1, 1] + self.K[1, 2]
        near = np.zeros((self.h, self.w), bool)
        for a, b, c, d in zip(np.floor(u.min(1) - 2.5), np.ceil(u.max(1) + 1.5),
                              np.floor(v.min(1) - 2.5), np.ceil(v.max(1) + 1.5)):
            near[int(np.clip(c, 0, self.h)):int(np.clip(d, 0, self.h)) + 1,
                 int(np.clip(a, 0, self.w)):int(np.clip(b, 0, self.w)) + 1] = True
        return np.flatnonzero(near)

    def render(self, R: np.ndarray, t: np.ndarray, cars: list, rng: np.random.Generator, noise_sigma: float):
        """Returns rgb (H, W, 3) uint8, z-depth (H, W) float32, visible car index (H, W) int32 (-1 none),
        unoccluded car index (H, W) int32, rendered with NumPy's BLAS on one thread
        (``aatrack_core.threads.OneBlasThread``).

        Each surface's colour is computed on its own pixels only (index arrays, no full-frame temporaries), the
        vehicles are cast only where they can be seen, the vignetting is made once and the sensor noise (the
        generator's first draws of the frame) is drawn while the frame is shaded: ``make bench`` synth_render
        compares it with the renderer before this, whose output it reproduces byte for byte."""
        with self._one_blas:
            return self._render(R, t, cars, rng, noise_sigma)

    def _render(self, R, t, cars, rng, noise_sigma):
        C = -R.T @ t
        C32 = C.astype(np.float32)
        dirs = self.rays_c @ R.astype(np.float32)
        rays = self._rays  # reused: a fresh 50 MB array per 1080p frame costs its page faults
        rays[:, :3] = C32
        rays[:, 3:] = dirs
        hs = self.static.cast(rays)
        noise = self._noise_thread.submit(sensor_noise, rng, noise_sigma, self._noise64, self._noise)
        depth, normal, geom, prim = hs["t"], hs["normal"], hs["geom"], hs["prim"]  # the cast's own: written in place
        n = len(depth)
        car_vis = np.full(n, -1, np.int32)
        car_all = np.full(n, -1, np.int32)
        dyn = self.vehicles_scene(cars)
        if dyn is not None:
            sc, mats, V = dyn
            sub = self._rays_near(R, t, V)
            hd = sc.cast(_rows(rays, sub))
            hit = hd["geom"] != INVALID_ID
            at = sub[hit]
            car_all[at] = (hd["prim"][hit] // CAR_TRIS).astype(np.int32)
            k = np.flatnonzero(hit)[hd["t"][hit] < depth[at]]  # cast rays whose vehicle hit is the nearer one
            j = sub[k]
            car_vis[j] = car_all[j]
            depth[j] = hd["t"][k]
            _put_rows(normal, j, _rows(hd["normal"], k))
            geom[j] = VEHICLE
            prim[j] = hd["prim"][k]
        rgb = np.zeros((n, 3), np.float32)

        def surface(g):
            """The pixels of geometry g, their rays' directions and the points they hit."""
            at = np.flatnonzero(geom == g)
            d = _rows(dirs, at)
            return at, d, C32[None, :] + depth[at, None] * d

        # ground
        at, d, X = surface(self.g_ground)
        if len(at):
            ray_len = np.sqrt((d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2])  # np.linalg.norm's sum
            cosi = np.abs(d[:, 2]) / ray_len
            foot = depth[at] * ray_len / self.K[0, 0] / np.maximum(cosi, 0.05)
            order, colour = self._ground_colour(X, foot)
            _put_rows(rgb, at[order], colour)
        # trees
        at, _, X = surface(self.g_trees)
        if len(at):
            base = self.trees.colour[prim[at]] * 255
            d = self._detail(X[:, 0] + 0.6 * X[:, 2], X[:, 1] - 0.4 * X[:, 2], 0.06)
            _put_rows(rgb, at, base * (0.55 + 0.9 * d[:, None]))
        # buildings
        at, _, X = surface(self.g_build)
        if len(at):
            base = self.buildings.colour[prim[at]] * 255
            kind = self.buildings.kind[prim[at]]
            d = self._detail(X[:, 0] + X[:, 2], X[:, 1] - X[:, 2], 0.04)
            col = base * (0.8 + 0.35 * d[:, None])
            wall = kind == 2
            nm = _rows(normal, at)
            hor = X[:, 0] * nm[:, 1] - X[:, 1] * nm[:, 0]
            win = wall & ((hor / 2.6) % 1.0 > 0.35) & ((hor / 2.6) % 1.0 < 0.8) & ((X[:, 2] / 3.0) % 1.0 > 0.35) \
                & ((X[:, 2] / 3.0) % 1.0 < 0.8) & (X[:, 2] > 1.0)
            col[win] = np.array([45, 55, 70]) + 40 * d[win, None]
            roof = kind == 3
            col[roof] = (90 + 60 * d[roof])[:, None] * np.array([1.0, 0.98, 0.95])
            _put_rows(rgb, at, col)
        # vehicles
        at = np.flatnonzero(geom == VEHICLE)
        if len(at):
            colours = np.array([c[2] for c in cars], np.float32) * 255
            col = colours[car_vis[at]]
            col[mats[prim[at]] == 1] = GLASS * 255
            _put_rows(rgb, at, col)
        # sky (rarely seen)
        at = np.flatnonzero(geom == INVALID_ID)
        rgb[at] = np.array([170, 195, 225])
        depth[at] = np.inf
        lam = np.clip(normal @ SUN.astype(np.float32), 0, 1)
        rgb *= (0.5 + 0.55 * lam)[:, None]
        img = rgb.reshape(self.h, self.w, 3)
        # lens: slight blur and vignetting; sensor: noise
        img = cv2.GaussianBlur(img, (0, 0), 0.6)
        img *= self._vignette
        img += noise.result()
        rgb8 = np.clip(img, 0, 255).astype(np.uint8)
        return (rgb8, depth.reshape(self.h, self.w), car_vis.reshape(self.h, self.w),
                car_all.reshape(self.h, self.w))
