"""Long-term evaluation: the paper's protocol (SPEC §6) and, as an option, VOT's long-term protocol."""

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


def vot_lt(objects: list[tuple], n_thresholds: int = 100) -> dict:
    """VOT long-term protocol: precision counts every reported frame (target absent included, IoU 0 there);
    thresholds are drawn from the pooled confidences of all objects; Pr/Re averaged over objects per τ."""
    pooled = np.concatenate([o[3] for o in objects])
    u = np.unique(pooled)
    taus = u[np.unique(np.linspace(0, len(u) - 1, min(n_thresholds, len(u))).round().astype(int))]
    P = np.zeros((len(objects), len(taus)))
    R = np.zeros_like(P)
    for i, (gt, present, pred, conf) in enumerate(objects):
        ov = np.where(present, iou(gt, pred), 0.0)
        for k, t in enumerate(taus):
            rep = conf >= t
            P[i, k] = ov[rep].mean() if rep.any() else np.nan
            R[i, k] = ov[rep & present].sum() / max(present.sum(), 1)
    Pr = np.nanmean(np.where(np.isnan(P), np.nan, P), axis=0) if len(objects) else np.zeros(len(taus))
    Pr = np.nan_to_num(Pr)
    Re = R.mean(0)
    F = np.where(Pr + Re > 0, 2 * Pr * Re / np.where(Pr + Re > 0, Pr + Re, 1), 0.0)
    k = int(np.argmax(F))
    return {"F": float(F[k]), "precision": float(Pr[k]), "recall": float(Re[k]), "threshold": float(taus[k]),
            "curve": {"tau": taus.tolist(), "precision": Pr.tolist(), "recall": Re.tolist(), "F": F.tolist()}}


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
