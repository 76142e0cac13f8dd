"""The three tracker variants over any appearance model: original, 2D particle filter, 3D particle filter.

Particle operations are vectorised over particles. Every parameter lives in a typed preset.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import Enum

import numpy as np

from aatrack_core.geometry import project
from aatrack_core.vehicles import CLASS_DIMS

from .appearance import ScoreMap


@dataclass(frozen=True)
class PF2DParams:
    particles: int = 400
    pos_noise_frac: float = 0.15
    """Position noise per frame as a fraction of the target size (seq1, 12 objects, dcf: 0.08 gave f_max 0.26,
    0.15 gave 0.35: at 5 fps with a moving camera the image motion changes a lot between frames)."""
    vel_noise_frac: float = 0.1
    redistribute: float = 0.1
    """Fraction of particles redistributed uniformly over the search area when visible."""
    neff_frac: float = 0.5
    """Resample when N_eff falls below this fraction of the particles."""
    flat_peak: float = 0.25
    """The score map is flat (target not found) when its peak is below this fraction of the appearance model's
    typical peak (its ``typical_peak``: score maps are calibrated differently per model)."""
    cluster_radius_frac: float = 0.6
    """Particles within this fraction of the target size of a cluster seed belong to it."""
    likelihood_sigma_frac: float = 0.1
    """Particles are weighted by the score map blurred by this fraction of the target size."""
    likelihood_power: float = 8.0
    """Weight = blurred score ** power (sharpens the choice between modes)."""
    confidence_radius_frac: float = 0.25
    """Confidence = highest raw score within this fraction of the target size of the estimate."""
    init_velocity: bool = True
    """Start from the second frame's estimate with its velocity, as the 3d filter does (False: at rest on the
    first box, where the particles lagged a car moving 10 px a frame until a distractor won). One run, deep seq1:
    0.460 -> 0.477; with it and the cluster nearest the prediction, dcf 2d (two runs) 0.368 / 0.446 -> 0.415 / 0.468."""


@dataclass(frozen=True)
class PF3DParams:
    particles: int = 500
    pos_noise_m: float = 0.4
    """Gaussian noise on the two ground axes per frame (metres). With the occlusion handling below (two runs,
    seq0 / seq1): 0.6 / 0.3 (this and the velocity noise) gave dcf 0.441 / 0.529 and (one run) deep 0.464 / 0.499;
    0.4 / 0.2 gave dcf 0.457 / 0.520, deep 0.486 / 0.527; 0.3 / 0.15 deep seq1 0.520."""
    vel_noise_m: float = 0.2
    """Gaussian noise on the ground velocity per frame (metres per frame)."""
    init_vel_spread_m: float = 0.3
    """Gaussian spread of the particles' first velocities around the one measured from the first two frames
    (metres per frame): that measurement is one score map's localisation error over one frame, and with every
    particle on it the filter lagged cars pulling away or driving fast from the start until the appearance model
    learnt the road behind them (seq1 object 14, deep: the first velocity 0.4 m a frame against 1.1, three runs
    of five lost it at once). One run, seq0 / seq1: deep 0.486 / 0.517 -> 0.485 / 0.552 (0.6: 0.491 / 0.546,
    1.0: 0.481 / 0.548), dcf 0.461 / 0.531 -> 0.480 / 0.542 (0.6: 0.477 / 0.540)."""
    redistribute: float = 0.1
    neff_frac: float = 0.5
    occlusion_margin_m: float = 2.0
    """A particle is occluded when the depth map is this much nearer than the particle."""
    occluded_fraction: float | None = None
    """The paper's depth test (SPEC §5, its 50 % rule): with a value, the object is hidden when at least this
    fraction of its cluster's particles are occluded, and leaves the hidden state only below it. Off (None) by
    default: on the first sweep, scored against the truth (``python -m bench.ablate_3d particle``, two runs, paired
    seeds), switching it off at 0.5 gained +0.003 / -0.001 (dcf / deep) on the tune half and +0.007 / +0.009 on the
    held-out half (pooled over the whole sweep, ``aatrack track sweep --runs 2 --variant 3d``: 0.532 / 0.584 with
    it, 0.537 / 0.588 without; on the second sweep, not used for the choice, 0.619 / 0.642 and 0.613 / 0.642: a
    rule that is worth nothing either way; after the depth maps' edge refinement, switched on: +0.001 / +0.000
    tune, +0.008 / -0.016 held-out). The flat-score rule and the search windows carry the occlusions.
    ``--set occluded_fraction=0.5`` runs the method as the paper describes it."""
    flat_peak: float = 0.25
    """Flat-score rule: a peak below this fraction of the appearance model's typical peak means no target in view.
    Measured (one run, seq0 / seq1): as an absolute 0.3 it declared the deep model's target hidden in 49 % of the
    frames (its median peak is 0.33) and 3d scored 0.366 / 0.414; relative 0.25 / 0.5 (this and reappear_score):
    deep 0.450 / 0.495, dcf 0.383 / 0.475 -> 0.404 / 0.476."""
    flat_spread: float = 0.25
    """Flat-score rule: more than this fraction of the map above half its peak means a widely spread score."""
    reappear_score: float = 0.5
    """Score needed near the expected position to accept the object as visible again (fraction of the model's
    typical peak)."""
    cluster_radius_frac: float = 0.6
    likelihood_sigma_frac: float = 0.1
    likelihood_power: float = 8.0
    confidence_radius_frac: float = 0.25
    box_from_cuboid: bool = True
    """Report the box of the object's cuboid (its class's size) at the estimate, turned to its heading on the
    ground, instead of a box of the first frame's shape: cars turn at the ring and their boxes change shape. The
    cuboid's box is scaled by how the first frame's box compared with it (within 0.6-1.6); unscaled, one run: deep
    0.487 / 0.514 -> 0.487 / 0.513, dcf 0.466 / 0.534 -> 0.470 / 0.527."""
    box_model_share: float = 0.25
    """The reported box's size is this share of the appearance model's size (its scale estimate carried at the
    estimate's depth; with ``model_scales`` at the unit scale, the first box's size carried so) and the rest the
    cuboid's box: the class's cuboid is a fixed guess at the car's shape, its
    heading lags a turn, and the model's scale is a noisy measurement of the car itself. It changes the reported
    box only (nothing the filter or the model use), so it was measured on the same five runs' frames, seq0 / seq1:
    cuboid alone deep 0.497 / 0.557, dcf 0.486 / 0.556; 0.25 deep 0.501 / 0.561, dcf 0.487 / 0.558; 0.5 deep
    0.500 / 0.558, dcf 0.484 / 0.554; the model's size alone deep 0.476 / 0.538, dcf 0.461 / 0.535."""
    heading_min_speed_m: float = 0.2
    """The heading follows the object's motion when its speed exceeds this (metres per frame); held otherwise."""
    heading_frames: int = 5
    """With n > 0 the heading is instead the direction of the estimate's displacement over the last n clear frames
    (when it exceeds heading_min_speed_m a frame): the particles' mean velocity swung with the noise when a car
    slowed down, and the cuboid's box turned across it (seq0 object 45, IoU 0.85 -> 0.58 while the car waited).
    One run (with the structure mask), seq0 / seq1: dcf 0.453 / 0.530 -> 0.466 / 0.534, deep 0.472 / 0.516 ->
    0.487 / 0.514 (0: the mean velocity with heading_min_speed_m 0.4 gave dcf 0.462 / 0.536, deep 0.480 / 0.520)."""
    freeze_fraction: float = 0.1
    """No appearance update while this fraction of the estimated box lies behind structure (the model would learn
    the occluder); the frame's confidence is halved, as for a hidden object. The estimate still follows the score
    map there: coasting on the prediction instead (first sweep against the truth, paired, 2 runs, dcf / deep) lost
    -0.006 / -0.015 on the tune half and -0.047 / -0.085 on the held-out half."""
    redetect_windows: int = 8
    """While occluded, also search this many windows over the particle cloud (the prediction's own window aside):
    occlusions last 10-25 frames and cars turn at the ring, so the object reappears several of its sizes from
    the constant-velocity prediction (measured on the tracks' ground paths: median error at reappearance 3.4 /
    2.9 object sizes on seq0 / seq1; a constant turn rate 4.1 / 1.8). With four windows (one run, dcf):
    0.406 / 0.497 -> 0.422 / 0.511; four -> eight (five runs): 0.452 / 0.513 -> 0.452 / 0.517, twelve 0.452 /
    0.514."""
    model_scales: tuple[float, ...] | None = (1.0,)
    """Relative scales the appearance model searches at the prediction (None: its own scale search, three scales
    for both models). The size at the prediction comes from the depth (the first box's size carried to the
    prediction's distance), so a scale search only refines the size slowly (``_output``) and costs two of the
    three feature extractions of every score map. Measured side by side on the same build (``aatrack track all
    --variant 3d --runs 5``, f_final seq0 / seq1; the model's scales given back with ``--set
    'model_scales=[0.96, 1.0, 1.04]' --set 'redetect_scales=[0.96, 1.0, 1.04]'``): the model's scales everywhere
    dcf 0.496 / 0.518, deep 0.540 / 0.500 in 529 s; the unit scale in the windows only dcf 0.496 / 0.516, deep
    0.541 / 0.500; the unit scale here and in the windows dcf 0.496 / 0.513, deep 0.537 / 0.512 in 267 s. On the
    fourth sweep (5300-5303, untouched by any choice; ``aatrack track sweep --variant 3d --runs 2``), pooled: the
    model's scales dcf 0.666, deep 0.670 in 109 s; the unit scale dcf 0.667, deep 0.674 in 62 s."""
    redetect_scales: tuple[float, ...] | None = (1.0,)
    """Relative scales the search windows score at (None: the appearance model's own). A window looks for the
    object where it may have gone, its size there from the depth; eight windows of three scales each were 24
    feature extractions a hidden frame."""
    redetect_radius_frac: float = 1.2
    """Particles within this fraction of the target size of a window's centre are covered by that window."""
    redetect_score: float = 0.8
    """Score (fraction of the model's typical peak) a window away from the prediction needs to accept the object.
    With the structure mask (trees no longer match), one run against 0.6: dcf 0.466 / 0.534 -> 0.475 / 0.528, deep
    0.487 / 0.514 -> 0.486 / 0.524 (1.0: 0.484 / 0.526). Before the mask:
    Five runs: 0.5 with eight windows gave dcf 0.453 / 0.519 (0.452 / 0.517 at 0.6) but deep 0.466 / 0.501
    against 0.477 / 0.508 at 0.6 with four windows (the deep model's maps are flatter, so a lower bar accepts other
    cars); two runs, four windows: 0.8 gave dcf 0.436 / 0.505 against 0.441 / 0.512. As a fraction of the object's
    own score (median over its last ten clear frames) instead, one run: deep 0.487 / 0.514 -> 0.482 / 0.508, dcf
    0.466 / 0.534 -> 0.469 / 0.534 (left out)."""
    occluded_speed_factor: float = 1.5
    """While occluded, a particle's speed is held within this factor of the clear-frames speed (0: unbounded).
    Unmeasured for 20 frames, the velocity noise spread the cloud over thousands of pixels (seq0 object 7) and the
    search windows found nothing. Two runs, dcf: 0.441 / 0.512 -> 0.441 / 0.529; 1.2: 0.443 / 0.526."""
    velocity_memory: float = 0.7
    """Velocity kept for occlusions: running mean (this weight on the old value) over clear frames."""
    mask_structure: bool = True
    """The appearance model neither learns nor matches pixels where the depth map has structure in front of the
    object (occlusion_margin_m nearer than it): a tree over the first box was learnt as the target and held the
    filter (seq1 object 19, deep model: on the tree from the first step). One run, seq0 / seq1: dcf 0.429 / 0.514
    -> 0.453 / 0.530, deep 0.467 / 0.503 -> 0.472 / 0.516."""


def wmean(a: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted mean over the first axis (``np.average`` with weights, without its checks: called ten times a
    step, those took a tenth of the 3d filter's time)."""
    return np.dot(w, a) / w.sum()


def stratified_resample(w: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    n = len(w)
    u = (np.arange(n) + rng.random(n)) / n
    c = np.cumsum(w)
    c[-1] = 1.0
    return np.searchsorted(c, u)


def clusters(uv: np.ndarray, w: np.ndarray, radius: float, max_clusters: int = 6) -> list[np.ndarray]:
    """Greedy weighted clustering in image space: seeds by weight, members within radius."""
    left = np.isfinite(uv).all(axis=1)  # a particle that projects nowhere belongs to no cluster
    if not left.any():
        return [np.arange(len(uv))]
    out = []
    order = np.argsort(-w)
    for _ in range(max_clusters):
        cand = order[left[order]]
        if len(cand) == 0:
            break
        seed = uv[cand[0]]
        m = left & (np.linalg.norm(uv - seed, axis=1) <= radius)
        out.append(np.flatnonzero(m))
        left &= ~m
    if left.any():
        out.append(np.flatnonzero(left))
    return out


def cluster_summary(uv: np.ndarray, w: np.ndarray, cl: list[np.ndarray]) -> list[tuple[np.ndarray, float]]:
    """(weighted centre in pixels, total weight) of each cluster, for pictures and videos."""
    return [(wmean(uv[c], w[c] + 1e-12), float(w[c].sum())) for c in cl if len(c)]


def closest_cluster(X: np.ndarray, w: np.ndarray, cl: list[np.ndarray], target: np.ndarray) -> np.ndarray:
    """The cluster (of positions X) whose weighted centre is closest to target. Only clusters holding at least a
    fraction (0.1, 0.3, 0.6) of the heaviest one's weight as candidates: deep 3d one run 0.467 / 0.503 -> 0.469 /
    0.504 at all three (left out)."""
    return min(cl, key=lambda c: np.linalg.norm(wmean(X[c], w[c]) - target))


def typical_peak(model) -> float:
    """The score-map peak an appearance model typically shows on its target (1 when it does not say)."""
    return float(getattr(getattr(model, "p", None), "typical_peak", 1.0))


def likelihood(sm: ScoreMap, uv: np.ndarray, size: float, p) -> np.ndarray:
    """Particle weights at pixels uv: the score map blurred by p.likelihood_sigma_frac of the target size (a
    usable slope), raised to p.likelihood_power. Taking the map's median off first (for the deep model's flatter
    maps) was measured and dropped: two runs, deep 2d 0.456 / 0.472 -> 0.446 / 0.487, deep 3d seq1 0.512 -> 0.504."""
    return np.clip(sm.smoothed(p.likelihood_sigma_frac * size).at(uv), 0, None) ** p.likelihood_power + 1e-9


def flat(sm: ScoreMap, peak: float, spread: float) -> bool:
    s = sm.scores
    pk = float(s.max())
    return pk < peak or float((s > 0.5 * pk).mean()) > spread


class Original:
    """The appearance model alone: position = maximum of its score map."""

    deterministic = True
    """Draws nothing: every run of it on an object gives the same result, so the protocol's runs need one."""

    def __init__(self, model, seq, rng, params=None):
        self.m, self.seq = model, seq

    def init(self, f, box):
        self.m.init(self.seq.image(f), box)

    def step(self, f):
        img = self.seq.image(f)
        sm = self.m.score(img)
        b = sm.box
        self.m.update(img, b[:2] + b[2:] / 2, b[2:], sm.confidence, search=sm)
        return b, sm.confidence, {"score": sm}


class PF2D:
    """Particle filter in image space over the score map (multi-modal: clusters, closest to the prediction)."""

    deterministic = False

    def __init__(self, model, seq, rng, params: PF2DParams = PF2DParams()):
        self.m, self.seq, self.rng, self.p = model, seq, rng, params

    def init(self, f, box):
        self.m.init(self.seq.image(f), box)
        c = np.array([box[0] + box[2] / 2, box[1] + box[3] / 2])
        self.size = np.array(box[2:], float)
        self.X = np.column_stack([np.tile(c, (self.p.particles, 1)), np.zeros((self.p.particles, 2))])
        self.est = c
        self.w = np.full(self.p.particles, 1.0 / self.p.particles)
        self.started = False

    def step(self, f):
        p, rng = self.p, self.rng
        img = self.seq.image(f)
        sz = float(np.sqrt(self.size.prod()))
        n = len(self.X)
        if not self.started and p.init_velocity:
            # second frame, as the 3d filter: particles spread over the search area, weighted, resampled -> the
            # estimate and the velocity from the first box to it
            self.started = True
            sm = self.m.score(img, self.est, self.size)
            half = sm.scores.shape[0] / 2 * sm.cell_px
            U = sm.centre + rng.uniform(-half, half, (n, 2))
            w = likelihood(sm, U, sz, p)
            j = stratified_resample(w / w.sum(), rng)
            c = U[j].mean(0)
            self.X = np.column_stack([U[j], np.tile(c - self.est, (n, 1))])
            self.est = c
            self.size = sm.box[2:]
            conf = sm.local_max(c, p.confidence_radius_frac * sz)
            self.m.update(img, c, self.size, conf, search=sm)
            return np.r_[c - self.size / 2, self.size], conf, {"score": sm, "particles": self.X[:, :2],
                                                               "clusters": [], "occluded": False}
        self.X[:, :2] += self.X[:, 2:] + rng.normal(0, p.pos_noise_frac * sz, (n, 2))
        self.X[:, 2:] += rng.normal(0, p.vel_noise_frac * sz, (n, 2))
        pred = wmean(self.X[:, :2], self.w)
        sm = self.m.score(img, pred, self.size)
        if flat(sm, p.flat_peak * typical_peak(self.m), 1.0):  # target not visible: keep predicting
            self.est = pred
            box = np.r_[pred - self.size / 2, self.size]
            return box, sm.confidence * 0.5, {"score": sm, "particles": self.X[:, :2], "occluded": True}
        k = int(p.redistribute * n)
        idx = rng.choice(n, k, replace=False)
        half = sm.scores.shape[0] / 2 * sm.cell_px
        self.X[idx, :2] = sm.centre + rng.uniform(-half, half, (k, 2))
        self.X[idx, 2:] = 0
        like = likelihood(sm, self.X[:, :2], sz, p)
        self.w = self.w * like
        self.w /= self.w.sum()
        if 1.0 / np.sum(self.w ** 2) < p.neff_frac * n:
            j = stratified_resample(self.w, rng)
            self.X = self.X[j]
            self.w = np.full(n, 1.0 / n)
        cl = clusters(self.X[:, :2], self.w, p.cluster_radius_frac * sz)
        best = closest_cluster(self.X[:, :2], self.w, cl, pred)
        self.est = wmean(self.X[best, :2], self.w[best])
        self.size = sm.box[2:]
        conf = sm.local_max(self.est, p.confidence_radius_frac * sz)
        self.m.update(img, self.est, self.size, conf, search=sm)
        return np.r_[self.est - self.size / 2, self.size], conf, {"score": sm, "particles": self.X[:, :2],
                                                                  "clusters": cluster_summary(self.X[:, :2], self.w, cl),
                                                                  "occluded": False}


class Vis(Enum):
    """The 3d filter's one label per frame: how much of the target the frame shows."""

    VISIBLE = "visible"
    """Measured and learnt."""
    PARTLY_HIDDEN = "partly hidden"
    """Measured, not learnt: part of the box lies behind structure (the model would learn the occluder)."""
    HIDDEN = "hidden"
    """Not measured: the particles coast on the prediction."""
    REACQUIRED = "reacquired"
    """Hidden by the rules at the prediction, found again by a search window over the particle cloud."""


@dataclass
class Evidence:
    """One frame's measurements at the prediction; no decisions in it."""

    sm: ScoreMap
    """The appearance model's score map around the prediction."""
    pred: np.ndarray
    """The prediction on the ground (2,)."""
    puv: np.ndarray
    """Its pixel (1, 2) and depth (1,)."""
    pz: np.ndarray
    size: np.ndarray
    """The target's size in pixels at the prediction's depth."""
    uv: np.ndarray
    """The particles' pixels (n, 2)."""
    occluded_particles: np.ndarray
    """Per particle: the depth map is occlusion_margin_m nearer than the particle."""
    clusters: list
    """The particles' clusters in the image."""
    hidden_particles: float
    """Weighted share of occluded particles in the cluster nearest the last estimate."""
    hidden_box: float
    """Share of the box at the prediction behind structure."""
    flat: bool
    """The score map shows no clear target (low or widely spread peak)."""
    score_at_prediction: float
    """The score at the prediction's pixel."""

    @property
    def sz(self) -> float:
        return float(np.sqrt(self.size.prod()))


def classify_visibility(ev: Evidence, was_hidden: bool, p: PF3DParams, typical: float) -> tuple[Vis, list[str]]:
    """Every enter / leave rule of the hidden state, with the reasons that decided it (the search windows that
    turn HIDDEN into REACQUIRED run after this, in the filter). ``typical`` is the appearance model's typical
    peak, the unit of the score thresholds.

    Each rule was switched off in turn on the first sweep's eight variants, scored against the generator's truth
    (``python -m bench.ablate_3d``, two runs, paired seeds; gain in pooled f_final, dcf / deep, tune half then
    held-out half): the flat-score rule +0.009 / +0.005, -0.001 / +0.001; the reappearance score +0.005 / +0.006,
    -0.006 / +0.001; no learning while partly hidden +0.005 / +0.003, -0.005 / -0.015. A second depth rule (the
    object also hidden when half its predicted box lies behind structure, also rejecting search windows there)
    gained +0.000 / +0.002 on the tune half and -0.000 / -0.012 on the held-out half beside the particle rule, and
    was removed."""
    behind = p.occluded_fraction is not None and ev.hidden_particles >= p.occluded_fraction
    if was_hidden:
        seen = max(ev.score_at_prediction, ev.sm.confidence)
        faint = seen < p.reappear_score * typical
        reasons = [r for r, on in ((f"particles behind structure ({ev.hidden_particles:.2f})", behind),
                                   (f"score at the prediction {seen / typical:.2f} of typical", faint)) if on]
        if reasons:
            return Vis.HIDDEN, reasons
        reasons = ["clear of structure and scored again"]
    else:
        reasons = [r for r, on in ((f"particles behind structure ({ev.hidden_particles:.2f})", behind),
                                   ("flat score map", ev.flat)) if on]
        if reasons:
            return Vis.HIDDEN, reasons
        reasons = ["clear of structure, a peaked score map"]
    if ev.hidden_box >= p.freeze_fraction:
        return Vis.PARTLY_HIDDEN, reasons + [f"box {ev.hidden_box:.2f} behind structure: not learnt"]
    return Vis.VISIBLE, reasons


class DepthMask:
    """The mask 1 where the structure depth is at least ``nearest`` (nothing in front), float32, computed only
    where it is read: the appearance model reads the search area's cells and the whole mask only when structure
    lies there (thresholding the whole grid for every score map took a twentieth of the 3d filter's time)."""

    def __init__(self, structure_depth: np.ndarray, nearest: float):
        self.sd, self.nearest = structure_depth, nearest
        self.shape = structure_depth.shape

    def __getitem__(self, key) -> np.ndarray:
        return (self.sd[key] >= self.nearest).astype(np.float32)

    def __array__(self, dtype=None, copy=None):
        return self[...] if dtype is None else self[...].astype(dtype)


class PF3D:
    """Particle filter on the ground plane with depth-based occlusion handling (SPEC §5).

    Each frame: predict -> measure (``Evidence``) -> classify (``classify_visibility``) -> search windows if still
    hidden -> coast (HIDDEN) or correct (weight, resample, cluster) -> learn iff VISIBLE or REACQUIRED -> report.
    """

    deterministic = False

    def __init__(self, model, seq, rng, params: PF3DParams = PF3DParams()):
        self.m, self.seq, self.rng, self.p = model, seq, rng, params

    def init(self, f, box, class_id: int = 1):
        self.dims = CLASS_DIMS.get(class_id, CLASS_DIMS[1])
        self.hz = self.dims[2] / 2
        self.f0, self.box0 = f, np.asarray(box, float)
        self.yaw, self.box_ratio = None, None
        self.hist: list[tuple[int, np.ndarray]] = []  # (frame, estimate) of the measured frames
        c = np.array([box[0] + box[2] / 2, box[1] + box[3] / 2])
        self.s_prev = self.seq.to_ground(f, c, self.hz)[0]  # s_{-1}
        self.size = np.array(box[2:], float)
        _, z = self.seq.project(f, self.s_prev, self.hz)
        self.size_z = self.size * z[0]  # size x depth is constant for a rigid object
        self.m.init(self.seq.image(f), box, mask=self._mask(f, z[0]))
        self.X = None
        self.hidden = False
        self.v_clear = None  # velocity over the clear frames, carried into occlusions
        self.speed_occ = 0.0  # speed when the object went behind structure
        self.est = self.s_prev

    def _search_ground(self, f, centre_uv, sm_half, k):
        """k ground points under pixels drawn uniformly over the search area; a pixel whose ray misses the plane
        (above the horizon) gets the search centre's point."""
        uv = centre_uv + self.rng.uniform(-sm_half, sm_half, (k, 2))
        G = self.seq.to_ground(f, uv, self.hz)
        bad = ~np.isfinite(G).all(axis=1)
        if bad.any():
            G[bad] = self.seq.to_ground(f, centre_uv, self.hz)[0]
        return G

    def step(self, f):
        img = self.seq.image(f)
        if self.X is None:
            return self._bootstrap(f, img)
        ev = self._measure(f, img, self._predict(f))
        vis, reasons = classify_visibility(ev, self.hidden, self.p, typical_peak(self.m))
        if vis is Vis.HIDDEN and self.hidden and self.p.redetect_windows:
            hit = self._redetect(f, img, ev.uv, ~ev.occluded_particles, ev.sz, ev.puv[0])
            if hit is not None:
                ev = self._at_window(f, ev, *hit)
                vis, reasons = Vis.REACQUIRED, reasons + ["found by a search window away from the prediction"]
        was, self.hidden = self.hidden, vis is Vis.HIDDEN
        if vis is Vis.HIDDEN:
            if not was:
                self._go_behind()
            return self._coast(f, ev, reasons)
        return self._correct(f, ev, vis, reasons)

    def _bootstrap(self, f, img):
        """Second frame: particles spread over the projected search area, weighted and resampled -> s_0, and the
        velocity from the first box to it."""
        p, rng, n = self.p, self.rng, self.p.particles
        uv0, z0 = self.seq.project(f, self.s_prev, self.hz)
        sm = self.m.score(img, uv0[0], self.size, mask=self._mask(f, z0[0]))
        half = sm.scores.shape[0] / 2 * sm.cell_px
        G = self._search_ground(f, uv0[0], half, n)
        uv, _ = self.seq.project(f, G, self.hz)
        w = likelihood(sm, uv, float(np.sqrt(self.size.prod())), p)
        w /= w.sum()
        j = stratified_resample(w, rng)
        s0 = G[j].mean(0)
        self.X = np.column_stack([G[j], np.tile(s0 - self.s_prev, (n, 1))])
        if p.init_vel_spread_m:
            self.X[:, 2:] += rng.normal(0, p.init_vel_spread_m, (n, 2))
        self.w = np.full(n, 1.0 / n)
        self.est = s0
        return self._output(f, sm, s0, Vis.VISIBLE, ["first estimate"])

    def _predict(self, f) -> np.ndarray:
        """Constant velocity with noise on the two ground axes (nothing along the normal); the weighted mean."""
        p, rng, n = self.p, self.rng, self.p.particles
        before = self.X.copy()
        self.X[:, :2] += self.X[:, 2:] + rng.normal(0, p.pos_noise_m, (n, 2))
        self.X[:, 2:] += rng.normal(0, p.vel_noise_m, (n, 2))
        if self.hidden and p.occluded_speed_factor > 0:
            # unmeasured, the velocity noise piles up; a hidden car keeps about its speed, not its heading
            vmax = max(p.occluded_speed_factor * self.speed_occ, p.heading_min_speed_m)
            sp = np.linalg.norm(self.X[:, 2:], axis=1, keepdims=True)
            self.X[:, 2:] *= np.minimum(1.0, vmax / np.maximum(sp, 1e-9))
        pred = wmean(self.X[:, :2], self.w)
        if not self._in_view(f, pred):
            # a prediction carried far out of view (a long occlusion): hold the particles where they were
            self.X = before
            self.X[:, 2:] = 0.0
            pred = wmean(self.X[:, :2], self.w)
        return pred

    def _in_view(self, f, xy) -> bool:
        """In front of the camera and within half a frame of the image."""
        uv, z = self.seq.project(f, xy, self.hz)
        W, H = self.seq.size
        return bool(z[0] > 1.0 and -0.5 * W < uv[0, 0] < 1.5 * W and -0.5 * H < uv[0, 1] < 1.5 * H)

    def _measure(self, f, img, pred) -> Evidence:
        """Score map at the prediction; depth test of the particles (in the cluster nearest the last estimate) and
        of the predicted box."""
        p = self.p
        puv, pz = self.seq.project(f, pred, self.hz)
        uv, z = self.seq.project(f, self.X[:, :2], self.hz)
        size = self.size_z / max(pz[0], 1e-3)
        sm = self.m.score(img, puv[0], size, mask=self._mask(f, pz[0]), scales=p.model_scales)
        occ_p = self._behind(f, uv, z)
        cl = clusters(uv, self.w, p.cluster_radius_frac * float(np.sqrt(size.prod())))
        euv, _ = self.seq.project(f, self.est, self.hz)
        near = closest_cluster(uv, self.w, cl, euv[0])
        return Evidence(sm=sm, pred=pred, puv=puv, pz=pz, size=size, uv=uv, occluded_particles=occ_p, clusters=cl,
                        hidden_particles=float(wmean(occ_p[near], self.w[near])),
                        hidden_box=self._box_hidden(f, puv[0], pz[0], size),
                        flat=flat(sm, p.flat_peak * typical_peak(self.m), p.flat_spread),
                        score_at_prediction=float(sm.at(puv)[0]))

    def _at_window(self, f, ev: Evidence, sm, puv, pz, size) -> Evidence:
        """The evidence moved to a search window's find: measured there, its ground point the new prediction."""
        return dataclasses.replace(ev, sm=sm, puv=puv, pz=pz, size=size, pred=self.seq.to_ground(f, puv[0], self.hz)[0],
                                   hidden_box=self._box_hidden(f, puv[0], pz[0], size))

    def _go_behind(self):
        """Entering HIDDEN: carry the clear frames' velocity, and bound the speed by it while hidden."""
        p, n = self.p, self.p.particles
        if self.v_clear is not None:
            self.X[:, 2:] = self.v_clear + self.rng.normal(0, p.vel_noise_m, (n, 2))
        self.speed_occ = float(np.linalg.norm(wmean(self.X[:, 2:], self.w)))

    def _coast(self, f, ev: Evidence, reasons):
        """HIDDEN: no measurement; the estimate is the prediction."""
        self.est = ev.pred
        return self._output(f, ev.sm, ev.pred, Vis.HIDDEN, reasons, particles=ev.uv,
                            clusters=cluster_summary(ev.uv, self.w, ev.clusters))

    def _correct(self, f, ev: Evidence, vis: Vis, reasons):
        """Measured: redistribute a share of the particles over the search area, weight by the score map,
        resample when degenerate, take the cluster nearest the prediction."""
        p, rng, n = self.p, self.rng, self.p.particles
        sm, sz = ev.sm, ev.sz
        k = int(p.redistribute * n)
        idx = rng.choice(n, k, replace=False)
        half = sm.scores.shape[0] / 2 * sm.cell_px
        self.X[idx, :2] = self._search_ground(f, ev.puv[0], half, k)
        self.X[idx, 2:] = wmean(self.X[:, 2:], self.w)
        uv, _ = self.seq.project(f, self.X[:, :2], self.hz)
        self.w = self.w * likelihood(sm, uv, sz, p)
        self.w /= self.w.sum()
        if 1.0 / np.sum(self.w ** 2) < p.neff_frac * n:
            j = stratified_resample(self.w, rng)
            self.X = self.X[j]
            self.w = np.full(n, 1.0 / n)
            uv = uv[j]
        cl = clusters(uv, self.w, p.cluster_radius_frac * sz)
        best = closest_cluster(self.X[:, :2], self.w, cl, ev.pred)
        self.est = wmean(self.X[best, :2], self.w[best])
        if vis is not Vis.PARTLY_HIDDEN:
            v = wmean(self.X[best, 2:], self.w[best])
            self.v_clear = v if self.v_clear is None else p.velocity_memory * self.v_clear + (1 - p.velocity_memory) * v
        return self._output(f, sm, self.est, vis, reasons, particles=uv, clusters=cluster_summary(uv, self.w, cl))

    def _redetect(self, f, img, uv, visible, sz, pred_uv):
        """Search windows centred on particles drawn (by weight, spaced apart) from those in view and clear of
        structure — where the object could be seen; a new draw every frame, so a wide cloud is covered over a few
        frames. The best window where the appearance model finds the object clear of structure:
        (score map, peak pixel (1, 2), depth (1,), size) or None."""
        p = self.p
        W, H = self.seq.size
        ok = visible & np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) \
            & (uv[:, 1] < H) & (np.linalg.norm(uv - pred_uv, axis=1) > p.redetect_radius_frac * sz)
        centres = []
        for _ in range(p.redetect_windows):
            idx = np.flatnonzero(ok)
            if not len(idx):
                break
            w = self.w[idx] + 1e-12
            cuv = uv[self.rng.choice(idx, p=w / w.sum())]
            ok &= np.linalg.norm(uv - cuv, axis=1) > p.redetect_radius_frac * sz
            centres.append(cuv)
        if not centres:
            return None
        depths = [self.seq.project(f, self.seq.to_ground(f, c, self.hz), self.hz)[1] for c in centres]
        sizes = [self.size_z / max(cz[0], 1e-3) for cz in depths]
        maps = self.m.score_many(img, centres, sizes, [self._mask(f, cz[0]) for cz in depths], p.redetect_scales)
        need = p.redetect_score * typical_peak(self.m)
        best = None
        for sm, cz, size in zip(maps, depths, sizes):
            if sm.confidence < need or (best is not None and sm.confidence <= best[0].confidence):
                continue
            peak = sm.box[:2] + sm.box[2:] / 2
            best = (sm, peak[None], cz, size)
        return best

    def _mask(self, f, z):
        """Mask on the depth grid (a cell per stride x stride pixels), 0 where structure is nearer than depth z
        less the margin; None when there is none (or masking is off)."""
        if not self.p.mask_structure or not np.isfinite(z):
            return None
        sd, nearest = self.seq.depth.structure_depth(f)
        if nearest >= z - self.p.occlusion_margin_m:
            return None
        return DepthMask(sd, z - self.p.occlusion_margin_m)

    def _box_hidden(self, f, uv, z, size, n=5):
        """Fraction of the object's box (a grid of n x n points) behind structure nearer than the object."""
        g = (np.arange(n) + 0.5) / n - 0.5
        U, V = np.meshgrid(uv[0] + g * size[0], uv[1] + g * size[1])
        return float(self._behind(f, np.column_stack([U.ravel(), V.ravel()]), z).mean())

    def _behind(self, f, uv, z) -> np.ndarray:
        """Per pixel: structure stands occlusion_margin_m nearer than depth z there."""
        return self.seq.depth.structure_at(f, uv) < z - self.p.occlusion_margin_m

    def _output(self, f, sm: ScoreMap, xy, vis: Vis, reasons, particles=None, clusters=None):
        """The report: box, confidence and the frame's info. A measured frame refines the size from the model's
        scale; the model learns iff VISIBLE or REACQUIRED; otherwise half the confidence is reported."""
        uv, z = self.seq.project(f, xy, self.hz)
        size = self.size_z / max(z[0], 1e-3)
        measured = vis is not Vis.HIDDEN
        if measured:  # the appearance model's own scale estimate refines the size slowly
            self.size_z = 0.9 * self.size_z + 0.1 * sm.box[2:] * z[0]
        conf = sm.local_max(uv[0], self.p.confidence_radius_frac * float(np.sqrt(size.prod())))
        if vis in (Vis.VISIBLE, Vis.REACQUIRED):
            self.m.update(self.seq.image(f), uv[0], size, conf, mask=self._mask(f, z[0]), search=sm)
        else:
            conf *= 0.5
        box_size = self._cuboid_size(f, xy) if self.p.box_from_cuboid else None
        if measured:
            keep = max(self.p.heading_frames, 1)
            self.hist = [(g, q) for g, q in self.hist if f - g < keep] + [(f, np.array(xy, float))]
        if box_size is None:
            box_size = size
        elif self.p.box_model_share:
            box_size = self.p.box_model_share * size + (1 - self.p.box_model_share) * box_size
        return np.r_[uv[0] - box_size / 2, box_size], conf, {"score": sm, "particles": particles,
                                                             "clusters": clusters or [], "occluded": not measured,
                                                             "state": vis.value, "reasons": reasons}

    def _cuboid_box(self, f, xy, yaw):
        corners = self.seq.ground.cuboid(xy, yaw, self.dims)
        uv, z = project(self.seq.K[f], self.seq.R[f], self.seq.t[f], corners)
        if not (z > 0.5).all():
            return None
        return uv.max(0) - uv.min(0)

    def _cuboid_size(self, f, xy):
        """Width and height of the cuboid's image box at xy, turned to the object's heading and scaled by how
        the first frame's box compared with it; None until a heading is known."""
        if self.p.heading_frames > 0:
            old = [(g, q) for g, q in self.hist if f - g <= self.p.heading_frames]
            if old:
                d = np.asarray(xy, float) - old[0][1]
                if np.linalg.norm(d) > self.p.heading_min_speed_m * (f - old[0][0]):
                    self.yaw = float(np.arctan2(d[1], d[0]))
        elif self.X is not None:
            v = wmean(self.X[:, 2:], self.w)
            if np.linalg.norm(v) > self.p.heading_min_speed_m:
                self.yaw = float(np.arctan2(v[1], v[0]))
        if self.yaw is None:
            return None
        if self.box_ratio is None:
            b0 = self._cuboid_box(self.f0, self.s_prev, self.yaw)
            if b0 is None:
                return None
            self.box_ratio = np.clip(self.box0[2:] / np.maximum(b0, 1e-3), 0.6, 1.6)
        b = self._cuboid_box(f, xy, self.yaw)
        return None if b is None else b * self.box_ratio


VARIANTS = {"original": Original, "2d": PF2D, "3d": PF3D}
