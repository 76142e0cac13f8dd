"""Stage ``sfm``: pycolmap structure from motion on the sequence's frames.

CPU SIFT with one shared camera (a focal-length prior from the camera's field
of view), sequential pairs in frame order (only those the keyframes use,
``match_plan``), incremental mapping of keyframes (every frame of a sequence
under 300 frames; ``Config.keyframe_step``) with the other frames registered by
absolute pose; models the mapper broke apart are joined on their shared frames
(``Config.join_min_common_frames``), the largest is kept and the others are
reported. Global SfM (``pycolmap.global_mapping``) was measured and
not kept: on seq0 it mapped in 173 s against incremental mapping's 759 s only
while it drops tracks seen in more than 100 frames, and that broke an orbit of
the sweep (camera error 0.39 -> 1.91 % of the path); with those tracks kept its
global positioning of seq0 ran past 6.7 minutes (docs/measurements.md).

Outputs: the sparse model in COLMAP's binary files (``sfm/model/``), ``sfm/poses_sfm.parquet`` and
``sfm/report.json``; COLMAP's own log goes to ``sfm/log/`` and wall times per phase to ``sfm/timing.json``
(neither is a checksummed output: they differ from run to run). Features and
matches are kept in ``.cache/sfm/`` keyed by what they depend on
(``FEATURE_KEYS``; the matched pairs), so a change of camera model, focal prior or
mapper option maps again on them; a killed run resumes after the last finished
phase (features, matches).
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from aatrack_core import manifest as mf
from aatrack_core import schema
from aatrack_core.errors import StageError
from aatrack_core.fsutil import atomic_write_text, publish, remove
from aatrack_core.layout import Layout
from aatrack_core.ui import info, progress

CODE = ("aatrack_build.colmap", "aatrack_build.vehicle_mask")


@dataclass(frozen=True)
class Config:
    hfov_deg: float | None = None
    """Horizontal field of view of the camera; gives the focal-length prior. None: from the 35 mm equivalent focal
    length the input states (EXIF, DJI SRT), else ``default_hfov_deg``."""
    default_hfov_deg: float = 79.6
    """The prior when neither the manifest nor the input states one (Parrot Bebop 2 video, AU-AIR's camera: about
    80 degrees; DJI's wide cameras are 70-84)."""
    camera_model: str = "SIMPLE_PINHOLE"
    """COLMAP camera model shared by all frames."""
    refine_focal: bool = True
    """Let bundle adjustment refine the focal length from the field-of-view prior: a lens's nominal field of view
    is off by a few percent (the generator's variants by up to 3 %), and a focal length fixed at the wrong value
    bends the metric frame (3.5 % camera error of the altitude on a forward flight with a 3.2 % error). It is
    weakly constrained on flat ground seen from straight above; ``sfm/report.json`` gives the prior, the
    estimate and its standard deviation from the adjustment's covariance (``focal_sigma_pct``: 0.005-0.11 % on
    orbits, hovers and surveys of the sweep, 0.33-1.9 % on its forward passes) ..."""
    max_focal_change: float = 0.05
    """... and a refined focal length more than this fraction away from the prior is rejected (the model is
    mapped again with the prior fixed): a lens's stated field of view errs by a few percent, so a larger move is
    the weakly constrained direction of a nearly flat scene, not the lens. On two forward flights of the sweep
    (seeds 5102, 5103) the refined focal length ended 12 % and 8 % off the truth with priors 2.8 % and 2.7 % off
    (the altitude scale then erred by 3.3 % and 6.2 %, the GPS scale by 0.2 % and 0.3 %)."""
    default_hfov_range_deg: tuple[float, float] = (45.0, 110.0)
    """When nothing states the lens (the prior is ``default_hfov_deg``) a refined focal length is kept while the
    field of view it gives lies in this range: the wide cameras drones carry (AU-AIR's 80 degrees, DJI's 70-84), a
    narrower gimbal lens and a wider action camera; a move beyond it is a flat scene's freedom, not a lens (UAV123
    truck4's bent model asked for 129 degrees). It was a bound of 45 % on the focal length's change (60-100
    degrees), which rejected truck4's straight model's +48.0 % (58.7 degrees, sigma 0.013 %): with the default
    fixed its far ground fell 55 m below the plane (relief -54.9 to +20.6 m, 0.83 px, plane inliers 52.3 %, depth
    coverage 0.889); refined, -4.6 to +2.0 m, 0.55 px, 71.7 %, and every check passes. Held out: UAV123 building4
    refines to 59.6 degrees (+45.5 %, from a wide initial pair), person12_1 to 68.4 (+22.7 %)."""
    refine_distortion: bool = True
    """Refine the camera model's radial term(s) (SIMPLE_RADIAL's k) with the focal length, from 0: a drone's wide
    lens bends straight lines by a few pixels at the image's edge, and an unmodelled distortion bends the model.
    Ignored for the pinhole models, which have none."""
    pose_priors: bool = False
    """Give the mapper the frames' GPS and altitude as position priors (COLMAP's pose-prior bundle adjustment), so
    a long flight does not drift or bend; frames without both are mapped without one. Off: on the two hovers with
    the sweep's worst ground normals it did not pay (camera error % of path / scale error % / normal degrees,
    without -> with: 5003 0.115 / -0.39 / 3.88 -> 0.172 / -0.43 / 4.44; 5204 0.504 / 19.6 / 3.30 -> 0.165 / 21.3 /
    3.82): their misses come from the ground plane, not the poses; on two 200-frame forward passes it changed the
    camera error by under 0.01 % of the path (5102 0.111 -> 0.107, 5007 0.063 -> 0.058) and 5007's normal by
    +0.13 degrees. Not measured on a flight long enough to drift."""
    gps_sigma_m: float = 3.0
    """Standard deviation of a GPS position across the ground: consumer receivers err by 2-5 m."""
    altitude_sigma_m: float = 1.0
    """Standard deviation of the reported altitude: a barometer drifts by about a metre over a flight."""
    max_features: int = 1600
    """SIFT features per image. 800 was measured (seq0's first 300 frames, the stage's masks and mapper options,
    each cap after the other in one run): extraction 25.2 -> 27.0 s, matching 31.4 -> 20.7 s, mapping 89.0 ->
    50.9 s (1.5x for the three) at a worse camera error (0.0298 -> 0.0358 % of the path) and focal length (+0.36
    -> +0.53 % off the truth); not kept. The sweep's 640x360 frames hold fewer than 800 features anyway (5001 and
    5005 gave the same points under either cap), so the cap binds on the larger frames only."""
    first_octave: int = 0
    """SIFT's first octave; COLMAP's default -1 doubles the image first (about 3x slower, for small images). The
    other way, extraction on a downscaled image (COLMAP's ``max_image_size`` 640, the keypoints scaled back) was
    measured and not kept: seq0's first 300 frames (960x540, one run each, a throwaway script with the stage's
    masks and options) extracted in 19.3 instead of 30.3 s, matched in 18.2 instead of 39.3 s and mapped in 37.0
    instead of 111.1 s, but with 2,772 instead of 6,308 points, camera error 0.042 instead of 0.030 % of the path
    and the focal length +0.80 instead of +0.36 % off the truth."""
    register_max_image_size: int = 640
    """With keyframes (``keyframe_step``), the other frames, which are registered to the finished model and not
    mapped, are extracted from the image scaled down to this many pixels on its longer side (COLMAP's
    ``max_image_size``, the keypoints scaled back to the frame's pixels); the keyframes, which make the model and
    hold the focal length, keep the full image. Where the keyframes do not hold and every frame is mapped, every
    frame is extracted at full size again. 0: every frame at full size. 640 is the sweep's frame width, at which
    every frame of its variants is extracted, mapped and held to the camera bar. ``python -m bench.run
    sfm_mapping`` (``BENCH_SFM_SEQS=seq0 BENCH_MAP_FRAMES=500``: seq0's first 500 frames, step 2, side by side),
    the default on full-size features -> with this: extraction 0.159 -> 0.109 s per frame, matching 0.115 ->
    0.107, mapping and registration 0.267 -> 0.239, SfM in all 0.540 -> 0.456 (1.18x); camera error 0.0177 ->
    0.0191 % of the path, focal length +0.18 % off the truth either way. The SfM stage of seq0 (887 frames, step
    4) rerun on the same frames, without -> with: camera error 0.0191 -> 0.0213 % of the path, scale -0.18 ->
    -0.17 %, and from the depth and tracks stages rerun on it AbsRel 0.184 -> 0.175 %, structure marked 97.96 ->
    97.94 %, IDF1 0.982 either way, occlusion F1 0.905 -> 0.903 (docs/measurements.md, "The registered frames'
    features from the scaled-down image")."""
    min_frame_features: int = 200
    """Where the model leaves frames out (fewer than ``keyframes_min_registered`` of them registered), the frames
    whose extraction found fewer features than this are extracted again from the octave below ``first_octave`` (the
    image doubled, as COLMAP's default does for small images), their features replace the first, and every frame is
    matched and mapped again; the model that registers more frames is kept. 200 is twice the 100 inliers COLMAP
    asks of an initial pair (``init_min_num_inliers``): neighbouring frames of a drone video share about half their
    features at best. Low-texture ground seen from low up gives such frames: the ninth sweep's tune-half 6106 (a
    forward pass 18 m over a crossroads, 640x360) found a median of 214 features a frame and 77-116 where its view
    crossed grass and bare earth, and its model broke there (173 of 200 frames registered, the stage stopped); with
    its 91 such frames extracted again every frame registered (camera error 0.076 % of the path). Applied to every
    sequence with such frames, not only where the model breaks, it moved tune-half 5002's focal length by 4 % (scale
    1.65 -> 5.62 %, occlusion F1 0.913 -> 0.756; docs/measurements.md, "A ninth sweep"), so frames that registered
    keep their features. 0 turns it off."""
    overlap: int = 8
    """Sequential matching: each frame is matched with the next `overlap` frames ..."""
    quadratic_overlap: bool = True
    """... or, with this, with the frames 1, 2, 4, ..., 2^(overlap - 1) apart (pycolmap 4.2.1 pairs these instead of
    the next `overlap`: seen in a database of 200 frames, whose pairs lie 1, 2, 4, ..., 128 frames apart). The
    far pairs bridge weak frames and close small loops."""
    threads: int = 2
    """Threads for feature extraction."""
    match_threads: int = 1
    """Threads for matching. pycolmap 4.2.1's CPU matcher on two threads gives a few pairs a wrong match set at
    random: seq0's 6,841 sequential pairs matched twice on the same features differed in 26 pairs (frames 123-124
    had 61 raw matches in one run, 1,197 in the other). On one thread two runs of 2,155 pairs gave the same bytes, in
    55 and 56 s against 49 s on two threads (the matcher uses the second core on one thread as well)."""
    map_threads: int = 1
    """Threads for mapping. Bundle adjustment of the sizes met here is single-threaded in COLMAP anyway, and one
    thread makes the model bit-for-bit reproducible (two gave different bytes on tiny, 12 % faster on seq1)."""
    init_min_tri_angle_deg: float = 4.0
    """Triangulation angle the initial pair needs (COLMAP default 16: a drone's small baselines fail that twice and
    COLMAP searches all pairs again each time; 4 saves about 30 s per sequence)."""
    max_horizon_tilt_deg: float = 1.0
    """A model whose cameras' x axes lie further than this (RMS) from one plane is bent (``horizon_tilt``), and the
    stage maps it again from other initial pairs (``reinit_pairs``), keeping the most level model. A gimbal holds the
    horizon level within about half a degree (``cloud.Config.horizon_roll_sigma_deg``): twice that is taken. The models
    of the first and sixth to eleventh sweeps' variants and seq0/seq1 (55 builds) lie 0.03-0.90 degrees from level
    (median 0.25; the 0.90 is 5807, a forward pass), so none of them is mapped again, but one: the eleventh sweep's 6300
    (tune half, a hover at 40 m over a parking lot, 47 degrees below the horizon) mapped 1.30 degrees from level, with
    its points spread 45 m about the ground, and the cloud stage stopped on a plane through the cameras. Mapped again
    (the value was 2.0 before), it reads 0.13 % of the path in camera error against 0.80 %, and builds: every bar held
    but scale (5.3 %) and ground AbsRel (4.9 %). A nearly planar scene seen from two nearby frames gives a homography
    with two poses, and the mapper's own initial pair (frames 81 and 97, 16 frames apart) can be the wrong one: on
    UAV123 truck4 the whole model then followed it, its cameras pitching up 0.55 degrees a frame (130 degrees in all)
    where the video's horizon hardly moves, 14.5 degrees from level. Neither the focal length (fixed at 60, 70, 80 or 90
    degrees wide), far points (triangulation angles down to 0.01 degree) nor the principal point straightened it;
    initial pairs 128 frames apart did (0.36-0.47 degrees). Where a refined focal length still leaves every model bent,
    the most level one is mapped again with the prior fixed, and the more level of the two is kept (UAV123 wakeboard7,
    water: 20.0 degrees at +65.9 %, 4.4 with the default fixed). Only models that register the keyframes' bar of the
    subset compete. A camera with no level horizon (handheld, FPV) maps up to ``reinit_pairs`` + 2 times for this: set
    it to 180 to map once."""
    reinit_pairs: int = 3
    """How many other initial pairs a bent model is mapped from (``colmap.wide_pairs``: the verified pairs farthest
    apart with an essential or fundamental matrix, spread over the sequence), stopping at the first that is level."""
    global_ba_ratio: float = 3.0
    """Run global bundle adjustment when the model grew by this factor (COLMAP default 1.1). Sequential video
    keeps local bundle adjustment well conditioned; on seq1's first 250 frames 3.0 instead of 1.5 mapped in
    0.47 instead of 0.67 s/frame at 0.195 % instead of 0.202 % camera error (side by side, one run each)."""
    global_ba_function_tolerance: float = 1e-5
    """Stop a global bundle adjustment when the cost changes by less than this fraction (COLMAP: 0, i.e. always
    run every iteration). Same 250 frames: 0.37 instead of 0.47 s/frame, same 0.195 % camera error."""
    global_ba_iterations: int = 10
    """Iterations of each global bundle adjustment (COLMAP default 50). On seq1's first 250 frames, 10 instead of 30
    with one refinement cut mapping from 1.18 to 0.48 s/frame at 0.20 % instead of 0.19 % camera error."""
    global_ba_refinements: int = 1
    """Retriangulate-and-adjust rounds of each global bundle adjustment (COLMAP default 5)."""
    local_ba_refinements: int = 2
    """Adjust-complete-merge rounds of each local bundle adjustment (COLMAP's default, kept). One round mapped seq0's
    first 300 frames 1.42x faster at the same camera error (0.0303 against 0.0300 % of the path) and the sweep's
    200-frame variants 1.1-1.6x faster, but where the images hold the focal length weakly it landed elsewhere
    (5002 -0.92 -> -5.00 %, 5600 +1.10 -> +1.90 %, 5007 +2.63 -> +3.01 %; 5602 +1.49 -> -0.12 %) and 5003's camera
    error rose 0.277 -> 0.337 % (mapping only, on the builds' cached matches, one run each; docs/measurements.md).
    """
    local_ba_iterations: int = -1
    """Iterations of each local bundle adjustment (-1: the solver's default, kept). 10 left the sweep's focal
    lengths alone but raised 5004's camera error 0.386 -> 0.539 %, past the 0.5 % bar; with one round as well it
    raised 5003's to 0.506 %."""
    ignore_redundant_points: bool = True
    """Leave redundant 3D points out of global bundle adjustment (much faster on long sequences)."""
    mask_vehicles: bool = True
    """Mask the detection boxes (dilated, see ``vehicle_mask.Margin``) out of feature extraction: vehicles, moving
    or parked, give no features, matches or points."""
    keyframe_step: int = 0
    """Map every this many-th frame incrementally, then register each other frame to the finished model by its
    absolute pose (``colmap.register_to_model``); 1 maps every frame, 0 (the default) takes the largest power of two
    that leaves at least ``min_keyframes`` keyframes (``keyframe_step_for``). With ``quadratic_overlap`` the step
    must be a power of two (the sequential matcher pairs frames 1, 2, 4, 8, ... apart; keyframes three apart had no
    matches). Where the keyframes do not hold (fewer than ``keyframes_min_registered`` of the frames registered),
    every frame is mapped. Incremental mapping's cost grows faster than the frame count (seq0's points are seen in
    110 frames on average, and COLMAP's bookkeeping walks every observation). ``python -m bench.run sfm_mapping``
    (all 887 frames of seq0, same features and matches, side by side), every frame -> step 4: 1.049 -> 0.100 s
    per frame with the registration (10.5x), camera error 0.0175 -> 0.0190 % of the path, focal length +0.13 ->
    +0.10 % off the truth (docs/measurements.md, "Keyframes in SfM")."""
    min_keyframes: int = 150
    """... the fewest keyframes ``keyframe_step = 0`` maps: a sequence of 300 frames or more maps keyframes, a
    shorter one every frame. The focal length is refined from the mapped frames alone, and flat ground holds it
    weakly: mapped from 50 keyframes of the sweep's 200-frame variants (step 4) it landed elsewhere (against the
    truth, every frame -> keyframes: 5001 -1.3 -> +3.5 %, 5103 +2.7 -> +5.6 %, 5106 -2.5 -> +2.0 %, 5000 +0.7 ->
    +2.6 %), and scale misses of the 2 % bar went 1 -> 4 of 16; a final bundle adjustment with every other frame's
    inliers added or the GPS as pose priors did not bring it back. 150 moves none of the sweep's 300-frame
    variants (the twelfth sweep, ``aatrack sweep 8 --first-seed 6400 --frames 300``; the six that build mapping
    every frame, rebuilt from SfM on copies with ``keyframe_step = 2`` in manifests extending theirs): no check
    passes or fails that did not before on either half (tune 6402, 6404, 6406; held-out 6403, 6405, 6407), camera
    error worst 0.240 -> 0.246 % of the path, focal length worst 0.53 -> 0.69 % off the truth, scale worst -0.50 ->
    -0.44 %, and matching and mapping took 243 instead of 509 s over the six. It leaves the sweep's 200-frame
    variants, seq0 (887 frames, step 4) and seq1 (512, step 2) as they were. 200 before (sequences under 400 frames
    mapped every frame). 100 was
    measured and not kept: the sweep's 24 variants of the first, sixth and seventh sweeps mapped from 100 keyframes
    (step 2; manifests extending theirs with ``keyframe_step = 2``, ``aatrack build ... --force sfm --until tracks``
    and ``aatrack check`` on copies of the builds; 5002's keyframes did not hold and it mapped every frame) matched
    and mapped in 15 instead of 41 s (median, not side by side), camera error median 0.094 -> 0.081 % of the path,
    but the bars missed went up on both halves: tune half 5004 IDF1 0.975 -> 0.935 (5800 occlusion F1 0.894 ->
    0.912 the other way), held-out 5003 scale -1.75 -> -2.25 % and 5807 normal 0.75 -> 1.51 degrees (its camera
    error 0.195 -> 0.434 %); worst focal length 3.6 -> 3.0 % off the truth, worst scale 3.7 -> 2.6 %."""
    final_ba_iterations: int = 0
    """With keyframes: add the frames registered by absolute pose to the model, their inliers within 4 px as
    observations (at most ``final_ba_max_observations`` a frame), and adjust every pose, point and the focal length
    together for at most this many iterations (``colmap.adjust_with_registered``); 0 skips it. A registered frame's
    pose was fitted to the keyframes' points alone; adjusted together, the frames between the keyframes hold the
    points too. Off: it lowers the camera error everywhere measured, but the occlusion flags move with any change
    of the poses, by about 0.01 in F1, and seq0 and seq1 sit at that bar (0.90). With 300 observations a frame
    (seq0 and seq1 rebuilt from SfM on hard-linked copies of a fresh build, ``aatrack build seq0 seq1 --root COPY
    --force sfm --until tracks --jobs 2`` with this on), without -> with: camera error 0.0190 -> 0.0158 and 0.0144
    -> 0.0141 % of the path, scale -0.182 -> -0.171 and -0.157 -> -0.153 %, occlusion F1 0.9014 -> 0.8991 and
    0.9019 -> 0.8942 (under the bar: 14 and 14 rows' depth evidence changed, at the ends of occlusions), the rest
    within 0.04 points; the adjustment took 24.6 and 16.9 s against 126.8 and 139.4 s of mapping and registering.
    Rebuilt the same way with one iteration and every inlier (``final_ba_max_observations = 0``; seq0 and seq1,
    their cached features and matches, side by side, ``[stages.sfm] final_ba_iterations = 1`` in manifests
    extending them), without -> with: camera error 0.0191 -> 0.0152 and 0.0144 -> 0.0107 % of the path (mapping
    every frame of seq0: 0.0177), scale -0.182 -> -0.172 and -0.157 -> -0.144 %, occlusion F1 0.901 -> 0.903 and
    0.902 -> 0.910, every check passing, but seq0's adjustment took 137 s where mapping the keyframes and
    registering the rest took 72 s. On sweep_5000 (887 frames; a tune-half seed, but nothing here was chosen on
    it): 0.0158 -> 0.0130 %. A throwaway script on the same databases: 5 iterations gave seq0 0.0146 % in 219 s;
    on seq1 one iteration without the Cauchy loss and the 4 px filter made the error worse (0.0144 -> 0.0187 %)."""
    final_ba_max_observations: int = 300
    """... the most observations a registered frame adds, spread over the image (``colmap.spread_subset``, a grid
    of about half as many cells); 0 adds every inlier. A pose is held by a few hundred points across the image, and
    the adjustment's cost grows with every observation. Chosen on seq0's keyframe model (a throwaway script, one
    iteration, without -> with): every inlier 0.0190 -> 0.0152 % of the path with 929 thousand observations in
    128 s of adjustment; 500 spread 0.0155 % in 40 s; 300 spread 0.0158 % in 25 s; 150 spread 0.0170 % in 20 s;
    300 taken evenly in feature order, not spread, 0.0173 % in 29 s. Reported on the others with 300 spread against
    every inlier: seq1 0.0144 -> 0.0141 (every inlier 0.0107) % in 20 s (49 s), sweep_5000 0.0158 -> 0.0154
    (0.0130) % in 27 s (41 s), held-out seed 5003 at 887 frames (a hover) 0.0252 -> 0.0191 (0.0194) % in 14 s (18 s);
    their 640 x 360 frames hold fewer inliers, so the cap trims less there."""
    join_min_common_frames: int = 3
    """Where the mapper leaves frames out (under ``keyframes_min_registered`` of them registered) and breaks the
    sequence into models, models that registered at least this many of the same frames are joined into one
    (``colmap.join_overlapping``: the similarity their shared frames' poses agree on; two frames fix one, a third
    averages it), and mapping goes on from the joined model with COLMAP's own global adjustment (50 iterations, 5
    rounds: the seams hold by a few frames) and, where the frames have GPS and altitude, those as pose priors: the
    flight log places the pieces by construction. 0 keeps the largest model alone. A lawnmower survey's turn broke
    the twelfth sweep's 6400 (300 frames, 38 m, 42 degrees below the horizon, turning at up to 9.5 degrees a frame):
    the frames entering the view in the turn are seen from a metre apart and stay untriangulated, and the model
    of frames 0-143 stopped; three more models held frames 139-166, 152-249 and 230-299. On the stage's matches
    (a throwaway script), joined and mapped on: 300 of 300 frames, camera error 0.32 % of the path (without the
    priors 0.71 %; with the stage's lighter global adjustment 0.75 %); the stage then builds it, and its check
    reads 0.31 % (the metric camera error, 2.8 % of the altitude, and scale, 2.2 %, miss their bars). Not kept
    there: COLMAP's absolute-pose bar lowered to 15 inliers at 10 % (one model of frames 0-249, 7.5 % of the path:
    a wrong registration in the turn); features from the doubled image (first octave -1, 1,670 a frame against
    591: one model of 300 frames, 9.1 %); the pose priors without the join (the same break)."""
    keyframes_min_registered: float = 0.98
    """... the check's bar on the registered fraction."""
    seed: int = 0
    min_registered_fraction: float = 0.9
    """Fail the stage when fewer frames than this fraction are registered."""
    max_reproj_error_px: float = 2.0
    """Fail the stage when the model's mean reprojection error exceeds this."""


def outputs(layout: Layout) -> list[Path]:
    return [layout.sfm / "model", layout.poses_sfm, layout.sfm / "report.json"]


def focal_prior(cfg: Config, layout: Layout, width: int, height: int) -> tuple[float, str]:
    """The horizontal field of view the focal-length prior comes from, and where it came from."""
    if cfg.hfov_deg is not None:
        return float(cfg.hfov_deg), "manifest"
    rep = json.loads(layout.ingest_report.read_text()) if layout.ingest_report.exists() else {}
    cam = rep.get("camera") or {}
    if cam.get("focal_35mm_mm"):
        from .sources import hfov_from_35mm

        return hfov_from_35mm(cam["focal_35mm_mm"], width, height), f"{cam.get('source', 'input')} 35 mm focal length"
    return cfg.default_hfov_deg, "default"


CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
"""COLMAP models a shared camera may use: pinhole, one or two radial terms, or OpenCV's two radial and two
tangential terms. The stages after SfM use the pinhole part (fx, fy, cx, cy) and leave the distortion out. On
UAV123 truck4 (no stated lens) none straightened the model: horizon tilt 15.3 degrees with SIMPLE_RADIAL, 14.5 with
RADIAL (k1 -0.080, k2 0.012), and OPENCV fell into fx 1020 / fy 330 px with 0.11 tangential distortion. Its bend came
from the mapper's initial pair (``Config.max_horizon_tilt_deg``)."""


def focal_bounds(cfg: Config, width: int, prior_px: float, source: str) -> tuple[float, float, str]:
    """The refined focal lengths (pixels) the stage keeps, and the rule in words: within ``max_focal_change`` of a
    stated prior; within ``default_hfov_range_deg`` of field of view for the default one."""
    if source != "default":
        b = cfg.max_focal_change
        return prior_px * (1 - b), prior_px * (1 + b), f"more than {100 * b:.0f} %"
    narrow, wide = sorted(cfg.default_hfov_range_deg)
    px = lambda deg: (width / 2) / np.tan(np.radians(deg) / 2)
    return px(wide), px(narrow), f"a field of view outside {narrow:g}-{wide:g} degrees"


def camera_params(cfg: Config, width: int, height: int, hfov_deg: float | None = None) -> list[float]:
    """COLMAP parameters of ``cfg.camera_model`` for the focal-length prior: the principal point at the centre,
    every distortion term 0 (pycolmap's own layout of each model)."""
    import pycolmap

    if cfg.camera_model not in CAMERA_MODELS:
        raise StageError(f"camera_model {cfg.camera_model!r} not supported ({', '.join(CAMERA_MODELS)})")
    f = (width / 2) / np.tan(np.deg2rad(hfov_deg if hfov_deg is not None else
                                        (cfg.hfov_deg if cfg.hfov_deg is not None else cfg.default_hfov_deg)) / 2)
    return [float(v) for v in pycolmap.Camera.create_from_model_name(1, cfg.camera_model, f, width, height).params]


def run(cfg: Config, layout: Layout, m: mf.Manifest) -> Path:
    from . import colmap

    frames = schema.read_parquet(layout.frames, "frames").to_pydict()
    names = frames["image_name"]
    _, image_dir = mf.input_paths(m, layout)
    W, H = frames["width"][0], frames["height"][0]
    if len(set(zip(frames["width"], frames["height"]))) > 1:
        raise StageError(f"{layout.frames}: frames of different sizes; one shared camera needs one size")
    if len(names) < 3:
        raise StageError(f"{layout.frames}: {len(names)} frame(s) is too short to reconstruct (need at least 3)")

    step = keyframe_step_for(cfg, len(names))
    if step < 1 or (cfg.quadratic_overlap and step & (step - 1)):
        raise StageError(f"keyframe_step = {step}: must be a power of two with quadratic_overlap (frames are matched "
                         f"1, 2, 4, ... apart, so other keyframes would share no matches), at least 1, or 0 to choose "
                         f"it from the frame count")
    work = layout.work("sfm")
    remove(work)
    work.mkdir(parents=True, exist_ok=True)
    log = work / "log"
    plan = match_plan(cfg, names, step)
    scaled = scaled_frames(cfg, names, step, W, H)
    db, timing = _features_and_matches(cfg, layout, image_dir, names, W, H, work, log, plan, scaled=scaled)

    def full_size(plan: set, base: Path | None) -> Path:
        """The matched database of every frame's full-size features (``scaled`` is then empty)."""
        nonlocal scaled
        db, more = _features_and_matches(cfg, layout, image_dir, names, W, H, work, log, plan,
                                         base=None if scaled else base)
        scaled = []
        for k in ("extract_s", "match_s"):
            timing[k] = timing.get(k, 0.0) + more.get(k, 0.0)
        return db
    hfov, hfov_source = focal_prior(cfg, layout, W, H)

    positions = _prior_positions(frames)

    def prepare(db: Path) -> int:
        """The camera prior and the pose priors the mapper reads from the database; returns the priors' count."""
        colmap.set_camera(db, cfg.camera_model, camera_params(cfg, W, H, hfov))
        return colmap.set_pose_priors(db, positions if cfg.pose_priors else {}, prior_sigma(cfg))

    with colmap.log_to(log):
        n_priors = prepare(db)
        t0 = time.time()
        prior = camera_params(cfg, W, H, hfov)[0]
        lo, hi, allowed = focal_bounds(cfg, W, prior, hfov_source)

        def map_with_prior(subset: list[str], init_pair: tuple[str, ...] = ()):
            """Map ``subset``; a refined focal length beyond the bound is rejected and the subset mapped again with
            the prior fixed."""
            models = _map(cfg, db, image_dir, work / "maps", subset, len(names), cfg.refine_focal, init_pair,
                          positions)
            rec0, _ = colmap.largest(models)
            if cfg.refine_focal and rec0 is not None:
                focal = float(next(iter(rec0.cameras.values())).params[0])
                change = focal / prior - 1
                if not lo <= focal <= hi:
                    info(f"  sfm: the refined focal length moved {100 * change:+.1f} % from the {hfov_source} prior "
                         f"({allowed}): mapping again with it fixed")
                    return (_map(cfg, db, image_dir, work / "maps", subset, len(names), False, init_pair, positions),
                            100 * change)
            return models, None

        def map_level(subset: list[str]):
            """``map_with_prior``, then, where the model is bent, again from wider initial pairs, and, where the
            refined focal length still leaves it bent, with the prior fixed: the most level model, its rejected focal
            change and the initial pair it was started from (None: the mapper's own)."""
            best = None

            def level(models, rejected, pair) -> bool:
                """Keep ``models`` if it is the most level so far among those that register the subset (the
                keyframes' bar); whether it is level."""
                nonlocal best
                rec0, _ = colmap.largest(models)
                whole = rec0 is not None and rec0.num_reg_images() >= cfg.keyframes_min_registered * len(subset)
                tilt = _tilt(models)
                tilt = tilt if np.isfinite(tilt) else np.inf  # no model
                if best is None or (not whole, tilt) < (not best[4], best[0]):
                    best = (tilt, models, rejected, pair, whole)
                return whole and tilt <= cfg.max_horizon_tilt_deg

            def bent() -> str:
                if not np.isfinite(best[0]):
                    return "no model"
                if not best[4]:  # it did not register the subset's bar: that, not its tilt, is why it is mapped again
                    n = colmap.largest(best[1])[0].num_reg_images()
                    return f"the model registers {n} of {len(subset)} frames ({best[0]:.1f} degrees from level)"
                return f"the model is bent ({best[0]:.1f} degrees from a level horizon)"

            if level(*map_with_prior(subset), None):
                return best[1:4]
            for pair in colmap.wide_pairs(db, subset, cfg.reinit_pairs):
                info(f"  sfm: {bent()}: mapping again from {pair[0]} and {pair[1]}")
                if level(*map_with_prior(subset, pair), pair):
                    return best[1:4]
            rec0, _ = colmap.largest(best[1])
            if cfg.refine_focal and best[2] is None and rec0 is not None:
                change = 100 * (float(next(iter(rec0.cameras.values())).params[0]) / prior - 1)
                info(f"  sfm: {bent()} with the focal length refined ({change:+.1f} %): mapping again with the "
                     f"{hfov_source} prior fixed")
                level(_map(cfg, db, image_dir, work / "maps", subset, len(names), False, best[3] or (), positions),
                      change,
                      best[3])
            return best[1:4]

        keys = keyframes(names, step)
        if step > 1:
            info(f"  sfm: mapping {len(keys)} keyframes ({step} frames apart), then registering the other "
                 f"{len(names) - len(keys)} by absolute pose")
        models, rejected, init_pair = map_level(keys)
        rec, others = colmap.largest(models)
        timing["map_s"] = time.time() - t0
        t0 = time.time()
        extra = {}
        if rec is not None and len(keys) < len(names):
            mapped = {im.name for im in rec.images.values() if im.has_pose}
            rest = [n for n in names if n not in mapped]  # the other frames, and keyframes the mapper left out
            extra = colmap.register_to_model(db, rec, rest, cfg.seed)
            timing["register_s"] = time.time() - t0
            if rec.num_reg_images() + len(extra) < cfg.keyframes_min_registered * len(names):
                info(f"  sfm: {rec.num_reg_images()} of {len(keys)} keyframes and {len(extra)} of the {len(rest)} other "
                     f"frames registered: mapping every frame")
                plan = plan | match_plan(cfg, names, 1)
                db = full_size(plan, db)
                prepare(db)
                t0 = time.time()
                keys, extra = names, {}
                models, rejected, init_pair = map_level(keys)
                rec, others = colmap.largest(models)
                timing["map_s"] += time.time() - t0
        registered = (rec.num_reg_images() if rec is not None else 0) + len(extra)
        sparse = []
        if registered < cfg.keyframes_min_registered * len(names):
            if scaled:  # the keyframes gave no model (else every frame was mapped on full-size features): the
                db = full_size(plan, None)  # frames' own features at full size say which are sparse
            counts = colmap.feature_counts(db)
            sparse = [n for n in names if counts[n] < cfg.min_frame_features]
        if sparse:
            info(f"  sfm: {registered} of {len(names)} frames registered: extracting the {len(sparse)} with fewer "
                 f"than {cfg.min_frame_features} features again from the image doubled, and mapping every frame")
            plan2 = plan | match_plan(cfg, names, 1)
            db_first = db  # map_level maps ``db``
            db, more = _features_and_matches(cfg, layout, image_dir, names, W, H, work, log, plan2,
                                             again=(db_first, sparse))
            for k in ("extract_s", "match_s"):
                timing[k] = timing.get(k, 0.0) + more.get(k, 0.0)
            prepare(db)
            t0 = time.time()
            found = map_level(names)
            rec2, others2 = colmap.largest(found[0])
            timing["map_s"] += time.time() - t0
            if rec2 is not None and rec2.num_reg_images() > registered:
                plan, keys, extra, rec, others = plan2, names, {}, rec2, others2
                models, rejected, init_pair = found
                timing["low_texture_frames"] = len(sparse)
            else:
                db = db_first

    by_pose = len(extra)
    refined = cfg.refine_focal and rejected is None
    if rec is not None and extra and cfg.final_ba_iterations > 0:
        t0 = time.time()
        with colmap.log_to(log):
            n_obs = adjust_registered(cfg, db, rec, extra, refined)
        timing["final_ba_s"] = time.time() - t0
        info(f"  sfm: the {len(extra)} registered frames added with {n_obs} observations and adjusted with the model")
    if rec is None:
        raise StageError(f"sfm found no model for {m.name} ({len(names)} frames): too little overlap or texture; "
                         f"try a larger overlap, more features (max_features), or check the frames. COLMAP log: {log}")
    ps = {**extra, **colmap.poses(rec)}  # the model's poses first: the adjusted ones where frames were added
    cam = next(iter(rec.cameras.values()))
    focal = float(cam.params[0])
    with colmap.log_to(log):
        sigma = colmap.focal_sigma(rec, refined and cfg.refine_distortion) if refined else None
    reg = [n in ps for n in names]
    frac = float(np.mean(reg))
    err = float(rec.compute_mean_reprojection_error())
    report = {
        "pycolmap": colmap.version(), "frames": len(names), "registered": int(sum(reg)), "registered_fraction": frac,
        "unregistered_frames": [i for i, r in enumerate(reg) if not r], "other_models": others,
        "points": int(rec.num_points3D()), "mean_reproj_error_px": err,
        "mean_track_length": float(rec.compute_mean_track_length()),
        "camera": {"model": cam.model.name, "params": list(map(float, cam.params))},
        "focal_prior_px": prior, "focal_prior_hfov_deg": hfov, "focal_prior_source": hfov_source,
        "focal_change_pct": 100 * (focal / prior - 1),
        "focal_sigma_pct": None if sigma is None else 100 * sigma / focal,
        "focal_refinement_rejected_pct": rejected,
        "masked_pixel_fraction": timing.pop("masked_fraction", None),
        "low_texture_frames": timing.pop("low_texture_frames", 0),
        "frames_extracted_scaled": len(scaled), "scaled_max_image_size": cfg.register_max_image_size if scaled else None,
        "horizon_tilt_rms_deg": horizon_tilt(ps), "initial_pair": list(init_pair) if init_pair else None,
        "pose_priors": n_priors,
        "keyframe_step": step if len(keys) < len(names) else 1, "keyframes": len(keys),
        "registered_by_absolute_pose": by_pose, "matched_pairs": len(plan),
    }
    # wall times vary from run to run: kept apart from the checksummed outputs so a rebuild gives identical bytes
    reused = timing.pop("reused", [])
    timing_report = {"timing_s": {k: round(v, 2) for k, v in timing.items()},
                     "s_per_frame": {k.replace("_s", ""): round(v / len(names), 4) for k, v in timing.items()},
                     "reused_from_cache": reused}
    if frac < cfg.min_registered_fraction:
        raise StageError(f"sfm registered {sum(reg)}/{len(names)} frames ({100 * frac:.1f} % < "
                         f"{100 * cfg.min_registered_fraction:.0f} %); other models: {others}. Unregistered: "
                         f"{_ranges(report['unregistered_frames'])}. Try overlap > {cfg.overlap}, more features, "
                         f"or a better hfov_deg. COLMAP log: {log}")
    if not np.isfinite(err) or err > cfg.max_reproj_error_px:
        raise StageError(f"sfm model's mean reprojection error {err:.2f} px > {cfg.max_reproj_error_px} px: "
                         f"the model is broken; check hfov_deg and camera_model")
    tmp = layout.dir / ".sfm.tmp"
    remove(tmp)
    colmap.write_model(rec, tmp / "model")
    shutil.copytree(log, tmp / "log")
    nan3, nan4 = [np.nan] * 3, [np.nan] * 4
    rows = [ps.get(n) for n in names]
    k = [r["intrinsics"] if r else [np.nan] * 4 for r in rows]  # fx, fy, cx, cy
    schema.write_parquet({
        "frame": frames["frame"], "image_name": names, "registered": reg,
        "qvec": np.array([r["qvec"] if r else nan4 for r in rows]), "tvec": np.array([r["tvec"] if r else nan3 for r in rows]),
        "centre": np.array([r["centre"] if r else nan3 for r in rows]), "fx": [v[0] for v in k], "fy": [v[1] for v in k],
        "cx": [v[2] for v in k], "cy": [v[3] for v in k],
        "observations": [r["observations"] if r else 0 for r in rows],
        "reproj_error": [r["error"] if r else np.nan for r in rows],
    }, "poses", tmp / "poses_sfm.parquet")
    atomic_write_text(tmp / "report.json", json.dumps(report, indent=2))
    atomic_write_text(tmp / "timing.json", json.dumps(timing_report, indent=2))
    publish(tmp, layout.sfm)
    shutil.rmtree(work, ignore_errors=True)
    msg = f"  registered {sum(reg)}/{len(names)} frames, {report['points']} points, {err:.2f} px"
    if others:
        msg += f"; {len(others)} smaller model(s) dropped: {others}"
    if not all(reg):
        msg += f"; unregistered frames: {_ranges(report['unregistered_frames'])}"
    info(msg)
    return layout.sfm


FEATURE_KEYS = ("max_features", "first_octave", "mask_vehicles")  # and the scaled frames, ``scaled_frames``
"""The settings features depend on; a change of any other setting reuses them (as hloc keys its features)."""
CACHE_KEEP = 2
"""Feature and match databases kept per sequence (the newest by use): two lets a user switch between two settings
of one option without extracting again; a database of seq0 (887 frames) takes about 200 MB."""


def write_masks(layout: Layout, names: list[str], width: int, height: int, folder: Path) -> float:
    """The masks the stage extracts with, one per frame of ``names`` (the sequence's first frames, in order): the
    detection boxes dilated by ``vehicle_mask.Margin``. Returns the mean masked fraction."""
    from . import vehicle_mask

    boxes = vehicle_mask.boxes_by_frame(layout.detections, len(names), vehicle_mask.Margin(), width, height)
    return vehicle_mask.write_masks(folder, names, boxes, width, height)


def match_plan(cfg: Config, names: list[str], step: int) -> set[tuple[str, str]]:
    """The frame pairs the stage matches, by name, earlier frame first.

    Every frame is paired with the frames ``overlap`` apart (1, 2, 4, ..., 2^(overlap - 1) with
    ``quadratic_overlap``, as pycolmap's sequential matcher pairs them). With keyframes (``step`` > 1) only the
    pairs the mapping and the registration use are matched: those with a keyframe in them, and each other frame with
    the keyframes before and after it, so it has two to take its 2D-3D correspondences from. The pairs of two
    non-keyframes are matched only when every frame has to be mapped after all (``run``). seq0 (887 frames, step
    4) matches 2,597 of its 6,841 sequential pairs, seq1 (512, step 2) 2,176 of 3,841; rebuilt from the SfM stage
    on the same features, seq0's model came out byte for byte the same, and every check figure of both moved by
    less than 0.0003 (camera error 0.01908 -> 0.01905 % of the path) but occlusion F1, 0.9035 -> 0.9004 and
    0.9065 -> 0.9019 (docs/measurements.md, "Matching only the pairs the keyframes use")."""
    n = len(names)
    offsets = [2 ** j for j in range(cfg.overlap)] if cfg.quadratic_overlap else range(1, cfg.overlap + 1)
    pairs = {(a, a + o) for a in range(n) for o in offsets if a + o < n}
    if step > 1:
        pairs = {(a, b) for a, b in pairs if a % step == 0 or b % step == 0}
        pairs |= {(f - f % step, f) for f in range(n) if f % step}
        pairs |= {(f, f - f % step + step) for f in range(n) if f % step and f - f % step + step < n}
    return {(names[a], names[b]) for a, b in pairs}


def scaled_frames(cfg: Config, names: list[str], step: int, W: int, H: int) -> list[str]:
    """The frames extracted from the scaled-down image (``Config.register_max_image_size``): those between the
    keyframes, where the image is larger than that."""
    if step < 2 or cfg.register_max_image_size <= 0 or max(W, H) <= cfg.register_max_image_size:
        return []
    return [n for i, n in enumerate(names) if i % step]


def extract_frames(cfg: Config, db: Path, image_dir: Path, names: list[str], params: list[float],
                   masks: Path | None, scaled: list[str] = ()) -> None:
    """A new database of these frames (in this order) with their SIFT features, as the stage extracts them:
    ``masks`` holds the vehicle masks (``write_masks``), ``scaled`` the frames extracted from the scaled-down image
    (``scaled_frames``)."""
    from . import colmap

    colmap.import_images(db, image_dir, names, cfg.camera_model, params)
    chunk = 25
    small = set(scaled)
    for k in progress(range(0, len(names), chunk), "sfm: SIFT features", total=-(-len(names) // chunk)):
        part = names[k:k + chunk]
        for sub, size in (([n for n in part if n not in small], 0),
                          ([n for n in part if n in small], cfg.register_max_image_size)):
            if sub:
                colmap.extract(db, image_dir, sub, cfg.camera_model, params, cfg.max_features, cfg.threads,
                               cfg.first_octave, mask_dir=masks, max_image_size=size)


def _features_and_matches(cfg: Config, layout: Layout, image_dir: Path, names: list[str], W: int, H: int,
                          work: Path, log: Path, pairs: set[tuple[str, str]], base: Path | None = None,
                          again: tuple[Path, list[str]] | None = None,
                          scaled: list[str] = ()) -> tuple[Path, dict]:
    """The matched database for these frames and settings, from the stage's cache when one was made before.

    Features are keyed by the frames' pixels, the detection boxes (they make the masks) and ``FEATURE_KEYS``; matches by the
    features' key and the matched ``pairs``, which are matched on a copy of ``base`` (a matched database of the same
    features) when given, so the pairs it holds are not matched again. A killed run resumes from the last database
    finished: each is written under a temporary name and renamed when complete. ``again``: a matched database of
    these frames and the frames among them whose features are extracted again from the octave below
    (``Config.min_frame_features``), on a copy of it without its matches. ``scaled``: the frames extracted from the
    scaled-down image (``scaled_frames``). Returns the database and the phases' times (``reused`` lists the phases taken from the cache)."""
    from . import colmap

    from . import vehicle_mask
    from .pipeline import code_version

    c = asdict(cfg)

    fkey = _digest({"names": names, "images": _images_digest(image_dir, names), "pycolmap": colmap.version(),
                    "boxes": vehicle_mask.boxes_digest(layout.detections) if cfg.mask_vehicles else None,
                    "code": code_version(vehicle_mask) if cfg.mask_vehicles else None,
                    **{k: c[k] for k in FEATURE_KEYS}})
    if scaled:
        fkey = _digest({"features": fkey, "scaled": [cfg.register_max_image_size, *scaled]})
    if again:
        fkey = _digest({"features": fkey, "again": sorted(again[1])})
    mkey = _digest({"features": fkey, "pairs": sorted(pairs)})
    cache = layout.cache("sfm")
    cache.mkdir(parents=True, exist_ok=True)
    fdb, mdb = cache / f"features-{fkey}.db", cache / f"matches-{fkey}-{mkey}.db"
    meta = cache / f"features-{fkey}.json"
    timing: dict = {"reused": []}
    with colmap.log_to(log):
        if not mdb.exists() and not fdb.exists():
            t0 = time.time()
            tmp = cache / f".features-{fkey}.db.tmp"
            _remove_db(tmp)
            params = camera_params(cfg, W, H)
            masks = None
            extra = {}
            if cfg.mask_vehicles:
                masks = work / "masks"
                extra["masked_fraction"] = write_masks(layout, names, W, H, masks)
            if again:  # the first features, their matches dropped, with these frames' replaced
                shutil.copyfile(again[0], tmp)
                colmap.clear_matches(tmp)
                colmap.extract_again(tmp, image_dir, again[1], cfg.camera_model, params, cfg.max_features,
                                     cfg.threads, cfg.first_octave - 1, mask_dir=masks)
            else:
                extract_frames(cfg, tmp, image_dir, names, params, masks, scaled)
            if colmap.image_names_in_db(tmp) != names:
                raise StageError(f"{tmp}: images were imported out of frame order; sequential matching needs frame order")
            extra["extract_s"] = time.time() - t0
            atomic_write_text(meta, json.dumps(extra))
            tmp.replace(fdb)
            timing.update(extra)
        else:
            timing["reused"].append("extract")
            timing["masked_fraction"] = json.loads(meta.read_text()).get("masked_fraction") if meta.exists() else None
        if not mdb.exists():
            t0 = time.time()
            tmp = cache / f".matches-{fkey}-{mkey}.db.tmp"
            _remove_db(tmp)  # a killed run's database and its journal: SQLite would replay that journal on the copy
            shutil.copyfile(base or fdb, tmp)
            if base is None:
                colmap.clear_matches(tmp)
            todo = sorted(pairs - colmap.matched_pairs(tmp))
            info(f"  sfm: matching {len(todo)} frame pairs ...")
            colmap.match_pairs(tmp, todo, cfg.match_threads)
            timing["match_s"] = time.time() - t0
            tmp.replace(mdb)
        else:
            timing["reused"].append("match")
    for p in (fdb, mdb):
        p.touch()
    _evict(cache)
    return mdb, timing


def _evict(cache: Path) -> None:
    """Keep the ``CACHE_KEEP`` newest feature and match databases (and their notes)."""
    for prefix in ("features-", "matches-"):
        dbs = sorted(cache.glob(f"{prefix}*.db"), key=lambda p: p.stat().st_mtime, reverse=True)
        for p in dbs[CACHE_KEEP:]:
            _remove_db(p)
            if prefix == "features-":
                remove(p.with_suffix(".json"))


def _images_digest(image_dir: Path, names: list[str]) -> str:
    """A checksum of the frames' bytes (features depend on the pixels, not on the flight data beside them)."""
    import hashlib

    h = hashlib.sha256()
    for n in names:
        h.update(n.encode())
        h.update(hashlib.sha256((image_dir / n).read_bytes()).digest())
    return h.hexdigest()


def _remove_db(path: Path) -> None:
    """Remove an SQLite database and the journal files beside it."""
    for p in (path, Path(f"{path}-wal"), Path(f"{path}-shm"), Path(f"{path}-journal")):
        remove(p)


def _digest(obj) -> str:
    import hashlib

    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def keyframe_step_for(cfg: Config, n: int) -> int:
    """The keyframe spacing for ``n`` frames: ``cfg.keyframe_step`` when set (>= 1), else the largest power of two
    that leaves at least ``cfg.min_keyframes`` keyframes and that the matcher pairs (frames ``2 ** (overlap - 1)``
    apart with ``quadratic_overlap``, ``overlap`` apart without)."""
    if cfg.keyframe_step != 0:
        return cfg.keyframe_step
    farthest = 2 ** (cfg.overlap - 1) if cfg.quadratic_overlap else cfg.overlap
    step = 1
    while 2 * step <= farthest and -(-n // (2 * step)) >= cfg.min_keyframes:
        step *= 2
    return step


def keyframes(names: list[str], step: int) -> list[str]:
    """Every ``step``-th frame from the first."""
    return list(names[::max(step, 1)])


def _map(cfg: Config, db: Path, image_dir: Path, maps: Path, subset: list[str], n_all: int, refine_focal: bool,
         init_pair: tuple[str, ...] = (), priors: dict[str, np.ndarray] | None = None) -> dict:
    """Incremental mapping of ``subset`` of the database's ``n_all`` frames (from ``init_pair`` when given), the
    models joined where the mapper broke the frames into overlapping ones (``Config.join_min_common_frames``;
    ``priors``: the frames' positions, ``_prior_positions``, for that join)."""
    from . import colmap

    remove(maps)
    bar = iter(progress(range(len(subset)), "sfm: mapping keyframes" if len(subset) < n_all else "sfm: registering frames"))
    next(bar, None)
    opt = map_options(cfg, refine_focal, tuple(subset) if len(subset) < n_all else (), init_pair)
    models = colmap.incremental_map(db, image_dir, maps, opt, on_image=lambda: next(bar, None))
    for _ in bar:
        pass
    return _joined(cfg, db, image_dir, maps, opt, len(subset), models, priors or {})


def _joined(cfg: Config, db: Path, image_dir: Path, maps: Path, opt, n: int, models: dict, priors: dict) -> dict:
    """``models`` with the overlapping ones joined and mapped on (``Config.join_min_common_frames``) where the
    largest leaves frames of the ``n`` out; as they are otherwise."""
    from dataclasses import replace

    from . import colmap

    rec, _ = colmap.largest(models)
    if (cfg.join_min_common_frames <= 0 or rec is None or len(models) < 2
            or rec.num_reg_images() >= cfg.keyframes_min_registered * n):
        return models
    joined = colmap.join_overlapping(models, cfg.join_min_common_frames)
    if joined[0].num_reg_images() <= rec.num_reg_images():
        return models
    colmap.write_model(joined[0], maps / "joined_start")
    sigma = prior_sigma(cfg)
    n_priors = colmap.set_pose_priors(db, priors, sigma)
    try:
        full = colmap.MapOptions()  # COLMAP's global adjustment
        on = colmap.incremental_map(db, image_dir, maps / "joined", replace(
            opt, prior_position=n_priors > 0, global_ba_iterations=full.global_ba_iterations,
            global_ba_refinements=full.global_ba_refinements,
            global_ba_function_tolerance=full.global_ba_function_tolerance), start_from=maps / "joined_start")
    finally:
        if not cfg.pose_priors:
            colmap.set_pose_priors(db, {}, sigma)  # the other mappings read none, as before
    out, _ = colmap.largest(on)
    if out is None or out.num_reg_images() <= rec.num_reg_images():
        return models
    info(f"  sfm: the mapper left {n - rec.num_reg_images()} of {n} frames out of its largest model: "
         f"{len(models) - len(joined) + 1} models joined on their shared frames and mapped on "
         f"({out.num_reg_images()} frames{', GPS as pose priors' if n_priors else ''})")
    return {0: out, **{k: r for k, r in joined.items() if k}}


def adjust_registered(cfg: Config, db: Path, rec, extra: dict, refined: bool) -> int:
    """The final adjustment of the frames registered to ``rec`` (``final_ba_iterations``); ``refined``: the focal
    length (and radial term) are refined. Returns the observations added."""
    from . import colmap

    return colmap.adjust_with_registered(db, rec, extra, cfg.final_ba_iterations, refined,
                                         refined and cfg.refine_distortion,
                                         max_observations=cfg.final_ba_max_observations)


def map_options(cfg: Config, refine_focal: bool, image_names: tuple[str, ...] = (), init_pair: tuple[str, ...] = ()):
    """The incremental mapper's options for these settings (``image_names``: map only these; ``init_pair``: start
    from these two)."""
    from . import colmap

    return colmap.MapOptions(
        image_names=image_names, init_pair=init_pair, threads=cfg.map_threads, refine_focal=refine_focal,
        refine_extra=refine_focal and cfg.refine_distortion, prior_position=cfg.pose_priors, seed=cfg.seed,
        global_ba_ratio=cfg.global_ba_ratio, init_min_tri_angle_deg=cfg.init_min_tri_angle_deg,
        global_ba_function_tolerance=cfg.global_ba_function_tolerance, global_ba_iterations=cfg.global_ba_iterations,
        global_ba_refinements=cfg.global_ba_refinements, ignore_redundant_points=cfg.ignore_redundant_points,
        local_ba_refinements=cfg.local_ba_refinements, local_ba_iterations=cfg.local_ba_iterations)


def prior_sigma(cfg: Config) -> np.ndarray:
    """The pose priors' standard deviations: east, north (``gps_sigma_m``) and altitude (``altitude_sigma_m``)."""
    return np.array([cfg.gps_sigma_m, cfg.gps_sigma_m, cfg.altitude_sigma_m])


def _prior_positions(frames: dict) -> dict[str, np.ndarray]:
    """Per frame with GPS and altitude its east, north, altitude in metres about the flight's mean position."""
    from .cloud import enu

    lat, lon, alt = (np.asarray(frames[k], float) for k in ("latitude", "longitude", "altitude_m"))
    ok = np.isfinite(lat) & np.isfinite(lon) & np.isfinite(alt)
    if not ok.any():
        return {}
    en = enu(lat, lon, float(np.mean(lat[ok])), float(np.mean(lon[ok])))
    return {n: np.r_[en[i], alt[i]] for i, n in enumerate(frames["image_name"]) if ok[i]}


def _tilt(models: dict) -> float:
    """``horizon_tilt`` of the largest of ``models`` (NaN for none)."""
    from . import colmap

    rec, _ = colmap.largest(models)
    return horizon_tilt(colmap.poses(rec)) if rec is not None else float("nan")


def horizon_tilt(ps: dict) -> float:
    """RMS angle (degrees) between the cameras' x axes and the one plane they fit best. A drone's gimbal keeps the
    horizon level, so every frame's x axis is horizontal and all of them lie in the ground's plane: a model whose
    x axes do not is bent (seq0 0.19, seq1 0.30, sweep variants 5102 and 5204 0.34 and 0.35 degrees; UAV123 truck4
    with the focal length and one radial term refined: 15.3). NaN for fewer than 3
    frames."""
    from aatrack_core.geometry import qvec_to_rotmat

    X = np.array([qvec_to_rotmat(r["qvec"])[0] for r in ps.values()])
    if len(X) < 3:
        return float("nan")
    up = np.linalg.svd(X, full_matrices=False)[2][-1]
    return float(np.degrees(np.sqrt(np.mean(np.arcsin(np.clip(X @ up, -1, 1)) ** 2))))


def _ranges(ix: list[int]) -> str:
    if not ix:
        return "none"
    out, start, prev = [], ix[0], ix[0]
    for i in ix[1:] + [None]:
        if i is not None and i == prev + 1:
            prev = i
            continue
        out.append(f"{start}" if start == prev else f"{start}-{prev}")
        if i is not None:
            start = prev = i
    return ", ".join(out)
