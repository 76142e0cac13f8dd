"""The static scene of a generated sequence: roads, trees, buildings and parking bays.

The roundabout family lives here; the other families (crossroads, T-junction, straight road with tree rows,
parking lot beside a road) are in ``families``, which also draws their ground texture.

World frame = ground frame: metres, x east, y north, z up, origin at the
roundabout's centre on the ground (z = 0 is the ground plane).
Meshes are built with trimesh; the ground's look is a procedural texture.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import trimesh

RING_INNER = 9.0  # central island radius
RING_OUTER = 17.0  # outer edge of the circulating road
ARM_HALF = 4.0  # half width of an approach road (two lanes)
LANE_OFFSET = 2.0  # lane centre from the road's centre line
SIDEWALK = 3.0


@dataclass
class Layout2D:
    """Where things are on the ground."""

    arm_angles: np.ndarray  # outward directions of the approach roads (rad)
    trees: list[tuple[float, float, float, float]] = field(default_factory=list)  # x, y, canopy radius, canopy centre z
    buildings: list[tuple[float, float, float, float, float, float]] = field(default_factory=list)  # x, y, sx, sy, yaw, h
    parking: list[tuple[float, float, float]] = field(default_factory=list)  # x, y, yaw of parking bays
    family: str = "roundabout"
    roads: list[tuple[np.ndarray, float]] = field(default_factory=list)  # centre polylines (K, 2) and half widths
    routes: list[tuple[np.ndarray, float]] = field(default_factory=list)  # lane paths (0.25 m steps), yield arc length
    junction: tuple[float, float, float] | None = (0.0, 0.0, RING_OUTER)  # where traffic slows and yields: x, y, r
    lots: list[np.ndarray] = field(default_factory=list)  # asphalt polygons (parking lots)
    crossings: list[tuple[float, float, float]] = field(default_factory=list)  # zebra crossings: x, y, road heading


def unit(a):
    return np.array([np.cos(a), np.sin(a)])


def perp_right(d):
    """Right-hand side of a heading d (z up)."""
    return np.array([d[1], -d[0]])


def make_layout(rng: np.random.Generator, extent: float, family: str = "roundabout", tree_density: float = 1.0,
                building_density: float = 1.0) -> Layout2D:
    """The ground layout of a scene family, drawn from rng."""
    if family != "roundabout":
        from . import families

        return families.make(family, rng, extent, tree_density, building_density)
    lay = _roundabout(rng, extent)
    if tree_density < 1.0 or building_density < 1.0:  # thinned with an rng of its own: density 1 draws as before
        thin = np.random.default_rng([int(rng.integers(2 ** 31)), 5])
        lay.trees = [t for k, t in enumerate(lay.trees) if k == 0 or thin.random() < tree_density]
        lay.buildings = [b for b in lay.buildings if thin.random() < building_density]
    return lay


def _roundabout(rng: np.random.Generator, extent: float) -> Layout2D:
    base = rng.uniform(0, np.pi / 2)
    arms = (base + np.arange(4) * np.pi / 2 + rng.uniform(-0.15, 0.15, 4)) % (2 * np.pi)
    lay = Layout2D(arm_angles=arms)
    # central tree: the main occluder, plus a few bushes on the island
    lay.trees.append((0.0, 0.0, 5.5, 6.8))
    for a in rng.uniform(0, 2 * np.pi, 3):
        lay.trees.append((5.5 * np.cos(a), 5.5 * np.sin(a), 2.2, 2.6))
    # roadside trees along every arm, canopies reaching over the lanes
    for a in arms:
        u, p = unit(a), perp_right(unit(a))
        for side in (-1, 1):
            r = RING_OUTER + rng.uniform(6, 12)
            while r < extent * 0.9:
                off = side * (ARM_HALF + rng.uniform(1.2, 3.0))
                xy = r * u + off * p
                lay.trees.append((xy[0], xy[1], rng.uniform(2.8, 4.2), rng.uniform(5.0, 6.5)))
                r += rng.uniform(9, 16)
    # trees around the ring
    for a in np.linspace(0, 2 * np.pi, 9, endpoint=False) + rng.uniform(0, 0.6):
        if np.min(np.abs(np.angle(np.exp(1j * (arms - a))))) < 0.45:
            continue
        rr = RING_OUTER + SIDEWALK + rng.uniform(1.5, 4)
        lay.trees.append((rr * np.cos(a), rr * np.sin(a), rng.uniform(3.0, 4.5), rng.uniform(5.0, 7.0)))
    # buildings in the four corners between arms
    for k in range(4):
        a0, a1 = arms[k], arms[(k + 1) % 4]
        mid = np.angle(np.exp(1j * a0) + np.exp(1j * a1))
        for j in range(3):
            rr = rng.uniform(34, 60) + 18 * j
            if rr > extent * 0.9:
                break
            c = rr * unit(mid + rng.uniform(-0.25, 0.25))
            sx, sy = rng.uniform(10, 22), rng.uniform(10, 18)
            lay.buildings.append((c[0], c[1], sx, sy, mid + rng.uniform(-0.2, 0.2), rng.uniform(6, 15)))
    # rows of parking bays beside two arms, close to the ring (parked cars are distractors)
    for k, a in enumerate(arms[rng.permutation(4)[:2]]):
        u, p = unit(a), perp_right(unit(a))
        side = 1 if k == 0 else -1
        for i in range(10):
            xy = (RING_OUTER + 7 + i * 2.8) * u + side * (ARM_HALF + SIDEWALK + 3.2) * p
            lay.parking.append((xy[0], xy[1], a + np.pi / 2))
    return lay


# ----------------------------------------------------------------------------- ground texture


def _noise(rng, shape, octaves=((8, 1.0), (32, 0.6), (128, 0.4), (512, 0.3), (2048, 0.25))):
    """Multi-octave value noise in [0, 1] of the given shape (deterministic from rng)."""
    h, w = shape
    acc = np.zeros(shape, np.float32)
    tot = 0.0
    for cells, amp in octaves:
        ch, cw = max(2, int(cells * h / max(h, w))), max(2, int(cells * w / max(h, w)))
        g = rng.random((ch, cw), dtype=np.float32)
        acc += amp * cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
        tot += amp
    acc /= tot
    lo, hi = np.percentile(acc[:: 17, :: 17], [1, 99])
    return np.clip((acc - lo) / (hi - lo + 1e-6), 0, 1)


def texel_grid(n: int, extent: float, res: float) -> tuple[np.ndarray, np.ndarray]:
    """Ground x, y (metres) of every texel centre; row 0 is north."""
    xs = (np.arange(n, dtype=np.float32) + 0.5) * res - extent
    return np.broadcast_to(xs[None, :], (n, n)), np.broadcast_to(-xs[:, None], (n, n))


def grass(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    """Grass with dry patches (float32 RGB, n x n) and the three noise fields it was made of."""
    n1 = _noise(rng, (n, n))
    n2 = _noise(rng, (n, n))
    fine = _noise(rng, (n, n), ((256, 0.5), (1024, 0.7), (n // 2, 1.0)))
    img = np.empty((n, n, 3), np.float32)
    img[..., 0] = 60 + 40 * n1 + 25 * fine
    img[..., 1] = 95 + 55 * n1 + 30 * fine
    img[..., 2] = 45 + 25 * n2 + 15 * fine
    m = n2 > 0.82  # dry patches
    img[m] = np.stack([120 + 30 * fine[m], 105 + 30 * fine[m], 80 + 20 * fine[m]], -1)
    return img, n1, n2, fine


def ground_texture(lay: Layout2D, rng: np.random.Generator, extent: float, res: float) -> np.ndarray:
    """RGB uint8 texture of the ground over [-extent, extent]², res metres per pixel; row 0 is north."""
    if lay.family != "roundabout":
        from . import families

        return families.texture(lay, rng, extent, res)
    n = int(round(2 * extent / res))
    X, Y = texel_grid(n, extent, res)
    R = np.hypot(X, Y)
    img, n1, n2, fine = grass(rng, n)

    road = (R >= RING_INNER) & (R <= RING_OUTER)
    walk = (R > RING_OUTER) & (R <= RING_OUTER + SIDEWALK)
    white = np.zeros((n, n), bool)
    lw = 0.15
    ring_gap = np.zeros((n, n), bool)
    # flat views of the (contiguous) masks, written through by index below
    road_f, walk_f, white_f, gap_f = road.reshape(-1), walk.reshape(-1), white.reshape(-1), ring_gap.reshape(-1)
    R_f = R.reshape(-1)
    for a in lay.arm_angles:
        u = unit(a)
        across_all = Y * np.float32(u[0]) - X * np.float32(u[1])
        # everything an arm paints lies within ARM_HALF + SIDEWALK of its axis: the same values, element by element,
        # on those texels alone (a tenth of the texture; the masks over all of it took most of the texture's time)
        k = np.flatnonzero(np.abs(across_all).reshape(-1) <= ARM_HALF + SIDEWALK + 1.5)
        across = across_all.reshape(-1)[k]
        rows, cols = np.divmod(k, n)
        along = X[rows, cols] * np.float32(u[0]) + Y[rows, cols] * np.float32(u[1])
        aa = np.abs(across)
        on = (along > 0) & (aa <= ARM_HALF) & (R_f[k] > RING_INNER + 2)
        road_f[k] |= on
        walk_f[k] |= (along > RING_OUTER - 2) & (aa > ARM_HALF) & (aa <= ARM_HALF + SIDEWALK)
        gap_f[k] |= (along > 0) & (aa < ARM_HALF + 1.5)
        arm = on & (along > RING_OUTER)
        w = arm & (aa < lw / 1.5) & ((along / 4.0) % 1.0 < 0.5)  # dashed centre line
        w |= arm & (np.abs(aa - (ARM_HALF - 0.3)) < lw)  # edge lines
        w |= arm & (along > RING_OUTER + 8) & (along < RING_OUTER + 11) & ((across / 0.8) % 1.0 < 0.5)  # zebra
        w |= arm & (along > RING_OUTER + 0.6) & (along < RING_OUTER + 1.4) & (across < -0.2) & ((across / 0.6) % 1.0 < 0.55)
        white_f[k] |= w
    pave_v = 150 + 35 * fine[walk] + 20 * n1[walk]
    tiles = ((np.floor(X[walk] / 0.6) + np.floor(Y[walk] / 0.6)) % 2 == 0)
    img[walk] = np.stack([pave_v - 8 * tiles, pave_v - 10 * tiles, pave_v - 14 * tiles], -1)
    asph = 70 + 22 * n2[road] + 38 * fine[road]
    img[road] = np.stack([asph, asph, asph + 4], -1)
    k = np.flatnonzero((R_f >= RING_INNER) & (R_f <= RING_OUTER))  # the ring's markings, on the ring's texels
    rows, cols = np.divmod(k, n)
    Rk, ang = R_f[k], np.arctan2(Y[rows, cols], X[rows, cols])
    w = np.abs(Rk - (RING_INNER + 0.4)) < lw
    w |= (np.abs(Rk - (RING_OUTER - 0.4)) < lw) & ~gap_f[k]
    w |= (np.abs(Rk - 13.0) < lw / 1.5) & ((ang * 13.0 / 3.0) % 1.0 < 0.5)
    white_f[k] |= w
    paint_bays(img, white, lay.parking, X, Y, n2, fine, extent, res)
    return finish(img, white, road, fine)


def paint_bays(img, white, bays, X, Y, n2, fine, extent: float, res: float, lw: float = 0.15) -> None:
    """Parking bays: asphalt and side lines, computed in a window around each bay (in place)."""
    for x, y, yaw in bays:
        c = int((x + extent) / res)
        r0 = int((extent - y) / res)
        w = int(4 / res)
        sl = (slice(max(r0 - w, 0), r0 + w), slice(max(c - w, 0), c + w))
        d = unit(yaw)
        dx, dy = X[sl] - x, Y[sl] - y
        a1 = dx * d[0] + dy * d[1]
        a2 = -dx * d[1] + dy * d[0]
        bay = (np.abs(a2) < 1.5) & (np.abs(a1) < 2.8)
        sub = img[sl]
        v = 70 + 22 * n2[sl][bay] + 38 * fine[sl][bay]
        sub[bay] = np.stack([v, v, v + 4], -1)
        white[sl] |= (np.abs(np.abs(a2) - 1.4) < lw) & (np.abs(a1) < 2.6)


def finish(img, white, road, fine) -> np.ndarray:
    """Paint the markings, stain the asphalt, and return the texture as uint8."""
    paint = 205 + 30 * fine[white]
    img[white] = np.stack([paint, paint, paint - 5], -1)
    stains = (fine < 0.08) & road
    img[stains] *= 0.75
    return np.clip(img, 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------- meshes


@dataclass
class Mesh:
    vertices: np.ndarray  # (V, 3) float32
    triangles: np.ndarray  # (T, 3) int32
    colour: np.ndarray  # (T, 3) float32 base colour per triangle, 0..1
    part: np.ndarray  # (T,) int32 owner index (tree / building number)
    kind: np.ndarray  # (T,) int8 material: 0 canopy, 1 trunk, 2 wall, 3 roof


def _concat(parts: list[tuple[trimesh.Trimesh, np.ndarray, int, int]]) -> Mesh:
    vs, ts, cs, ps, ks = [], [], [], [], []
    off = 0
    for m, col, owner, kind in parts:
        vs.append(np.asarray(m.vertices, np.float32))
        ts.append(np.asarray(m.faces, np.int32) + off)
        nt = len(m.faces)
        cs.append(np.broadcast_to(np.asarray(col, np.float32), (nt, 3)))
        ps.append(np.full(nt, owner, np.int32))
        ks.append(np.full(nt, kind, np.int8) if np.isscalar(kind) else np.asarray(kind, np.int8))
        off += len(m.vertices)
    return Mesh(np.concatenate(vs), np.concatenate(ts), np.concatenate(cs), np.concatenate(ps), np.concatenate(ks))


def tree_mesh(lay: Layout2D, rng: np.random.Generator) -> Mesh:
    parts = []
    for i, (x, y, r, zc) in enumerate(lay.trees):
        s = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
        v = np.asarray(s.vertices)
        lump = 1 + 0.18 * np.sin(3.1 * v[:, 0] + rng.uniform(0, 6)) * np.sin(2.7 * v[:, 1] + rng.uniform(0, 6)) \
            + 0.08 * rng.standard_normal(len(v))
        v = v * lump[:, None] * np.array([r, r * rng.uniform(0.85, 1.0), r * rng.uniform(0.55, 0.75)])
        v += np.array([x, y, zc])
        canopy = trimesh.Trimesh(v, s.faces, process=False)
        g = rng.uniform(0.75, 1.1)
        parts.append((canopy, (0.20 * g, 0.38 * g, 0.13 * g), i, 0))
        trunk_h = max(zc - 0.5 * r, 0.8)
        trunk = trimesh.creation.cylinder(radius=0.12 * r ** 0.7, height=trunk_h, sections=8)
        trunk.apply_translation([x, y, trunk_h / 2])
        parts.append((trunk, (0.33, 0.24, 0.16), i, 1))
    return _concat(parts)


def building_mesh(lay: Layout2D, rng: np.random.Generator) -> Mesh:
    parts = []
    palette = np.array([[0.75, 0.70, 0.62], [0.62, 0.58, 0.55], [0.80, 0.78, 0.72], [0.55, 0.38, 0.30],
                        [0.70, 0.72, 0.75]])
    for i, (x, y, sx, sy, yaw, h) in enumerate(lay.buildings):
        b = trimesh.creation.box(extents=[sx, sy, h])
        b.apply_transform(trimesh.transformations.rotation_matrix(yaw, [0, 0, 1]))
        b.apply_translation([x, y, h / 2])
        kind = np.where(np.asarray(b.face_normals)[:, 2] > 0.5, 3, 2)
        parts.append((b, palette[rng.integers(len(palette))], i, kind))
    return _concat(parts)


def scene_trimesh(lay: Layout2D, trees: Mesh, buildings: Mesh, extent: float, ground=None) -> trimesh.Trimesh:
    """The static scene as one coloured trimesh (for PLY export and viewers); ``ground``: the terrain's relief
    (``terrain``), the renderer's ground mesh within ±extent."""
    if ground is None or ground.flat:
        g = trimesh.Trimesh([[-extent, -extent, 0], [extent, -extent, 0], [extent, extent, 0], [-extent, extent, 0]],
                            [[0, 1, 2], [0, 2, 3]], process=False)
    else:
        from .render import terrain_mesh

        g = trimesh.Trimesh(*terrain_mesh(ground, extent), process=False)
    g.visual.face_colors = [110, 130, 90, 255]
    out = [g]
    for m in (trees, buildings):
        t = trimesh.Trimesh(m.vertices, m.triangles, process=False)
        t.visual.face_colors = np.c_[(m.colour * 255).astype(np.uint8), np.full(len(m.colour), 255, np.uint8)]
        out.append(t)
    return trimesh.util.concatenate(out)


def terrain(rng: np.random.Generator, relief_m: float, wavelength_m: float, extent: float, cell_m: float = 5.0):
    """The ground's relief as a height field (``aatrack_core.ground.Ground``) over ±extent: three plane waves of
    random directions and phases, 0.7-1.4 times the wavelength, scaled so the field's largest height is relief_m.
    Flat (the plane z = 0) when relief_m is 0."""
    from aatrack_core.ground import FLAT, Ground

    if relief_m <= 0:
        return FLAT
    g = np.arange(-extent, extent + cell_m / 2, cell_m)
    xx, yy = np.meshgrid(g, g)
    z = np.zeros_like(xx)
    for lam, w in ((wavelength_m, 1.0), (0.7 * wavelength_m, 0.5), (1.4 * wavelength_m, 0.7)):
        a, ph = rng.uniform(0, 2 * np.pi, 2)
        z += w * np.sin(2 * np.pi * (np.cos(a) * xx + np.sin(a) * yy) / lam + ph)
    return Ground(float(g[0]), float(g[0]), cell_m, relief_m * z / np.abs(z).max())


def on_terrain(mesh: Mesh, ground) -> Mesh:
    """The mesh with every vertex raised by the ground's height under it (relief is gentle: a crown or a wall
    leans by the slope across its width)."""
    if ground.flat or not len(mesh.vertices):
        return mesh
    from dataclasses import replace

    V = mesh.vertices.astype(np.float64)
    V[:, 2] += ground.height(V[:, :2])
    return replace(mesh, vertices=V.astype(mesh.vertices.dtype))
