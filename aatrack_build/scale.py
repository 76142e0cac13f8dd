"""Metric scale from the vehicles in view: the class dimensions against cuboids fitted to the detection boxes.

Without a flight log nothing else in the input is metric, but a car is about 4.4 m long. For every vehicle box
(car, van, truck, bus) clear of the image border, a cuboid of its class's dimensions standing on the ground (the
plane, or the local ground on it; its outline: a body and a roof, see ``silhouette``) is fitted to the box in the
model's own units: its centre on the ray through the box centre at half the vehicle's height, its heading the one
(of ``yaw_steps`` over 180 degrees) whose projected box has the detection's aspect ratio, and its size the factor
that makes the projected box's area the detection's. The factor is refined a few times (the centre height depends
on it); each box gives one scale (metres per model unit), and the median of them is the sequence's, reported with
its spread.

A box cut short by an occluder gives too large a scale, a vehicle larger than its class's typical one too small;
the median over hundreds of boxes is robust to both as long as they are a minority.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aatrack_core.geometry import cuboid_corners, project
from aatrack_core.ground import FLAT, Ground
from aatrack_core.vehicles import CLASS_DIMS, CATEGORIES

VEHICLES = tuple(CATEGORIES.index(c) for c in ("Car", "Van", "Truck", "Bus"))
"""Classes whose size is typical enough to measure with: people, bikes and trailers vary too much."""
CLEARANCE_M = 0.25
"""A road vehicle's body starts about this high (ground clearance and the wheels' lower halves, which a box drawn
around a vehicle seen from above barely reaches)."""
ROOF = {CATEGORIES.index("Car"): (0.5, 0.85), CATEGORIES.index("Van"): (0.75, 0.9)}
"""Length and width of the roof as fractions of the vehicle's (a car's greenhouse is about half its length and
narrower than its shoulders; a van's roof covers most of it); trucks and buses are boxes to the roof. A cuboid to
the roof would reach past the vehicle's silhouette in an oblique view."""
SHOULDER = 0.6
"""Where the roof's taper starts, as a fraction of the height (a car's belt line)."""


@dataclass(frozen=True)
class Options:
    border_px: float = 3.0
    """Boxes this close to the image border are cut by it, not the vehicle's size, and are left out."""
    min_box_px: float = 12.0
    """Boxes with a side under this many pixels are left out: a pixel of jitter is a tenth of their size."""
    yaw_steps: int = 12
    """Headings tried per box (15 degrees apart): the projected box's area changes by under 4 % within a step."""
    rounds: int = 3
    """Refinements of each box's size factor (the cuboid's centre height depends on it)."""


def fit_boxes(cams: list, det: dict, W: int, H: int, k0: float, opt: Options = Options(),
              ground: Ground = FLAT) -> np.ndarray:
    """Per usable detection box the scale (metres per model unit) of the cuboid fitted to it; ``cams[f]`` is
    ``(K, R, t)`` in a frame whose z = 0 is the ground plane (model units), or None; ``k0`` a first guess of the
    model units per metre; ``ground`` the local ground on that plane (model units), on which the vehicles stand."""
    f_all = np.asarray(det["frame"], int)
    cls = np.asarray(det["class_id"], int)
    x, y, w, h = (np.asarray(det[k], float) for k in ("x", "y", "w", "h"))
    use = np.isin(cls, VEHICLES) & (x > opt.border_px) & (y > opt.border_px) & (x + w < W - opt.border_px) \
        & (y + h < H - opt.border_px) & (np.minimum(w, h) >= opt.min_box_px)
    use &= np.array([cams[f] is not None for f in f_all], bool) if len(f_all) else use
    out = []
    yaws = np.arange(opt.yaw_steps) * np.pi / opt.yaw_steps
    for f in np.unique(f_all[use]):
        K, R, t = cams[f]
        ix = np.flatnonzero(use & (f_all == f))
        dims = np.array([CLASS_DIMS[c] for c in cls[ix]])
        k = np.full(len(ix), k0)
        uv = np.column_stack([x[ix] + w[ix] / 2, y[ix] + h[ix] / 2])
        for _ in range(opt.rounds):
            for j in range(len(ix)):
                X, _ = ground.intersect(K, R, t, uv[j:j + 1], k[j] * dims[j, 2] / 2)
                if not np.isfinite(X).all():
                    k[j] = np.nan
                    continue
                P = np.concatenate([silhouette(X[0, :2], a, k[j] * dims[j], int(cls[ix[j]]), k[j]) for a in yaws])
                if not ground.flat:
                    P[:, 2] += ground.height(X[:, :2])[0]
                p, z = project(K, R, t, P)
                if (z <= 0).any():
                    k[j] = np.nan
                    continue
                p = p.reshape(len(yaws), -1, 2)
                ext = p.max(1) - p.min(1)
                err = np.abs(np.log(ext[:, 0] / ext[:, 1]) - np.log(w[ix[j]] / h[ix[j]]))
                b = int(np.argmin(err))
                k[j] *= np.sqrt(w[ix[j]] * h[ix[j]] / (ext[b, 0] * ext[b, 1]))
        out.append(1.0 / k[np.isfinite(k) & (k > 0)])
    return np.concatenate(out) if out else np.zeros(0)


def silhouette(xy, yaw: float, dims, cls: int, k: float) -> np.ndarray:
    """Corner points (16, 3) of a vehicle's outline: the body from ``CLEARANCE_M`` to the shoulder at full length
    and width, the roof (``ROOF``) at full height; ``k`` model units per metre."""
    L, W, H = dims
    fl, fw = ROOF.get(cls, (1.0, 1.0))
    z0, z1 = min(CLEARANCE_M * k, 0.5 * H), SHOULDER * H if cls in ROOF else H
    body = cuboid_corners(xy, yaw, (L, W, z1 - z0))
    body[:, 2] += z0
    roof = cuboid_corners(xy, yaw, (fl * L, fw * W, H))
    return np.vstack([body, roof[roof[:, 2] > 0]]) if cls in ROOF else body


def summary(scales: np.ndarray) -> dict:
    """The median scale and its spread: the quartiles' half distance as a percentage of the median, and the 95 %
    interval of the median by bootstrap-free order statistics (binomial ranks)."""
    n = len(scales)
    if n == 0:
        return {"scale": float("nan"), "boxes": 0, "iqr_pct": float("nan"), "median_ci95": [float("nan")] * 2}
    s = np.sort(scales)
    med = float(np.median(s))
    q1, q3 = np.percentile(s, [25, 75])
    half = 1.96 * np.sqrt(n) / 2
    lo, hi = int(max(np.floor(n / 2 - half), 0)), int(min(np.ceil(n / 2 + half), n - 1))
    return {"scale": med, "boxes": int(n), "iqr_pct": float(100 * (q3 - q1) / 2 / med),
            "median_ci95": [float(s[lo]), float(s[hi])]}
