"""Scene families besides the roundabout: crossroads, T-junction, a straight road with tree rows, a parking lot
beside a road. Each is a road network (centre polylines with half widths), lane routes for the traffic, trees in
rows along the verges and scattered, buildings set back from the roads, and a ground texture drawn from them.

World frame as in ``scene``: metres, x east, y north, z up, origin at the scene's centre on the ground.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree

from .scene import ARM_HALF, LANE_OFFSET, SIDEWALK, Layout2D, finish, grass, paint_bays, perp_right, texel_grid, unit

FAMILIES = ("roundabout", "crossroads", "t_junction", "straight", "parking")
JUNCTION_R = ARM_HALF + 2.5
"""Half size of a junction's box: where the lanes of crossing roads start to turn."""


def make(family: str, rng: np.random.Generator, extent: float, tree_density: float, building_density: float) -> Layout2D:
    builders = {"crossroads": _crossroads, "t_junction": _t_junction, "straight": _straight, "parking": _parking}
    if family not in builders:
        raise ValueError(f"scene family {family!r} unknown (choose from {', '.join(FAMILIES)})")
    lay = builders[family](rng, extent - 5.0)
    lay.family = family
    _tree_rows(lay, rng, extent, tree_density)
    _scatter_trees(lay, rng, extent, tree_density)
    _buildings(lay, rng, extent, building_density)
    return lay


# ----------------------------------------------------------------------------- road networks


def _path(points: list[np.ndarray]) -> np.ndarray:
    from .traffic import _chaikin, _resample

    return _resample(_chaikin(np.array(points, float)))


def _arc_at(poly: np.ndarray, p: np.ndarray) -> float:
    return float(np.argmin(np.linalg.norm(poly - p, axis=1)) * 0.25)


def _turn(a_in: float, a_out: float, length: float) -> tuple[np.ndarray, float]:
    """Lane path from the far end of the arm at angle a_in into the junction and out along a_out (right-hand
    traffic), a quadratic curve through the junction box; returns it and the stop line's arc length."""
    u_in, u_out = unit(a_in), unit(a_out)
    p_in = perp_right(-u_in) * LANE_OFFSET
    p_out = perp_right(u_out) * LANE_OFFSET
    e, x = JUNCTION_R * u_in + p_in, JUNCTION_R * u_out + p_out
    A = np.column_stack([-u_in, u_out])
    if abs(np.linalg.det(A)) < 0.2:  # straight on
        ctrl = (e + x) / 2
    else:
        s = np.linalg.solve(A, x - e)
        ctrl = e - s[0] * u_in
    t = np.linspace(0, 1, 12)[:, None]
    curve = (1 - t) ** 2 * e + 2 * (1 - t) * t * ctrl + t ** 2 * x
    stop = (JUNCTION_R + 1.0) * u_in + p_in
    poly = _path([length * u_in + p_in, stop, *curve, length * u_out + p_out])
    return poly, _arc_at(poly, stop)


def _junction(rng: np.random.Generator, length: float, arms: np.ndarray) -> Layout2D:
    lay = Layout2D(arm_angles=arms % (2 * np.pi))
    for a in lay.arm_angles:
        lay.roads.append((np.array([[0.0, 0.0], length * unit(a)]), ARM_HALF))
        lay.crossings.append((*((JUNCTION_R + 4.5) * unit(a)), float(a)))
    for i, a_in in enumerate(lay.arm_angles):
        for j, a_out in enumerate(lay.arm_angles):
            if i != j:
                lay.routes.append(_turn(a_in, a_out, length))
    lay.junction = (0.0, 0.0, JUNCTION_R + 2.0)
    lay.parking.extend(_kerb_bays(rng, lay, length))
    return lay


def _crossroads(rng: np.random.Generator, length: float) -> Layout2D:
    base = rng.uniform(0, np.pi / 2)
    return _junction(rng, length, base + np.arange(4) * np.pi / 2 + rng.uniform(-0.12, 0.12, 4))


def _t_junction(rng: np.random.Generator, length: float) -> Layout2D:
    base = rng.uniform(0, 2 * np.pi)
    return _junction(rng, length, base + np.array([0.0, np.pi, np.pi / 2 + rng.uniform(-0.2, 0.2)]))


def _through_road(rng: np.random.Generator, length: float) -> tuple[Layout2D, np.ndarray]:
    a = rng.uniform(0, np.pi)
    u = unit(a)
    lay = Layout2D(arm_angles=np.array([a, a + np.pi]) % (2 * np.pi), junction=None)
    lay.roads.append((np.array([-length * u, length * u]), ARM_HALF))
    c0 = rng.uniform(-25, 25)  # a pedestrian crossing: where stop-and-go traffic waits
    lay.crossings.append((*(c0 * u), float(a)))
    for d in (u, -u):
        p = perp_right(d) * LANE_OFFSET
        poly = _path([-length * d + p, length * d + p])
        lay.routes.append((poly, _arc_at(poly, (c0 * u) - 3.0 * d + p)))
    return lay, u


def _straight(rng: np.random.Generator, length: float) -> Layout2D:
    lay, _ = _through_road(rng, length)
    lay.parking.extend(_kerb_bays(rng, lay, length))
    return lay


def _parking(rng: np.random.Generator, length: float) -> Layout2D:
    """A straight road and, beside it, a lot of bays in rows along two aisles; some cars drive through the lot."""
    lay, u = _through_road(rng, length)
    side = 1.0 if rng.random() < 0.5 else -1.0
    n = perp_right(u) * side  # from the road towards the lot
    along, depth = rng.uniform(40, 60), 2 * (3.0 + 5.6) + 2.0
    gap = ARM_HALF + SIDEWALK + 1.0
    c = rng.uniform(-15, 15) * u + (gap + depth / 2) * n
    corners = [c + sa * along / 2 * u + sd * depth / 2 * n for sa, sd in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    lay.lots.append(np.array(corners))
    aisle = c  # one aisle along the lot's middle, bay rows on either side
    for row in (-1, 1):
        for k in range(int((along - 4) // 2.9)):
            xy = aisle + (-along / 2 + 2 + (k + 0.5) * 2.9) * u + row * (3.0 + 2.8) * n
            lay.parking.append((xy[0], xy[1], float(np.arctan2(n[1], n[0]))))
    # routes through the lot, for the direction whose lane runs along it: in at one end, along the aisle, out
    tc = float(np.dot(c, u))
    for d in (u, -u):
        lane = perp_right(d) * LANE_OFFSET
        if np.dot(lane, n) <= 0:
            continue
        t0, t1 = tc - along / 2, tc + along / 2
        if np.dot(d, u) < 0:
            t0, t1 = -t1, -t0
        mid = (gap + depth / 2) * n
        edge = (ARM_HALF - 0.5) * n
        pts = [-length * d + lane, (t0 - 8) * d + lane, (t0 + 1) * d + edge, (t0 + 2) * d + (gap - 0.5) * n,
               (t0 + 4) * d + mid, (t1 - 4) * d + mid, (t1 - 2) * d + (gap - 0.5) * n, (t1 - 1) * d + edge,
               (t1 + 8) * d + lane, length * d + lane]
        lay.routes.append((_path(pts), -1.0))
        for t in (t0 + 2, t1 - 2):  # driveways from the road's edge into the lot
            lay.roads.append((np.array([t * d + ARM_HALF * n, t * d + (gap + 1.5) * n]), 4.5))  # flared
    return lay


def _kerb_bays(rng: np.random.Generator, lay: Layout2D, length: float) -> list[tuple[float, float, float]]:
    """A row of kerbside bays along one or two roads (parked look-alikes of the moving cars)."""
    out = []
    for poly, hw in lay.roads[:2]:
        a, b = poly[0], poly[-1]
        d = (b - a) / np.linalg.norm(b - a)
        side = 1.0 if rng.random() < 0.5 else -1.0
        s0 = rng.uniform(JUNCTION_R + 8, 0.5 * length) if lay.junction else rng.uniform(-0.4 * length, 0.1 * length)
        start = a + s0 * d if lay.junction else s0 * d
        for i in range(10):
            xy = start + i * 2.8 * d + side * (hw + SIDEWALK + 3.2) * perp_right(d)
            out.append((xy[0], xy[1], float(np.arctan2(d[1], d[0]) + np.pi / 2)))
    return out


# ----------------------------------------------------------------------------- trees and buildings


class _Free:
    """Distances from ground points to the roads' edges, and whether they fall in a parking lot."""

    def __init__(self, lay: Layout2D):
        pts, hws = [], []
        for poly, hw in lay.roads:
            seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
            s = np.r_[0, np.cumsum(seg)]
            t = np.arange(0, s[-1] + 0.5, 0.5)
            pts.append(np.column_stack([np.interp(t, s, poly[:, 0]), np.interp(t, s, poly[:, 1])]))
            hws.append(np.full(len(t), hw))
        self.tree = cKDTree(np.vstack(pts))
        self.hw = np.concatenate(hws)
        self.lay = lay
        self.lots = [cv2.convexHull(p.astype(np.float32)) for p in lay.lots]

    def to_edge(self, xy: np.ndarray) -> np.ndarray:
        d, k = self.tree.query(np.atleast_2d(xy), k=8)
        out = (d - self.hw[k]).min(1)
        if self.lay.junction is not None:
            jx, jy, jr = self.lay.junction
            out = np.minimum(out, np.hypot(xy[..., 0] - jx, xy[..., 1] - jy).reshape(-1) - jr)
        return out

    def in_lot(self, xy, margin: float = 0.0) -> bool:
        return any(cv2.pointPolygonTest(h, (float(xy[0]), float(xy[1])), True) > -margin for h in self.lots)


def _tree_rows(lay: Layout2D, rng: np.random.Generator, extent: float, density: float) -> None:
    """Trees in rows along both verges, canopies reaching over the lanes."""
    if density <= 0:
        return
    free = _Free(lay)
    for poly, hw in lay.roads:
        a, b = poly[0], poly[-1]
        L = np.linalg.norm(b - a)
        d = (b - a) / L
        for side in (-1, 1):
            s = rng.uniform(0, 8)
            while s < L:
                off = side * (hw + rng.uniform(1.2, 3.0))
                xy = a + s * d + off * perp_right(d)
                r = rng.uniform(2.6, 4.4)
                if np.abs(xy).max() < extent * 0.92 and free.to_edge(xy)[0] > 0.8 and not free.in_lot(xy, 1.0):
                    lay.trees.append((xy[0], xy[1], r, rng.uniform(4.5, 7.5)))
                s += rng.uniform(8, 15) / density


def _scatter_trees(lay: Layout2D, rng: np.random.Generator, extent: float, density: float) -> None:
    """Single trees in the fields and verges."""
    count = rng.poisson(density * (2 * extent) ** 2 / 2500)
    free = _Free(lay)
    for _ in range(count):
        xy = rng.uniform(-0.9 * extent, 0.9 * extent, 2)
        r = rng.uniform(2.0, 5.0)
        if free.to_edge(xy)[0] > 0.5 * r and not free.in_lot(xy, r):
            lay.trees.append((xy[0], xy[1], r, rng.uniform(3.5, 8.0)))


def _buildings(lay: Layout2D, rng: np.random.Generator, extent: float, density: float) -> None:
    """Blocks set back from the roads, not overlapping each other, the trees or the lots."""
    want = rng.poisson(density * (2 * extent) ** 2 / 4000)
    free = _Free(lay)
    trees = np.array([t[:2] for t in lay.trees]) if lay.trees else np.zeros((0, 2))
    placed = 0
    for _ in range(40 * want):
        if placed >= want:
            break
        c = rng.uniform(-0.88 * extent, 0.88 * extent, 2)
        sx, sy, h = rng.uniform(10, 22), rng.uniform(8, 18), rng.uniform(5, 20)
        _, k = free.tree.query(c)
        road_dir = lay.roads[0][0][-1] - lay.roads[0][0][0]
        yaw = np.arctan2(road_dir[1], road_dir[0]) + (np.pi / 2 if rng.random() < 0.5 else 0) + rng.normal(0, 0.08)
        R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        corners = c + np.array([[sx, sy], [sx, -sy], [-sx, sy], [-sx, -sy], [0, 0]]) / 2 @ R.T
        if (free.to_edge(corners) < SIDEWALK + 2.0).any() or any(free.in_lot(p, 3.0) for p in corners):
            continue
        rad = 0.5 * np.hypot(sx, sy)
        if any(np.hypot(c[0] - b[0], c[1] - b[1]) < rad + 0.5 * np.hypot(b[2], b[3]) + 3 for b in lay.buildings):
            continue
        if len(trees) and (np.linalg.norm(trees - c, axis=1) < rad + 3).any():
            continue
        lay.buildings.append((c[0], c[1], sx, sy, yaw, h))
        placed += 1


# ----------------------------------------------------------------------------- texture


def texture(lay: Layout2D, rng: np.random.Generator, extent: float, res: float) -> np.ndarray:
    """RGB uint8 ground texture of a road network (asphalt, pavements, markings, lots, bays) on grass."""
    n = int(round(2 * extent / res))
    X, Y = texel_grid(n, extent, res)
    img, n1, n2, fine = grass(rng, n)
    road = np.zeros((n, n), np.uint8)
    walk = np.zeros((n, n), np.uint8)
    paint = np.zeros((n, n), np.uint8)
    S = 16  # cv2's fixed-point drawing: coordinates in 1/16 texel

    def px(P):
        P = np.atleast_2d(P)
        return np.round(np.column_stack([(P[:, 0] + extent) / res - 0.5, (extent - P[:, 1]) / res - 0.5]) * S).astype(np.int32)

    def line(mask, P, width_m):
        cv2.polylines(mask, [px(P)], False, 1, thickness=max(1, int(round(width_m / res))), lineType=cv2.LINE_8, shift=4)

    for poly, hw in lay.roads:
        line(walk, poly, 2 * (hw + SIDEWALK))
        line(road, poly, 2 * hw)
    if lay.junction is not None:
        jx, jy, jr = lay.junction
        c = tuple(int(v) for v in px([jx, jy])[0])
        cv2.circle(walk, c, int((JUNCTION_R + SIDEWALK + 1) / res * S), 1, -1, shift=4)
        cv2.circle(road, c, int((JUNCTION_R + 1) / res * S), 1, -1, shift=4)
    for P in lay.lots:
        cv2.fillPoly(road, [px(P)], 1, shift=4)
    for poly, hw in lay.roads:  # markings: dashed centre line and edge lines, beyond the junction box
        a, b = poly[0], poly[-1]
        L = np.linalg.norm(b - a)
        d = (b - a) / L
        p = perp_right(d)
        s0 = JUNCTION_R + 2.0 if lay.junction is not None and np.linalg.norm(a) < 1 else 0.0
        for k in np.arange(s0, L, 4.0):
            line(paint, np.array([a + k * d, a + min(k + 2.0, L) * d]), 0.2)
        for off in (-(hw - 0.3), hw - 0.3):
            line(paint, np.array([a + s0 * d + off * p, b + off * p]), 0.3)
    for x, y, h in lay.crossings:  # zebra: stripes along the road, spaced across it
        d, p = unit(h), perp_right(unit(h))
        for k in np.arange(-ARM_HALF + 0.5, ARM_HALF - 0.2, 0.8):
            q = np.array([x, y]) + k * p
            stripe = [q - 1.5 * d, q + 1.5 * d, q + 1.5 * d + 0.4 * p, q - 1.5 * d + 0.4 * p]
            cv2.fillPoly(paint, [px(np.array(stripe))], 1, shift=4)
    road_b, walk_b = road.astype(bool), walk.astype(bool) & ~road.astype(bool)
    white = paint.astype(bool) & road_b
    pave_v = 150 + 35 * fine[walk_b] + 20 * n1[walk_b]
    tiles = ((np.floor(X[walk_b] / 0.6) + np.floor(Y[walk_b] / 0.6)) % 2 == 0)
    img[walk_b] = np.stack([pave_v - 8 * tiles, pave_v - 10 * tiles, pave_v - 14 * tiles], -1)
    asph = 70 + 22 * n2[road_b] + 38 * fine[road_b]
    img[road_b] = np.stack([asph, asph, asph + 4], -1)
    paint_bays(img, white, lay.parking, X, Y, n2, fine, extent, res)
    return finish(img, white, road_b, fine)
