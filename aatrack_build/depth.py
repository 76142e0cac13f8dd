"""Stage ``depth``: bake a depth map approximation for every registered frame.

The ground is dense and exact: pixel -> ground plane (SPEC eqs. 4-6), or the local
height field on it (``aatrack_core.ground``). Above it,
the filtered cloud's above-ground points are clustered (DBSCAN) and each
cluster becomes a solid convex hull (trees, buildings), written as
``depth/structure.ply`` and ray-cast per frame with Open3D; points seen in only two
images are left out. Two-view stereo with registered neighbours adds what the
sparse points miss (``StereoStructure``: voxels that several frames see solid).
Each frame's structure edges are then snapped to the frame's own image
(``refine_structure``, GrabCut in a band of a few pixels round them): an occluder's
outline decides whether a car beside it counts as hidden.
(A height field of columns was tried first: on the tiny sequence it marked 11 %
of pure ground as structure at 83 % structure recall; hulls gave 3 % at 75 %. A
rule that grew pieces of fewer than 40 points, measured on seq1 alone, went when
stereo came: seq1 96.2 / 3.10 -> 95.8 / 2.99 % structure marked / ground marked.)
Frames are baked on a grid of one ray per stride x stride pixels; the reader
(``aatrack_core.depth``) recomputes ground depth exactly at any pixel.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from aatrack_core import manifest as mf
from aatrack_core import schema
from aatrack_core.depth import ground_depth
from aatrack_core.fsutil import publish, remove
from aatrack_core.geometry import intrinsics_matrix, pixel_rays, qvec_to_rotmat
from aatrack_core.ground import FLAT, Ground
from aatrack_core.layout import Layout
from aatrack_core.ui import info, progress

CODE = ("aatrack_core.depth", "aatrack_core.ground", "aatrack_core.o3d", "aatrack_build.stereo", "aatrack_build.vehicle_mask")


@dataclass(frozen=True)
class Config:
    grid_width: int = 480
    """Rays per image row; stride = ceil(image width / grid_width) pixels per cell."""
    min_height_m: float = 1.0
    """Points higher than this above the ground (the local height field) are structure."""
    cluster_eps_m: float = 1.0
    """DBSCAN neighbour distance: structure points closer than this belong to one object."""
    cluster_min_points: int = 5
    """DBSCAN core size; smaller groups of structure points are noise."""
    max_piece_m: float = 10.0
    """Clusters wider than this are split (recursively, at the median of their widest axis) into convex pieces,
    so neighbouring canopies and non-convex buildings are not bridged by one hull."""
    grow_m: float = -0.5
    """Push hull vertices outwards by this much; negative shrinks (the outermost points of a canopy are the
    noisiest: on seq0, every 10th frame, -0.5 m gave 87 % structure recall at 2.5 % false structure,
    -0.35 m 91 % at 3.2 %, -0.2 m 94 % at 4.1 %)."""
    min_track_length: int = 3
    """Structure points seen in fewer images are left out: two-view points are poorly constrained (on seq1 the
    two clusters made of them floated 16-18 m up, three times nearer the camera than the surface they belonged to,
    and hid cars on the road; on its own the rule moves seq1's occlusion F1 from 0.822 to 0.824)."""
    structure_label_m: float = 0.5
    """A ray's first hit counts as structure when it is this far nearer than the ground."""
    max_ground_range_m: float = 400.0
    """Ground farther than this from the camera is marked invalid."""
    hull_low_cut: float = 0.3
    """Each piece's hull is made of its points above its lowest 30 %: the trunk's points pulled a canopy's hull
    down into a cone that covered the ground seen under the canopy. Structure marked % / ground marked structure
    %, no cut -> 0.1 -> 0.3: seq0 97.1 / 4.20 -> 96.6 / 3.08 -> 95.7 / 2.21; the tune half's worst recall 79.7
    -> 79.7 -> 79.5 (seed 5004), seed 5002 88.7 -> 87.4 -> 84.9; their false structure unchanged within 0.1.
    (Without hulls, stereo alone: seq0 92.4 / 1.66, but seed 5002 78.0 / 0.56: the hulls stay.)"""
    stereo: bool = True
    """Add the structure that two-view stereo with registered neighbours finds (``StereoStructure``,
    ``stereo.StereoParams``) to the solid hulls of the sparse points; vehicles' boxes are left out of it."""
    stereo_grid_width: int = 320
    """Stereo depths are taken on a grid this many cells wide."""
    stereo_max_frames: int = 200
    """At most this many frames (evenly spread) are matched: a longer sequence sees the same structure again."""
    stereo_voxel_m: float = 0.5
    """Voxel size of the fused structure."""
    stereo_min_frames: int = 3
    """A voxel needs points from this many frames (each with its own partner)."""
    stereo_erode_cells: int = 2
    """Each frame's stereo structure is eroded by this many grid cells (2 px of the working image each at the
    default grid): SGBM gives the background pixels next to a canopy's edge the canopy's disparity ..."""
    stereo_through_share: float = 0.25
    """... a voxel is carved when more than this share of the frames that see it see through it instead ..."""
    stereo_cube_share: float = 0.7
    """... and each voxel is ray-cast as a cube this fraction of its size (the surface runs through the voxels;
    full cubes stood out of it by up to half a voxel all round). Chosen on the sweep's tune half (seeds 5000,
    5002, 5004, 5006; structure marked % / ground marked structure %): erosion 0 -> 1 -> 2 cells on 5004
    84.9 / 16.4 -> 83.9 / 5.6 -> 83.0 / 3.8 and on 5000 92.2 / 4.1 -> 91.5 / 1.8 -> 90.4 / 1.3; carving share
    0.5 -> 0.25: 5004 81.2 / 3.1, 5000 89.4 / 1.0; cubes 0.7 -> 0.5 lost recall (5004 77.4, 5000 81.4). With
    these: 5002 89.6 / 0.8, 5006 90.2 / 2.3."""
    refine_edges: bool = True
    """Snap each frame's structure edges to the frame's own image (``refine_structure``): the hulls and voxels
    put a canopy's edge a few pixels off its true outline, inwards where few points reached the edge (a forward
    pass), outwards where a hull's straight side spans a ragged edge (a hover), and a car half under that edge is
    then called clear or hidden by those pixels. Measured by the tracks stage's occlusion-flag F1 against the
    truth: with the truth's structure label inside a band of 2 or 5 cells round the built edges (an oracle) four
    variants went from 0.78-0.79 to 0.87-0.95; the refinement itself, chosen on the even seeds of both sweeps
    (5000-5006, 5100-5106; band 2 / 3 / 5 cells at stride 2, refining the baked maps: median 0.913 / 0.917 /
    0.902, worst 0.834 / 0.851 / 0.848; before 0.818, worst 0.780), gave the odd seeds 0.900 median, worst 0.778
    (before 0.818, 0.576), built in the stage. Tried beside it and not kept: the
    detection boxes' cells as probable background inside the band and the built structure (a hull spilling over
    a visible car), neutral on the tune half (seed 5004 0.938 -> 0.962, the other six within -0.005)."""
    refine_band_px: float = 6.0
    """Only cells within this many pixels of a built edge may change label (GrabCut decides there, its colour
    models learnt from the frame's sure structure and sure background): a real edge moves by a few pixels, a
    whole canopy or roof is not invented or erased."""
    refine_iterations: int = 2
    """GrabCut iterations per frame. GrabCut took 91-95 ms of a seq0 frame's baking with 3 iterations, 69-70 with
    2 and 48-50 with 1 (15 frames, one process). Depth and tracks rerun on 24 sweep builds (the thirteenth sweep's
    8, 16 hovers of earlier seeds) and seq0/seq1, 3 -> 2: no bar passes or fails that did not; occlusion F1 median tune
    half 0.928 -> 0.927, held-out 0.899 -> 0.898, ground marked as structure 0.336 -> 0.337 % and 0.543 ->
    0.545 %; seq0 0.906 -> 0.907, seq1 0.890 -> 0.890. With 1 the ground marked as structure rose on 22 of the 24
    (6599 2.87 -> 3.29 %, over its bar) and the tune half's mean occlusion F1 fell 0.856 -> 0.851
    (docs/measurements.md, "GrabCut in two iterations")."""
    workers: int = 0
    """Baking processes; 0 = one per core (at most 2) for 150 frames or more, 1 for fewer. Each frame's map is
    the same bytes whichever process bakes it. A second process pays where a core is free: a sequence built alone,
    or the longer of two built side by side once the shorter is done. seq1's stage alone, one against two
    processes, two rounds: 136.1 / 119.7 s against 112.6 / 96.2 s (1.2x: the stereo fusion before the baking stays
    in one process, and Open3D's ray casting used both cores already), the same bytes."""
    threads: int = 2
    """Threads for the stereo pairs of the structure fusion (each pair is independent and OpenCV's matcher releases
    the interpreter, so the voxels are the same on any count; ``--ray`` gives the stage this many CPUs)."""
    stereo_height_margin_m: float = 2.0
    """Stereo structure is no higher than the sparse cloud's tallest (99.5th percentile) plus this: a false match
    with a large disparity floats a voxel between the camera and the scene (on a generated hover at 40 m, voxels
    at 21-33 m hid a third of the ground)."""


def outputs(layout: Layout) -> list[Path]:
    return [layout.depth]


def inputs(layout: Layout, m: mf.Manifest, cfg: Config) -> list[Path]:
    """The frames themselves (stereo and the edge refinement read them) and the detections (their boxes are no
    structure)."""
    if not (cfg.stereo or cfg.refine_edges) or not layout.frames.exists():
        return []
    names = schema.read_parquet(layout.frames, "frames", columns=["image_name"]).to_pydict()["image_name"]
    images = mf.input_paths(m, layout)[1]
    return [layout.detections, *(images / n for n in names)]


def structure_mesh(xyz: np.ndarray, cfg: Config, height: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Solid surfaces for the structure above the ground: one convex hull per DBSCAN cluster of above-ground points.

    Tree canopies and buildings are close to convex, so a hull makes a canopy solid where the sparse cloud
    has only its surface points; separate trees stay separate as long as their points are further than
    ``cluster_eps_m`` apart. ``height``: the points' heights above the ground (default their z, a flat ground).
    Returns vertices, triangles and the number of clusters.
    """
    from scipy.spatial import ConvexHull, QhullError

    from aatrack_core.o3d import o3d

    above = (xyz[:, 2] if height is None else np.asarray(height)) > cfg.min_height_m
    S = xyz[above]
    if len(S) < 4:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), 0
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(S))
    lab = np.asarray(pc.cluster_dbscan(eps=cfg.cluster_eps_m, min_points=cfg.cluster_min_points))
    pieces = []
    todo = [np.flatnonzero(lab == k) for k in range(lab.max() + 1)]
    while todo:
        ix = todo.pop()
        P = S[ix]
        ext = P[:, :2].max(0) - P[:, :2].min(0)
        ax = int(np.argmax(ext))
        if ext[ax] > cfg.max_piece_m and len(P) >= 2 * cfg.cluster_min_points:
            cut = np.median(P[:, ax])
            todo += [ix[P[:, ax] <= cut], ix[P[:, ax] > cut]]
        else:
            pieces.append(ix)
    V, F, off, n = [], [], 0, 0
    for ix in pieces:
        P = S[ix]
        if cfg.hull_low_cut:  # a canopy's hull, not the cone down to its trunk: ground under it stays ground
            P = P[P[:, 2] >= np.percentile(P[:, 2], 100 * cfg.hull_low_cut)]
        if len(P) < 4:
            continue
        try:
            h = ConvexHull(P)
        except QhullError:  # flat or degenerate cluster
            continue
        v = P[h.vertices]
        grow = cfg.grow_m
        if grow:
            d = v - P.mean(0)
            v = v + grow * d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-6)
        idx = np.full(len(P), -1)
        idx[h.vertices] = np.arange(len(h.vertices))
        V.append(v)
        F.append(idx[h.simplices] + off)
        off += len(v)
        n += 1
    if not V:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), 0
    return np.vstack(V).astype(np.float32), np.vstack(F).astype(np.int32), n


def structure_points(layout: Layout, cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """The cloud's kept points seen in at least ``min_track_length`` images, and their heights above the ground."""
    pts = schema.read_parquet(layout.points, "points", columns=["xyz", "height_m", "status", "track_length"]).to_pydict()
    use = (np.array(pts["status"]) == "kept") & (np.array(pts["track_length"]) >= cfg.min_track_length)
    return np.array(pts["xyz"]).reshape(-1, 3)[use], np.array(pts["height_m"], float)[use]


class Baker:
    """Bakes one frame's depth grid from the structure mesh and the ground."""

    def __init__(self, V: np.ndarray, F: np.ndarray, cfg: Config, K: np.ndarray, width: int, height: int,
                 ground: Ground = FLAT):
        from aatrack_core.o3d import RayScene

        self.cfg = cfg
        self.ground = ground
        self.stride = int(np.ceil(width / cfg.grid_width))
        s = self.stride
        self.gw, self.gh = int(np.ceil(width / s)), int(np.ceil(height / s))
        u = (np.arange(self.gw) * s + s / 2.0)
        v = (np.arange(self.gh) * s + s / 2.0)
        self.uv = np.stack(np.meshgrid(u, v), -1).reshape(-1, 2)
        # ray directions with camera z = 1 through the grid centres
        Kg = K.copy()
        Kg[0, 2] = (K[0, 2]) / s
        Kg[1, 2] = (K[1, 2]) / s
        Kg[0, 0] /= s
        Kg[1, 1] /= s
        self.rays_c = pixel_rays(Kg, self.gw, self.gh).reshape(-1, 3)
        self.K = K
        self.scene = RayScene() if len(F) else None
        if self.scene is not None:
            self.scene.add(V, F)

    def bake(self, R: np.ndarray, t: np.ndarray, image: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The frame's grid: depth, structure and valid cells; with the frame's ``image`` the structure's edges
        are refined on it (``refine_structure``)."""
        C = -R.T @ t
        zg = ground_depth(self.K, R, t, self.uv, self.ground)
        ground = np.where(np.isfinite(zg), zg, np.inf).astype(np.float32)
        depth, struct = ground, np.zeros(len(ground), bool)
        shp = (self.gh, self.gw)
        if self.scene is not None:
            dirs = (self.rays_c @ R.astype(np.float32)).astype(np.float32)
            rays = np.concatenate([np.broadcast_to(C.astype(np.float32), dirs.shape), dirs], 1)
            hit = self.scene.cast(rays)["t"]
            struct = hit < ground - self.cfg.structure_label_m
            depth = np.where(struct, hit, ground)
            if image is not None and self.cfg.refine_edges and struct.any():
                band = max(1, int(round(self.cfg.refine_band_px / self.stride)))
                s2, d2 = refine_structure(image, struct.reshape(shp), depth.reshape(shp), band,
                                          self.cfg.refine_iterations)
                struct = s2.ravel()
                depth = np.where(struct, d2.ravel(), ground)
        valid = np.isfinite(depth) & (depth < self.cfg.max_ground_range_m)
        depth = np.where(valid, depth, 0)
        return {"depth": depth.reshape(shp).astype(np.float16), "structure": np.packbits(struct),
                "valid": np.packbits(valid), "structure_fraction": float(struct.mean())}


def refine_structure(image: np.ndarray, struct: np.ndarray, depth: np.ndarray, band: int,
                     iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Move a structure mask's edges onto the image's own (OpenCV's GrabCut, initialised from the mask).

    Cells farther than ``band`` cells inside the mask are sure structure, farther outside sure background; the
    band between is labelled by the colour models GrabCut learns from them. A cell that becomes structure takes the
    depth of the nearest structure within the band (its occluder's surface); ``depth`` is the grid's depth with
    structure. ``image`` is the frame (BGR, any size: it is resampled onto the grid). Deterministic: OpenCV's
    random generator is reseeded for every frame."""
    import cv2

    gh, gw = struct.shape
    k = np.ones((2 * band + 1, 2 * band + 1), np.uint8)
    su = struct.astype(np.uint8)
    sure_fg = cv2.erode(su, k) > 0
    sure_bg = ~(cv2.dilate(su, k) > 0)
    if sure_fg.sum() < 20 or sure_bg.sum() < 20:  # too little of either to learn its colours from
        return struct, depth
    img = cv2.resize(image, (gw, gh), interpolation=cv2.INTER_AREA)
    mask = np.where(sure_fg, cv2.GC_FGD, np.where(sure_bg, cv2.GC_BGD,
                                                    np.where(struct, cv2.GC_PR_FGD, cv2.GC_PR_BGD))).astype(np.uint8)
    cv2.setRNGSeed(0)
    cv2.grabCut(img, mask, None, np.zeros((1, 65)), np.zeros((1, 65)), iterations, cv2.GC_INIT_WITH_MASK)
    out = (mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)
    nearest = cv2.erode(np.where(struct, depth, np.float32(np.inf)).astype(np.float32), k)  # nearest = smallest
    out &= np.isfinite(nearest) | struct
    return out, np.where(struct, depth, nearest).astype(np.float32)


class StereoStructure:
    """Structure seen by two-view stereo, fused over the sequence into voxels.

    Each used frame is matched with a registered neighbour (``stereo.partner``), the pair calibrated on the ground
    it sees (``stereo.ground_offset``, ``common_ground_ratio``); its pixels in front of the ground by more than the
    pair's depth uncertainty and higher than ``min_height_m`` above it (vehicles' boxes left out) become world
    points. A voxel is structure when points of at least ``stereo_min_frames`` frames fall in it: a
    false match repeats rarely across pairs of other geometry, a canopy does. Frames without a partner (a hover
    that barely moves) still get the structure the others saw."""

    def __init__(self, layout: Layout, m: mf.Manifest, frames: dict, poses: dict, K: np.ndarray, cfg: Config,
                 max_height_m: float = np.inf, ground: Ground = FLAT):
        from . import stereo, vehicle_mask

        self.cfg = cfg
        self.ground = ground
        self.max_height_m = max_height_m
        self.p = stereo.StereoParams()
        self.ground_ratio = 1.0  # what every pair reads of the ground alike (``common_ground_ratio``)
        self.K = K
        self.names = frames["image_name"]
        self.images = mf.input_paths(m, layout)[1]
        self.reg = np.array(poses["registered"])
        self.R = [qvec_to_rotmat(q) if r else None for q, r in zip(poses["qvec"], self.reg)]
        self.t = [np.array(t, float) for t in poses["tvec"]]
        self.C = np.array([-R.T @ t if R is not None else np.full(3, np.nan) for R, t in zip(self.R, self.t)])
        self.axes = np.array([R[2] if R is not None else np.full(3, np.nan) for R in self.R])
        W, H = frames["width"][0], frames["height"][0]
        self.boxes = vehicle_mask.boxes_by_frame(layout.detections, len(self.names), vehicle_mask.Margin(), W, H)
        self.step = step = max(1, int(np.ceil(W / cfg.stereo_grid_width)))
        u, v = np.meshgrid(np.arange(0, W, step) + step / 2, np.arange(0, H, step) + step / 2)
        self.grid = u.shape  # (rows, columns)
        self.uv = np.column_stack([u.ravel(), v.ravel()])
        self.rays = np.column_stack([(self.uv[:, 0] - K[0, 2]) / K[0, 0], (self.uv[:, 1] - K[1, 2]) / K[1, 1],
                                     np.ones(len(self.uv))])

    def _image(self, i: int) -> np.ndarray:
        return _frame(self.images / self.names[i])

    def stereo(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frame i's stereo depth and uncertainty on the grid (NaN without a match or partner), and which cells
        are structure: in front of the ground by more than the uncertainty, high enough, no vehicle's box."""
        from . import stereo, vehicle_mask

        nan = np.full(len(self.uv), np.nan)
        zg = ground_depth(self.K, self.R[i], self.t[i], self.uv, self.ground)
        rng = float(np.nanmedian(np.where(zg > 0, zg, np.nan)))
        j = stereo.partner(i, self.C, self.axes, self.reg, rng, self.p)
        if j is None:
            return nan, nan, np.zeros(len(self.uv), bool)
        z, sig = stereo.depth_at(self._image(i), self._image(j), self.K, self.R[i], self.t[i], self.R[j], self.t[j],
                                 self.uv, self.p, z_ground=zg, ground_ratio=self.ground_ratio)
        X = (self.rays * z[:, None] - self.t[i]) @ self.R[i]
        with np.errstate(invalid="ignore"):
            h = self.ground.above(np.where(np.isfinite(X), X, 0.0))
            keep = (z > 0) & (z < zg - self.p.sigma_k * sig) & (h > self.cfg.min_height_m) & (h < self.max_height_m)
        keep &= ~vehicle_mask.inside(self.boxes, np.full(len(self.uv), i), self.uv)
        if self.cfg.stereo_erode_cells:  # block matching fattens the nearer side of every edge by about a block
            import cv2

            k = 2 * self.cfg.stereo_erode_cells + 1
            keep = cv2.erode(keep.reshape(self.grid).astype(np.uint8), np.ones((k, k), np.uint8)).ravel().astype(bool)
        return z, sig, keep

    def common_ground_ratio(self, sample: list[int]) -> float:
        """What the pairs of frames ``sample`` read of the ground alike (the median of their measured over
        expected ground disparities, ``stereo.ground_ratio``): the built ground's error, which every pair sees,
        where each pair's own deviation from it is its poses'. Calibrating every pair on the built ground outright
        was measured first (the depth and tracks stages rerun on 27 builds of the first and sixth to tenth sweeps
        and seq0/seq1): occlusion F1 on the tune half (even seeds) 6000 0.566 -> 0.932 and 6200 0.879 -> 0.910,
        but 5804 0.837 -> 0.754 (its poses err 0.03 degrees, its field about 1 %: correct stereo was moved onto
        the wrong ground along each pair's rays, and the pairs' points no longer met in the voxels), seq0 0.906 ->
        0.900 and held-out 6101 0.891 -> 0.868. With the common part kept, the pooled occlusion F1 of the tune half
        went 0.892 -> 0.904, 6000 0.566 -> 0.861 (structure marked 65.9 -> 86.9 %, ground marked as structure
        14.39 -> 0.25 %), 6200 0.879 -> 0.906, against 6202 0.762 -> 0.667 (three more false flags) and 5804 0.837
        -> 0.809; the held-out half's 0.910 -> 0.910 (5807 0.848 -> 0.862, 6101 0.891 -> 0.870); seq0 0.906 ->
        0.905, seq1 0.898 -> 0.895. On 20 other builds, not looked at while this was designed: tune half 0.903 ->
        0.904, held-out half 0.918 -> 0.914, no bar changed (``docs/measurements.md``, "Stereo pairs calibrated
        on their ground"). The sampled pairs are matched again in ``voxel_mesh`` (about 20 SGBM runs more)."""
        from . import stereo

        q = []
        for i in sample:
            zg = ground_depth(self.K, self.R[i], self.t[i], self.uv, self.ground)
            rng = float(np.nanmedian(np.where(zg > 0, zg, np.nan)))
            j = stereo.partner(i, self.C, self.axes, self.reg, rng, self.p)
            if j is None:
                continue
            q.append(stereo.ground_ratio(self._image(i), self._image(j), self.K, self.R[i], self.t[i], self.R[j],
                                         self.t[j], self.uv, self.p, zg))
        q = np.array(q, float)
        q = q[np.isfinite(q)]
        return float(np.median(q)) if len(q) else 1.0

    def voxel_mesh(self) -> tuple[np.ndarray, np.ndarray, int]:
        """Cubes of the voxels that stereo sees solid: points of at least ``stereo_min_frames`` frames fall in
        them, and no more frames see through them (their stereo depth lies beyond the voxel) than see them. The
        second rule carves the halo that block matching puts round a canopy's edge (the background's pixels take
        the foreground's disparity) and the odd false match that repeats in similar pairs."""
        import trimesh

        empty = (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), 0)
        frames = [i for i in range(len(self.names)) if self.reg[i]]
        use = frames[:: max(1, int(np.ceil(len(frames) / self.cfg.stereo_max_frames)))]
        self.ground_ratio = self.common_ground_ratio(use[:: max(1, len(use) // 20)])  # about 20 pairs
        Z, SIG, pts, who = {}, {}, [], []
        with ThreadPoolExecutor(max(1, self.cfg.threads)) as pool:
            pairs = list(progress(pool.map(self.stereo, use), "stereo structure", total=len(use)))
        for i, (z, sig, keep) in zip(use, pairs):
            Z[i], SIG[i] = z.astype(np.float32), sig.astype(np.float32)
            X = (self.rays[keep] * z[keep, None] - self.t[i]) @ self.R[i]
            pts.append(X), who.append(np.full(len(X), i))
        if not pts or not sum(len(x) for x in pts):
            return empty
        X, who = np.vstack(pts), np.concatenate(who)
        size = self.cfg.stereo_voxel_m
        vox, inv = np.unique(np.floor(X / size).astype(np.int64), axis=0, return_inverse=True)
        pairs = np.unique(np.column_stack([inv.ravel(), who]), axis=0)  # (voxel, frame) once each
        seen_by = np.bincount(pairs[:, 0], minlength=len(vox))
        vox = vox[seen_by >= self.cfg.stereo_min_frames]
        if not len(vox):
            return empty
        centres = (vox + 0.5) * size
        hits, through = np.zeros(len(vox), int), np.zeros(len(vox), int)
        gh, gw = self.grid
        step = self.step
        for i in use:
            Xc = centres @ self.R[i].T + self.t[i]
            zc = Xc[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = self.K[0, 0] * Xc[:, 0] / zc + self.K[0, 2]
                v = self.K[1, 1] * Xc[:, 1] / zc + self.K[1, 2]
            col, row = np.floor(u / step).astype(int), np.floor(v / step).astype(int)
            ok = (zc > 0) & (col >= 0) & (col < gw) & (row >= 0) & (row < gh)
            k = row[ok] * gw + col[ok]
            z, sig = Z[i][k], SIG[i][k]
            tol = np.maximum(size, self.p.sigma_k * sig)
            with np.errstate(invalid="ignore"):
                hits[np.flatnonzero(ok)[np.abs(z - zc[ok]) <= tol]] += 1
                through[np.flatnonzero(ok)[z > zc[ok] + tol]] += 1
        vox = vox[(hits >= self.cfg.stereo_min_frames) & (through <= self.cfg.stereo_through_share * hits)]
        if not len(vox):
            return empty
        box = trimesh.creation.box(extents=[self.cfg.stereo_cube_share * size] * 3)
        bv, bf = np.asarray(box.vertices), np.asarray(box.faces)
        V = ((vox + 0.5) * size)[:, None, :] + bv[None]
        F = bf[None] + (np.arange(len(vox)) * len(bv))[:, None, None]
        return V.reshape(-1, 3).astype(np.float32), F.reshape(-1, 3).astype(np.int32), len(vox)


def run(cfg: Config, layout: Layout, m: mf.Manifest) -> Path:
    import trimesh

    frames = schema.read_parquet(layout.frames, "frames").to_pydict()
    poses = schema.read_parquet(layout.poses, "poses").to_pydict()
    S_pts, S_h = structure_points(layout, cfg)
    ground = Ground.load(layout.ground_plane)
    V, F, n_clusters = structure_mesh(S_pts, cfg, S_h)
    W, Hh = frames["width"][0], frames["height"][0]
    reg = [i for i, r in enumerate(poses["registered"]) if r]
    i0 = reg[0]
    K = intrinsics_matrix(poses["fx"][i0], poses["fy"][i0], poses["cx"][i0], poses["cy"][i0])

    from .pipeline import code_version

    work = layout.work("depth")
    # the stereo structure and the maps baked before a kill are reused only under the same settings, inputs and code
    settings = {k: v for k, v in asdict(cfg).items() if k not in ("workers", "threads")}  # they do not depend on them
    key = hashlib.sha256(json.dumps([settings, _sha(layout.poses), _sha(layout.points), _sha(layout.ground_plane),
                                     _sha(layout.detections), _sha(layout.frames),
                                     code_version(sys.modules[__name__])]).encode()).hexdigest()
    if work.exists() and (not (work / "key").exists() or (work / "key").read_text() != key):
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    (work / "key").write_text(key)
    n_voxels = 0
    if cfg.stereo:
        fused_file = work / "stereo_structure.npz"
        if fused_file.exists():
            with np.load(fused_file) as z:
                Vv, Fv, n_voxels = z["V"], z["F"], int(z["n"])
            info(f"  resuming: the stereo structure of {n_voxels} voxels already fused")
        else:
            top = float(np.percentile(S_h, 99.5)) if len(S_pts) >= 20 else np.inf
            fused = StereoStructure(layout, m, frames, poses, K, cfg, max_height_m=top + cfg.stereo_height_margin_m,
                                    ground=ground)
            Vv, Fv, n_voxels = fused.voxel_mesh()
            np.savez(work / ".stereo_structure.tmp.npz", V=Vv, F=Fv, n=n_voxels)
            (work / ".stereo_structure.tmp.npz").replace(fused_file)
        V, F = np.vstack([V, Vv]).astype(np.float32), np.vstack([F, Fv + len(V)]).astype(np.int32)
    baker = Baker(V, F, cfg, K, W, Hh, ground)

    (work / "maps").mkdir(parents=True, exist_ok=True)
    fracs = {}
    todo = [i for i in reg if not (work / "maps" / f"{i:06d}.npz").exists()]
    if len(todo) < len(reg):
        info(f"  resuming: {len(reg) - len(todo)} of {len(reg)} depth maps already baked")
    job = {"images": mf.input_paths(m, layout)[1], "names": frames["image_name"], "qvec": poses["qvec"],
           "tvec": poses["tvec"], "maps": work / "maps", "refine": cfg.refine_edges}
    workers = cfg.workers or (min(2, os.cpu_count() or 1) if len(todo) >= 150 else 1)
    if workers == 1:
        _init_baker((V, F, cfg, K, W, Hh, ground), job, baker)
        for i in progress(todo, f"baking depth {m.name}"):
            _bake(i)
    else:
        import multiprocessing as mp

        chunks = [todo[k:k + 8] for k in range(0, len(todo), 8)]
        with mp.get_context("spawn").Pool(workers, initializer=_init_baker, initargs=((V, F, cfg, K, W, Hh, ground), job)) as pool:
            for _ in progress(pool.imap_unordered(_bake_many, chunks), f"baking depth {m.name} ({workers} processes)",
                              total=len(chunks)):
                pass
    tmp = layout.dir / ".depth.tmp"
    remove(tmp)
    shutil.copytree(work / "maps", tmp, ignore=shutil.ignore_patterns(".*.tmp.npz"))  # a killed write's leftovers
    rows = {k: [] for k in ("frame", "has_depth", "file", "stride", "grid_width", "grid_height", "qvec", "tvec", "fx", "fy",
                            "cx", "cy", "structure_fraction", "bytes")}
    regset = set(reg)
    for i in frames["frame"]:
        ok = i in regset
        f = f"{i:06d}.npz" if ok else ""
        if ok:
            with np.load(tmp / f) as z:
                sf = float(np.unpackbits(z["structure"])[: baker.gw * baker.gh].mean())
        rows["frame"].append(i)
        rows["has_depth"].append(ok)
        rows["file"].append(f)
        rows["stride"].append(baker.stride)
        rows["grid_width"].append(baker.gw if ok else 0)
        rows["grid_height"].append(baker.gh if ok else 0)
        rows["qvec"].append(poses["qvec"][i] if ok else [np.nan] * 4)
        rows["tvec"].append(poses["tvec"][i] if ok else [np.nan] * 3)
        for k in ("fx", "fy", "cx", "cy"):
            rows[k].append(poses[k][i] if ok else np.nan)
        rows["structure_fraction"].append(sf if ok else np.nan)
        rows["bytes"].append((tmp / f).stat().st_size if ok else 0)
    rows["qvec"] = np.array(rows["qvec"], float)
    rows["tvec"] = np.array(rows["tvec"], float)
    schema.write_parquet(rows, "depth_index", tmp / "depth_index.parquet")
    if len(F):
        trimesh.Trimesh(V, F, process=False).export(str(tmp / "structure.ply"))
    publish(tmp, layout.depth)
    shutil.rmtree(work, ignore_errors=True)
    unreg = [i for i in frames["frame"] if i not in regset]
    info(f"  {len(reg)} depth maps ({baker.gw}x{baker.gh}, stride {baker.stride}); {n_clusters} structure hulls; "
         f"mean structure fraction {np.nanmean(rows['structure_fraction']):.3f}"
         + (f"; no depth for unregistered frames {unreg}" if unreg else ""))
    return layout.depth


_JOB: dict = {}


def _init_baker(baker_args: tuple, job: dict, baker: Baker | None = None) -> None:
    """A baking process's state: its own ray scene (``Baker(*baker_args)``) and what each frame needs."""
    _JOB.clear()
    _JOB.update(job, baker=baker or Baker(*baker_args))


def _bake(i: int) -> None:
    """Bake frame i into the work folder (written under a temporary name, renamed when complete). A pool's process
    outlives a SIGKILLed build by the chunk it holds; a resumed build baking the same frame then writes the same
    bytes under its own temporary name, and either rename leaves the finished map."""
    j = _JOB
    image = _frame(j["images"] / j["names"][i]) if j["refine"] else None
    out = j["baker"].bake(qvec_to_rotmat(j["qvec"][i]), np.array(j["tvec"][i]), image)
    tmp = j["maps"] / f".{i:06d}.{os.getpid()}.tmp.npz"  # per process: a killed build's orphan may still write i
    np.savez_compressed(tmp, depth=out["depth"], structure=out["structure"], valid=out["valid"])
    tmp.replace(j["maps"] / f"{i:06d}.npz")


def _bake_many(idx: list[int]) -> int:
    for i in idx:
        _bake(i)
    return len(idx)


def _frame(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path))
    if img is None:
        from aatrack_core.errors import InputError

        raise InputError(path, "cannot read the frame (the depth stage reads every frame)")
    return img


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()
