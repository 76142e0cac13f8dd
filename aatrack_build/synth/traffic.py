"""Traffic through the roundabout: routes along lanes, speeds with stops, parked distractors.

Right-hand traffic: cars circulate counter-clockwise. Every moving car enters
on one arm, yields (some stop), goes round and leaves on another arm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scene import LANE_OFFSET, RING_OUTER, Layout2D, perp_right, unit

# class name -> (length, width, height) in metres, and AU-AIR class id
TYPES = {
    "Car": ((4.4, 1.8, 1.45), 1),
    "Van": ((5.2, 2.0, 2.1), 3),
    "Truck": ((7.5, 2.4, 3.0), 2),
    "Bus": ((11.0, 2.5, 3.1), 6),
}
TYPE_P = {"Car": 0.78, "Van": 0.12, "Truck": 0.06, "Bus": 0.04}
COLOURS = np.array([
    [0.85, 0.85, 0.87], [0.12, 0.12, 0.13], [0.55, 0.56, 0.58], [0.70, 0.08, 0.08], [0.10, 0.22, 0.55],
    [0.92, 0.92, 0.90], [0.30, 0.32, 0.35], [0.60, 0.55, 0.45], [0.08, 0.35, 0.20], [0.85, 0.55, 0.10],
])


@dataclass
class Vehicle:
    oid: int
    cls: str
    dims: tuple[float, float, float]
    colour: np.ndarray
    moving: bool
    route: np.ndarray | None = None  # (K, 2) polyline, 0.25 m spacing
    spawn_t: float = 0.0
    cruise: float = 8.0
    stops: tuple[tuple[float, float], ...] = ()  # (arc length, seconds)
    pose: tuple[float, float, float] | None = None  # parked: x, y, yaw
    s_yield: float = 0.0  # arc length of the yield line


def _chaikin(p: np.ndarray, it: int = 4) -> np.ndarray:
    for _ in range(it):
        q = 0.75 * p[:-1] + 0.25 * p[1:]
        r = 0.25 * p[:-1] + 0.75 * p[1:]
        p = np.vstack([p[:1], np.column_stack([q, r]).reshape(-1, 2), p[-1:]])
    return p


def _resample(p: np.ndarray, step: float = 0.25) -> np.ndarray:
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.r_[0, np.cumsum(seg)]
    t = np.arange(0, s[-1], step)
    return np.column_stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])])


def route(lay: Layout2D, a_in: int, n_turn: int, length: float) -> tuple[np.ndarray, float]:
    """Polyline from the far end of arm a_in round n_turn arms CCW and out; returns it and the yield-line arc length."""
    arms = lay.arm_angles
    ain = arms[a_in]
    order = np.argsort((arms - ain) % (2 * np.pi))
    aout = arms[order[n_turn]]
    u_in, u_out = unit(ain), unit(aout)
    in_lane = -u_in  # heading towards the centre
    p_in = perp_right(in_lane) * LANE_OFFSET
    p_out = perp_right(u_out) * LANE_OFFSET
    r_lane = 14.8 if n_turn == 1 else 11.8
    pts = [length * u_in + p_in, (RING_OUTER + 1.0) * u_in + p_in]
    th0 = np.arctan2(*(((RING_OUTER - 1.0) * u_in + p_in)[::-1]))
    th1 = np.arctan2(*(((RING_OUTER - 1.0) * u_out + p_out)[::-1]))
    dth = (th1 - th0) % (2 * np.pi)
    for th in th0 + np.linspace(0.12, dth - 0.12, max(int(dth * r_lane / 1.5), 4)):
        pts.append(r_lane * unit(th))
    pts += [(RING_OUTER + 1.0) * u_out + p_out, length * u_out + p_out]
    poly = _resample(_chaikin(np.array(pts)))
    d = np.linalg.norm(poly - pts[1], axis=1)
    return poly, float(np.argmin(d) * 0.25)


def make_traffic(lay: Layout2D, rng: np.random.Generator, t0: float, t1: float, rate_per_s: float,
                 stop_fraction: float, n_parked: int, arm_length: float, stop_go_fraction: float = 0.15) -> list[Vehicle]:
    """Moving vehicles (Poisson arrivals, a route each, stops at the yield line and along the way) and parked ones.

    Roundabouts draw their routes here (entry arm, exits to turn); other families bring their lane routes."""
    vs: list[Vehicle] = []
    oid = 0
    names = list(TYPE_P)
    p = np.array([TYPE_P[n] for n in names])
    t = t0
    while True:
        t += rng.exponential(1.0 / rate_per_s)
        if t > t1:
            break
        cls = names[rng.choice(len(names), p=p)]
        dims, _ = TYPES[cls]
        if lay.routes:
            poly, s_yield = lay.routes[int(rng.integers(len(lay.routes)))]
        else:
            a_in = int(rng.integers(4))
            poly, s_yield = route(lay, a_in, int(rng.choice([1, 2, 3], p=[0.35, 0.4, 0.25])), arm_length)
        stops = []
        if s_yield > 0 and rng.random() < stop_fraction:
            stops.append((s_yield - dims[0] / 2 - 0.5, float(rng.uniform(1.5, 6.0))))
        if rng.random() < stop_go_fraction:  # a stop somewhere along the way (pedestrian crossing, traffic)
            stops.append((float(rng.uniform(15, len(poly) * 0.25 - 15)), float(rng.uniform(1.0, 4.0))))
        cruise = float(rng.uniform(6.5, 10.0) * (0.8 if cls in ("Truck", "Bus") else 1.0))
        col = COLOURS[rng.integers(len(COLOURS))] * rng.uniform(0.9, 1.05)
        veh = Vehicle(oid, cls, dims, np.clip(col, 0, 1), True, poly, t, cruise, tuple(sorted(stops)))
        veh.s_yield = s_yield
        vs.append(veh)
        oid += 1
    # parked cars in the bays and at the kerb: look-alikes of the moving ones; none in a bay a moving vehicle's
    # route crosses (a lot's driveway cutting a row's first bay): vehicles do not drive through one another. Such a
    # bay is drawn for and left empty, so the draws after it (the flight) are the same as with it filled
    lanes = np.vstack([v.route for v in vs]) if vs else np.zeros((0, 2))
    widest = max(d[1] for d, _ in TYPES.values()) / 2
    bays = list(lay.parking)
    rng.shuffle(bays)
    for x, y, yaw in bays[:n_parked]:
        col = COLOURS[rng.integers(len(COLOURS))] * rng.uniform(0.9, 1.05)
        yaw = yaw + (np.pi if rng.random() < 0.5 else 0.0) + rng.normal(0, 0.03)
        if clear_of((x, y, yaw), TYPES["Car"][0], lanes, widest):
            vs.append(Vehicle(oid, "Car", TYPES["Car"][0], np.clip(col, 0, 1), False, pose=(x, y, yaw)))
            oid += 1
    return vs


def clear_of(pose: tuple[float, float, float], dims, lanes: np.ndarray, half_width: float) -> bool:
    """Is a vehicle of ``dims`` standing at ``pose`` (x, y, yaw) clear of every point of ``lanes`` (the centre lines
    of routes, densely sampled) by ``half_width``, the half width of the widest vehicle driving them?"""
    if not len(lanes):
        return True
    x, y, yaw = pose
    c, s = np.cos(yaw), np.sin(yaw)
    d = lanes - (x, y)
    along, across = d @ (c, s), d @ (-s, c)
    inside = (np.abs(along) < dims[0] / 2 + half_width) & (np.abs(across) < dims[1] / 2 + half_width)
    return not inside.any()


def simulate(vs: list[Vehicle], times: np.ndarray, dt: float = 0.1,
             junction: tuple[float, float, float] | None = (0.0, 0.0, RING_OUTER)) -> dict[int, np.ndarray]:
    """Positions per moving vehicle: {oid: (len(times), 4) [x, y, yaw, speed]} (NaN when not on the road).

    Near the junction (x, y, radius; a roundabout's ring) vehicles slow down, and at the yield line they wait
    while the junction near their entry is occupied; without a junction only stops and car following apply."""
    mv = [v for v in vs if v.moving]
    n = len(mv)
    s = np.zeros(n)
    v = np.zeros(n)
    wait = np.zeros(n)
    next_stop = np.zeros(n, int)
    active = np.zeros(n, bool)
    done = np.zeros(n, bool)
    length = np.array([len(x.route) * 0.25 - 0.3 for x in mv])
    lens = np.array([x.dims[0] for x in mv])
    out = {x.oid: np.full((len(times), 4), np.nan) for x in mv}
    acc, dec = 2.0, 3.0
    jc, jr = (np.array(junction[:2]), junction[2]) if junction is not None else (None, 0.0)
    t = times[0] - 0.0
    steps_per_frame = max(1, int(round((times[1] - times[0]) / dt))) if len(times) > 1 else 1
    sim_t = min(x.spawn_t for x in mv) if mv else t
    fi = 0

    def xy_at(i, si):
        k = np.clip(si / 0.25, 0, len(mv[i].route) - 1.001)
        j = int(k)
        f = k - j
        r = mv[i].route
        p = r[j] * (1 - f) + r[j + 1] * f
        d = r[j + 1] - r[j]
        return p, np.arctan2(d[1], d[0])

    step = (times[1] - times[0]) / steps_per_frame if len(times) > 1 else dt
    while fi < len(times):
        # spawn
        pos = np.full((n, 2), 1e6)
        head = np.zeros(n)
        for i in np.flatnonzero(active):
            pos[i], head[i] = xy_at(i, s[i])
        for i, x in enumerate(mv):
            if not active[i] and not done[i] and x.spawn_t <= sim_t:
                if np.min(np.linalg.norm(pos - x.route[0], axis=1)) > 12.0:  # wait for room at the spawn point
                    active[i] = True
                    v[i] = x.cruise
                    pos[i], head[i] = xy_at(i, 0.0)
        idx = np.flatnonzero(active)
        target = np.array([x.cruise for x in mv])
        for i in idx:
            x = mv[i]
            # slower on the ring
            ahead_p, _ = xy_at(i, s[i] + 6)
            if junction is not None and np.linalg.norm(ahead_p - jc) < jr + 1:
                target[i] = min(target[i], 5.5)
            if next_stop[i] < len(x.stops):
                ss, dur = x.stops[next_stop[i]]
                gap = ss - s[i]
                if gap <= 0.3:
                    if wait[i] < dur:
                        target[i] = 0.0
                        wait[i] += step
                        v[i] = 0.0 if gap > -1.0 else v[i]
                    else:
                        next_stop[i] += 1
                        wait[i] = 0.0
                else:
                    target[i] = min(target[i], np.sqrt(2 * dec * 0.8 * max(gap - 0.3, 0)))
        # yield: wait before the yield line while the ring near the entry is occupied
        for i in idx if junction is not None else ():
            x = mv[i]
            gap = x.s_yield - lens[i] / 2 - s[i]
            if -0.5 < gap < 12:
                entry, _ = xy_at(i, x.s_yield + 3.0)
                others = np.delete(np.arange(n), i)
                near = np.linalg.norm(pos[others] - entry, axis=1) < 9.0 + lens[others] / 2
                if near.any() and np.min(np.linalg.norm(pos[others][near] - jc, axis=1)) < jr + 0.5:
                    target[i] = min(target[i], np.sqrt(2 * dec * 0.8 * max(gap - 0.3, 0)) if gap > 0.3 else 0.0)
        # car following: keep a gap to anything ahead in a narrow cone
        if len(idx) > 1:
            P = pos[idx]
            H = np.column_stack([np.cos(head[idx]), np.sin(head[idx])])
            D = P[None, :, :] - P[:, None, :]
            along = (D * H[:, None, :]).sum(-1)
            across = np.abs(D[..., 0] * H[:, None, 1] - D[..., 1] * H[:, None, 0])
            blocked = (along > 0) & (across < 2.2)
            gap = np.where(blocked, along - (lens[idx][:, None] + lens[idx][None, :]) / 2, np.inf)
            g = gap.min(1)
            lim = np.sqrt(2 * dec * 0.7 * np.maximum(g - 2.0, 0))
            target[idx] = np.minimum(target[idx], lim)
        dv = np.clip(target - v, -dec * step, acc * step)
        v[idx] = np.maximum(v[idx] + dv[idx], 0)
        s[idx] += v[idx] * step
        fin = active & (s >= length)
        active[fin] = False
        done[fin] = True
        sim_t += step
        if sim_t >= times[fi] - 1e-9:
            for i in np.flatnonzero(active):
                p, h = xy_at(i, s[i])
                out[mv[i].oid][fi] = (p[0], p[1], h, v[i])
            fi += 1
    return out
