"""Long-term evaluation: the paper's protocol (SPEC §6) and, beside it, VOT's long-term protocol as vot-toolkit
0.9.0 defines it."""

from __future__ import annotations

import numpy as np


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of boxes (N, 4) x, y, w, h; NaN rows count as empty (IoU 0)."""
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    x0 = np.maximum(a[:, 0], b[:, 0])
    y0 = np.maximum(a[:, 1], b[:, 1])
    x1 = np.minimum(a[:, 0] + a[:, 2], b[:, 0] + b[:, 2])
    y1 = np.minimum(a[:, 1] + a[:, 3], b[:, 1] + b[:, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    union = a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - inter
    out = np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)
    return np.nan_to_num(out, nan=0.0)


def clip_box(box, size) -> np.ndarray:
    """The part of an (x, y, w, h) box inside a W x H image (zero width or height when it lies outside).

    Every tracker's box is clipped before it is scored, as the ground truth's boxes are: a filter's box carried
    past the image border (the 3d filter's cuboid box of a car leaving the frame) otherwise lost overlap on the
    part nobody can see. One run, deep seq0 / seq1: original 0.408 / 0.468 -> 0.413 / 0.479, 3d 0.485 / 0.552 ->
    0.496 / 0.570."""
    x0, y0 = np.clip(box[0], 0, size[0]), np.clip(box[1], 0, size[1])
    x1, y1 = np.clip(box[0] + box[2], 0, size[0]), np.clip(box[1] + box[3], 0, size[1])
    return np.array([x0, y0, x1 - x0, y1 - y0], float)


def curves(gt: np.ndarray, gt_present: np.ndarray, pred: np.ndarray, conf: np.ndarray, taus: np.ndarray):
    """Paper protocol for one object: Pr(τ), Re(τ), F(τ).

    Pr(τ): mean IoU over frames where both A_t (conf >= τ) and G_t are non-empty;
    Re(τ): mean IoU over frames where G_t is non-empty (A_t empty counts 0).
    """
    ov = iou(gt, pred)
    Pr, Re = np.zeros(len(taus)), np.zeros(len(taus))
    ng = gt_present.sum()
    for k, t in enumerate(taus):
        rep = conf >= t
        both = rep & gt_present
        Pr[k] = ov[both].mean() if both.any() else 0.0
        Re[k] = (ov * both).sum() / ng if ng else 0.0
    F = np.where(Pr + Re > 0, 2 * Pr * Re / np.where(Pr + Re > 0, Pr + Re, 1), 0.0)
    return Pr, Re, F


def f_max(gt, gt_present, pred, conf) -> float:
    taus = np.unique(np.r_[conf, -np.inf])
    return float(curves(gt, gt_present, pred, conf, taus)[2].max())


def vot_overlap(a, b, size) -> float:
    """VOT's overlap of two boxes (x, y, w, h; NaN for no box): both rounded (float32, half to even), rasterised to pixels
    inside the W x H image, intersection over union of the pixel sets. Two empty regions overlap by 1; so, as in
    vot-toolkit 0.9.0's ``calculate_overlap``, do two whose pixel extents are degenerate (a single row or column)."""
    # the toolkit stores a rectangle in float32 and rounds that
    ra = None if not np.all(np.isfinite(a)) else np.round(np.asarray(a, np.float32)).astype(float)
    rb = None if not np.all(np.isfinite(b)) else np.round(np.asarray(b, np.float32)).astype(float)
    if ra is None and rb is None:
        return 1.0

    def extent(r):  # left, top, right, bottom (inclusive); an empty region's is the origin
        return (0.0, 0.0, 0.0, 0.0) if r is None else (r[0], r[1], r[0] + r[2] - 1, r[1] + r[3] - 1)

    ea, eb = extent(ra), extent(rb)
    u = (min(ea[0], eb[0]), min(ea[1], eb[1]), max(ea[2], eb[2]), max(ea[3], eb[3]))
    if u[0] >= u[2] or u[1] >= u[3]:
        return 1.0
    bd = (max(0.0, u[0]), max(0.0, u[1]), min(size[0] - 1.0, u[2]), min(size[1] - 1.0, u[3]))
    if bd[0] >= bd[2] or bd[1] >= bd[3]:
        return 0.0
    w, h = bd[2] - bd[0] + 1, bd[3] - bd[1] + 1

    def raster(r):  # column and row intervals [lo, hi) of the region's pixels in the raster
        if r is None or r[0] > bd[2] or r[0] + r[2] - 1 < bd[0] or r[1] > bd[3] or r[1] + r[3] - 1 < bd[1]:
            return (0.0, 0.0), (0.0, 0.0)
        c0, r0 = max(0.0, r[0] - bd[0]), max(0.0, r[1] - bd[1])
        c1, r1 = min(bd[2], r[0] + r[2] - 1 - bd[0]), min(bd[3], r[1] + r[3] - 1 - bd[1])
        return (c0, max(c0, min(c1 + 1, w))), (r0, max(r0, min(r1 + 1, h)))

    (ac, ar), (bc, br) = raster(ra), raster(rb)

    def n(i):
        return max(0.0, i[1] - i[0])

    def cap(i, j):
        return (max(i[0], j[0]), min(i[1], j[1]))

    inter = n(cap(ac, bc)) * n(cap(ar, br))
    union = n(ac) * n(ar) + n(bc) * n(br) - inter
    return float(inter / union) if union > 0 else 0.0


def vot_thresholds(scores, resolution: int = 100) -> np.ndarray:
    """VOT's confidence thresholds: the pooled scores (NaN dropped) sorted high to low, ``resolution - 2`` of them
    at even ranks when there are more, all of them otherwise, between +inf and -inf."""
    s = np.sort(np.asarray([x for x in scores if not np.isnan(x)], float))[::-1]
    if len(s) > resolution - 2:
        delta = len(s) // (resolution - 2)
        s = s[np.round(np.linspace(delta, len(s) - delta, resolution - 2)).astype(int)]
    return np.r_[np.inf, s, -np.inf]


def vot_tpr(gt, pred, conf, thresholds, size) -> tuple[np.ndarray, np.ndarray]:
    """Precision and recall of one run per threshold: the mean overlap of the frames reported with a confidence
    at least the threshold (1 where none is), and their summed overlap over the frames with a target. ``gt`` has
    NaN rows where the target is absent, ``pred`` where the tracker reports no box."""
    ov = np.array([vot_overlap(g, p, size) for g, p in zip(gt, pred)])
    conf = np.asarray(conf, float)
    n_visible = int(np.all(np.isfinite(gt), axis=1).sum())
    P, R = np.zeros(len(thresholds)), np.zeros(len(thresholds))
    for i, t in enumerate(thresholds):
        sub = conf >= t
        if not sub.any():
            P[i], R[i] = 1.0, 0.0
        else:
            P[i] = ov[sub].mean()
            with np.errstate(divide="ignore", invalid="ignore"):
                R[i] = np.float64(ov[sub].sum()) / n_visible
    return P, R


def vot_lt(objects: list[dict], resolution: int = 100) -> dict:
    """VOT's long-term precision, recall and F (vot-toolkit 0.9.0's ``PrecisionRecall`` analysis; a test checks
    this against the toolkit's own functions). Each object is one VOT sequence: {"gt": (N, 4) boxes, NaN where
    the target is absent (G_t empty), "size": (W, H), "runs": [(pred (N, 4), conf (N,)), ...]}. Thresholds come
    from every run's confidences; precision and recall are averaged over an object's runs, then over objects;
    F is their harmonic mean, taken at its first maximum."""
    taus = vot_thresholds(np.concatenate([np.asarray(c, float) for o in objects for _, c in o["runs"]]), resolution)
    P, R = np.zeros(len(taus)), np.zeros(len(taus))
    for o in objects:
        p = r = 0.0
        for pred, conf in o["runs"]:
            pp, rr = vot_tpr(np.asarray(o["gt"], float), np.asarray(pred, float), conf, taus, o["size"])
            p, r = p + pp, r + rr
        P, R = P + p / len(o["runs"]), R + r / len(o["runs"])
    P, R = P / len(objects), R / len(objects)
    with np.errstate(divide="ignore", invalid="ignore"):
        F = 2 * P * R / (P + R)
    k = int(np.nanargmax(F)) if np.isfinite(F).any() else 0
    return {"F": float(F[k]), "precision": float(P[k]), "recall": float(R[k]), "threshold": float(taus[k]),
            "curve": {"tau": taus.tolist(), "precision": P.tolist(), "recall": R.tolist(),
                      "F": np.nan_to_num(F).tolist()}}


def start_index(obj: dict, size: tuple[int, int], margin: float = 2.0) -> int:
    """Where a tracker starts on an object: its first frame with the whole object in view — not occluded and its box
    clear of the image border. A track built from detections often begins as a car comes out from behind a tree
    or enters through the border; a template learned there is mostly tree or road and the tracker follows that."""
    W, H = size
    b = obj["boxes"]
    clear = ~obj["occluded"] & (b[:, 0] > margin) & (b[:, 1] > margin) & (b[:, 0] + b[:, 2] < W - margin) \
        & (b[:, 1] + b[:, 3] < H - margin)
    for ok in (clear, ~obj["occluded"]):
        idx = np.flatnonzero(ok[:-1])  # at least one frame left to track
        if len(idx):
            return int(idx[0])
    return 0
