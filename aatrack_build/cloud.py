"""Stage ``cloud``: filter the SfM cloud, fit the ground plane, give the scene metric scale and a ground frame.

Order (SPEC §3): drop points seen inside detection boxes in most of their
observations (vehicles), points near any camera centre (threshold relative to
the flight height), then statistical outliers (10 neighbours, keep mean
neighbour distances inside d_avg ± σ_lim with σ_lim = k·std), fit the ground
plane with RANSAC (the lowest plane with support, inlier distance from the
points' triangulation noise). Then the local ground (``aatrack_core.ground``):
a smooth height field fitted to the points over that plane, the plane moved to
the field's mean (on relief the largest flat patch RANSAC finds is a hillside's
tangent), and the field fitted again in metres; points below it are dropped.
Metric scale: from camera height above the plane against the reported altitude;
without one from the GPS track's length; without either from the vehicles'
sizes (``scale``); heading and position from GPS where there is any (else the
ground frame's x axis is arbitrary and there is no geo-reference).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from aatrack_core import manifest as mf
from aatrack_core import schema
from aatrack_core.errors import StageError
from aatrack_core.geometry import qvec_to_rotmat, rotmat_to_qvec
from aatrack_core.ground import FLAT, Ground
from aatrack_core.ground import fit as fit_ground
from aatrack_core.layout import Layout
from aatrack_core.ui import info

CODE = ("aatrack_core.ground", "aatrack_build.colmap", "aatrack_build.vehicle_mask", "aatrack_build.scale", "aatrack_core.o3d")
EARTH_R = 6378137.0


@dataclass(frozen=True)
class Config:
    near_camera_frac: float = 0.25
    """Drop points closer to any camera centre than this fraction of the median flight height."""
    neighbours: int = 10
    """Statistical filter: neighbourhood size."""
    sigma_k: float = 2.5
    """Statistical filter: σ_lim = sigma_k · std of the mean neighbour distances."""
    ransac_threshold_frac: float = 0.006
    """RANSAC inlier distance as a fraction of the median flight height (0.15 m at 25 m) ..."""
    ransac_noise_k: float = 2.5
    """... or this many times the ground points' expected height noise, when that is larger: a point triangulated
    from cameras a baseline B apart at range Z errs by about Z² σ / (f B) along the ray (σ its reprojection
    error), so a hovering drone (B of a few metres at 55 m range) measures the ground to half a metre, an orbit
    to centimetres. The noise is the median over the points that lie low in the first fit ..."""
    ransac_max_threshold_m: float = 1.0
    """... but at most this many metres (at the flight log's altitude scale; without an altitude the distance is
    not capped): the depth stage calls a point higher than ``depth.Config.min_height_m`` (1 m) above the ground
    structure, so no such point may support the ground. A hover at 44 m (sweep_6501, 640 x 360, 746 points) had an
    inlier distance of 2.7 m from its noise: the slab took in the ground and the roofs and canopies 4-11 m up
    together, the lowest-plane test (points more than twice the distance under it) could not see the ground under
    the slab, and the plane settled 6 m up (scale 16 % off, 449 ground points dropped as below it). Within 1 m it
    is the ground (scale 0.4 % off)."""
    ransac_iterations: int = 2000
    max_below_fraction: float = 0.05
    """A plane with more of the points than this under it (by twice the inlier distance) is not the ground (see
    ``lowest_plane``): below the ground there is only triangulation noise."""
    below_ground_frac: float = 0.01
    """Points further below the plane than this fraction of the flight height are dropped."""
    min_inlier_ratio: float = 0.05
    """Fail when fewer points than this fraction support the ground plane (trees and buildings give most of the
    features of a built-up or wooded scene: 80-88 % of the points of two generated variants lay above 1 m)."""
    max_gps_residual_m: float = 15.0
    """Fail when camera centres and GPS disagree by more than this (RMS) after the fit."""
    vehicle_share: float = 0.5
    """A point observed inside detection boxes (dilated as for the SfM masks, ``vehicle_mask.Margin``) in more
    than this share of its observations is a vehicle the extraction masks missed (a box the detector did not give
    in some frames), not static structure. Half: the majority of the images that made the point say what it is;
    no rule depends on how long a point was in view."""
    min_gps_spread_m: float = 30.0
    """The GPS track gives the scale (when no altitude does) only when its positions spread this far (RMS about
    their mean): GPS errs by a few metres, so a shorter track's length is mostly that error."""
    max_vehicle_spread_pct: float = 25.0
    """... and only when their scales agree: the quartiles' half spread at most this percentage of the median. A
    class's vehicles differ in size by about ±10 %; on 26 generated sequences the spread was 3-9 %. Boxes that
    disagree by more fit a ground the vehicles are not on (on UAV123 truck4, one plane for a long road: ±1027 %)."""
    level_horizon: bool = True
    """Take the cameras' level horizon into the ground's normal: a drone's gimbal keeps each frame's x axis
    horizontal, so every x axis is perpendicular to up. Where the frames' headings vary (an orbit, a turning hover)
    that pins the normal in the directions the plane fit leaves loose (a hover's short baseline triangulates the
    ground metres deep); where they do not it adds nothing and the plane decides (see ``fuse_level_horizon``)."""
    horizon_roll_sigma_deg: float = 0.5
    """How level a gimbal holds the horizon (one sigma of each frame's roll), the weight of the x-axis constraint.
    Chosen on the sweep's tune half (even seeds) among 0.5, 1 and 2 degrees: ground-normal misses over 1 degree 1, 2
    and 2 of 12 there, and 0, 2 and 2 of 12 on the held-out half (without the constraint 3 and 3; worst 4.10 ->
    3.07 degrees, median of the 26 generated sequences 0.36 -> 0.28). The generator rolls its cameras by up to 1.4
    degrees."""
    max_cameras_below: float = 0.01
    """Fail when more than this fraction of the registered cameras lie below the ground plane: a camera under the
    ground means one plane does not describe the scene (or the model is bent)."""
    local_ground: bool = True
    """Fit a smooth height field to the ground on top of the plane (``aatrack_core.ground``): the plane is the
    ground frame's z = 0, the field the ground's height above it, so terrain that is not one plane (a long flight,
    a slope, a bent model) keeps its depth maps, tracks and filter on the ground. On a flat scene it fits a few
    centimetres of noise."""
    surface_cell_m: float = 10.0
    """Node spacing of the height field: the ground a vehicle drives on bends over tens of metres, and a node must
    see ground points around it (shorter cells follow hedges, kerbs and the noise of a few points)."""
    surface_bend: float = 0.01
    """How much the ground's slope may change from one cell to the next (one sigma of the prior on the field's
    second differences, ``aatrack_core.ground.fit``): a road's grade changes by a percent or so over ten metres.
    Each point weighs by its expected height error (``point_noise``), so a noisy cloud (a hover's) keeps to the
    plane. Chosen on the tune halves (even seeds) of the fourth sweep (5300, 5302, flat) and of the relief variants
    (5402; ``python -m bench.local_ground``) among 0.003, 0.01, 0.03 and 0.1: the height field's shape error
    summed over them 0.754, 0.768, 0.889 and 0.884 m; held out (5301, 5303 flat; 5403, 5509, 5511 on 2 m of
    relief) 1.109, 1.106, 1.136 and 1.225 m. 0.01 and not 0.003: the relief variant of the tune half followed
    better (0.040 against 0.047 m) and a percent per ten metres says what the terrain is. (A first version weighed
    every point alike, with a band starting at 3 m: on the flat fourth sweep it climbed into the canopies where
    ground points were few, 1.03 and 1.49 m of shape error on 5300 and 5301 against 0.63 and 0.14 m for the
    plane.)"""
    min_vehicle_boxes: int = 30
    """The vehicles' sizes give the scale (when no flight data does) only from at least this many boxes: one box's
    scale errs by about 5 % (the quartiles' spread on generated sequences), and the median of 30 by about 1 %."""
    seed: int = 0


def outputs(layout: Layout) -> list[Path]:
    return [layout.points, layout.points_ply, layout.ground_plane, layout.poses]


def fit_plane(xyz: np.ndarray, threshold: float, iterations: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    from aatrack_core.o3d import o3d

    o3d.utility.random.seed(seed)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    # probability 1: every iteration runs. Open3D's early stop depends on its threads' timing: with it, one cloud
    # stage of tiny in six (fresh processes, same inputs) gave another plane, and a rebuild other bytes
    plane, inl = pc.segment_plane(distance_threshold=threshold, ransac_n=3, num_iterations=iterations, probability=1.0)
    mask = np.zeros(len(xyz), bool)
    mask[np.asarray(inl, int)] = True
    # refine on the inliers by least squares
    P = xyz[mask]
    c = P.mean(0)
    n = np.linalg.svd(P - c, full_matrices=False)[2][-1]
    return np.r_[n, -n @ c], mask


def lowest_plane(xyz: np.ndarray, cams: np.ndarray, threshold: float, iterations: int, seed: int,
                 max_below: float, rounds: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """The ground: the lowest plane with support. RANSAC finds the plane with the most inliers, which in a wooded
    or built-up scene can be the canopies' or the roofs' layer (86 % of one variant's points lay above 1 m); a
    candidate with more than ``max_below`` of the points under it by more than twice the inlier distance is the
    top of something, and the search goes on among the points under it (on two generated variants the second or
    third candidate was the ground; the first lay 6-8 m up, in the canopies). Returns the plane (normal towards the
    cameras) and the inlier mask over ``xyz``."""
    cand = np.arange(len(xyz))
    for _ in range(rounds):
        plane, _ = fit_plane(xyz[cand], threshold, iterations, seed)
        if np.median(cams @ plane[:3] + plane[3]) < 0:
            plane = -plane
        h = xyz @ plane[:3] + plane[3]
        under = h < -2 * threshold
        if under.mean() <= max_below or under.sum() < 50:
            break
        cand = np.flatnonzero(h < -threshold)  # what lies under this candidate, its own inliers left out
    return plane, np.abs(h) <= threshold


def statistical_mask(xyz: np.ndarray, k: int, sigma_k: float) -> np.ndarray:
    """True for points whose mean distance to their k neighbours lies in d_avg ± sigma_k·std."""
    tree = cKDTree(xyz)
    d, _ = tree.query(xyz, k=k + 1)
    di = d[:, 1:].mean(1)
    lim = sigma_k * di.std()
    return np.abs(di - di.mean()) <= lim


def _relief(ground: Ground) -> list[float]:
    """The height field's 5th and 95th percentile heights above the plane (metres)."""
    return [float(np.percentile(ground.z, 5)), float(np.percentile(ground.z, 95))]


def enu(lat: np.ndarray, lon: np.ndarray, lat0: float, lon0: float) -> np.ndarray:
    """Local east/north metres from latitude/longitude (equirectangular; fine over a few km)."""
    return np.column_stack([np.deg2rad(lon - lon0) * EARTH_R * np.cos(np.deg2rad(lat0)), np.deg2rad(lat - lat0) * EARTH_R])


def run(cfg: Config, layout: Layout, m: mf.Manifest) -> Path:
    from . import colmap

    frames = schema.read_parquet(layout.frames, "frames").to_pydict()
    poses = schema.read_parquet(layout.poses_sfm, "poses").to_pydict()
    rec = colmap.read_model(layout.sfm / "model")
    pts = colmap.points(rec)
    xyz = pts["xyz"]
    reg = np.array(poses["registered"])
    C = np.array(poses["centre"])[reg]
    if len(xyz) < 50:
        raise StageError(f"{layout.sfm / 'model'}: only {len(xyz)} 3D points; too few to fit a ground plane")

    # a first plane to know the flight height in model units
    scene_size = np.median(np.linalg.norm(xyz - np.median(xyz, 0), axis=1))
    plane0, _ = lowest_plane(xyz, C, 0.01 * scene_size, cfg.ransac_iterations, cfg.seed, cfg.max_below_fraction)
    h0 = np.abs(C @ plane0[:3] + plane0[3])
    h_med = float(np.median(h0))

    obs = colmap.observations(rec, pts["point_id"])
    index = {n: i for i, n in enumerate(frames["image_name"])}
    obs["frame"] = np.array([index[n] for n in obs["image_name"]], int)
    status = np.array(["kept"] * len(xyz), dtype=object)
    status[_in_vehicle_boxes(obs, len(xyz), frames, layout, cfg)] = "vehicle"
    dcam, _ = cKDTree(C).query(xyz)
    status[(status == "kept") & (dcam < cfg.near_camera_frac * h_med)] = "near_camera"
    live = status == "kept"
    st = statistical_mask(xyz[live], cfg.neighbours, cfg.sigma_k)
    idx = np.flatnonzero(live)
    status[idx[~st]] = "statistical"
    live = status == "kept"
    noise = point_noise(obs, pts, poses, xyz)
    low = np.isfinite(noise) & (np.abs(xyz @ plane0[:3] + plane0[3]) < 0.1 * h_med)
    alt = np.array(frames["altitude_m"], float)[reg]
    threshold = inlier_distance(cfg, h_med, noise[low], _altitude_scale(alt, h0))
    plane, inl_live = lowest_plane(xyz[live], C, threshold, cfg.ransac_iterations, cfg.seed, cfg.max_below_fraction)
    use = inl_live & np.isfinite(noise[live])
    if use.sum() >= 10:
        p2 = refine_weighted(xyz[live][use], noise[live][use])
        plane = p2 if p2[:3] @ plane[:3] > 0 else -p2
    tilt_sigma = 0.0
    if cfg.local_ground and live.sum() >= 10:
        # the plane RANSAC finds is the largest flat patch; on relief that is a hillside's tangent, tilted and off
        # the mean height: the ground frame's z = 0 is re-levelled to the mean plane of the whole ground
        s0 = _altitude_scale(alt, C @ plane[:3] + plane[3])
        s0 = s0 if np.isfinite(s0) else 30.0 / h_med
        plane, sup, tilt_sigma = level_with_ground(plane, xyz[live], noise[live], s0, threshold, cfg)
        use = sup & np.isfinite(noise[live])
    if cfg.level_horizon and use.sum() >= 10:
        plane = fuse_level_horizon(plane, xyz[live][use], noise[live][use], poses, cfg.horizon_roll_sigma_deg,
                                   tilt_sigma)
    inlier = np.zeros(len(xyz), bool)
    inlier[np.flatnonzero(live)[inl_live]] = True
    ratio = float(inl_live.mean())
    height_sfm = xyz @ plane[:3] + plane[3]
    if ratio < cfg.min_inlier_ratio and not cfg.local_ground:
        raise StageError(f"ground plane fits badly: {100 * ratio:.1f} % of {int(live.sum())} points are inliers "
                         f"(< {100 * cfg.min_inlier_ratio:.0f} %); the scene may not be flat or the cloud is noisy. "
                         f"Try a larger ransac_threshold_frac (now {cfg.ransac_threshold_frac}).")

    # ground frame: z = plane normal
    B, p0 = plane_basis(plane)  # sfm -> plane coordinates (right-handed, z up), a point on the plane

    # metric scale: reported altitude vs height above the plane, else the GPS track, else the vehicles' sizes
    hc = C @ plane[:3] + plane[3]
    if (hc <= 0).mean() > cfg.max_cameras_below:
        raise StageError(f"{int((hc <= 0).sum())} of {len(hc)} cameras lie below the ground plane (heights "
                         f"{np.percentile(hc, 5) / h_med:+.2f} to {np.percentile(hc, 95) / h_med:+.2f} of the median, "
                         f"5th-95th percentile; plane inliers {100 * ratio:.1f} %): one plane does not describe this "
                         f"ground, or the model is bent (sfm/report.json: the focal length, and horizon_tilt_rms_deg, a "
                         f"degree or less for a level gimbal camera)")
    good = np.isfinite(alt) & (alt > 1.0) & (hc > 0)
    s_alt = _altitude_scale(alt, hc)
    alt_res = float(np.sqrt(np.mean((s_alt * hc[good] - alt[good]) ** 2))) if good.sum() >= 3 else float("nan")
    s_guess = s_alt if np.isfinite(s_alt) else 30.0 / h_med
    ground_model = FLAT
    if cfg.local_ground and live.sum() >= 10:  # the vehicles stand on the local ground (model units)
        g0, _ = fit_ground(s_guess * (xyz[live] - p0) @ B.T, cfg.surface_cell_m, s_guess * threshold,
                           cfg.surface_bend, s_guess * noise[live])
        ground_model = Ground(g0.x0 / s_guess, g0.y0 / s_guess, g0.cell / s_guess, g0.z / s_guess)
    veh = _vehicle_scale(layout, frames, poses, B, p0, s_guess, ground_model)
    lat, lon = np.array(frames["latitude"], float)[reg], np.array(frames["longitude"], float)[reg]
    has_gps = np.isfinite(lat) & np.isfinite(lon)
    uv1 = (C - p0) @ B[:2].T  # camera positions on the plane, model units
    R2, t2, scale_gps, gps_res, geo = np.eye(2), np.zeros(2), float("nan"), float("nan"), None
    if has_gps.sum() >= 3:
        lat0, lon0 = float(np.mean(lat[has_gps])), float(np.mean(lon[has_gps]))
        g = enu(lat[has_gps], lon[has_gps], lat0, lon0)
        a, b = uv1[has_gps] - uv1[has_gps].mean(0), g - g.mean(0)
        U, S_, Vt = np.linalg.svd(b.T @ a)
        D = np.diag([1.0, np.sign(np.linalg.det(U @ Vt))])
        R2 = U @ D @ Vt
        if np.linalg.det(R2) < 0:
            raise StageError("camera path and GPS track have opposite handedness; the model is mirrored")
        if np.sqrt((b ** 2).sum(1).mean()) >= cfg.min_gps_spread_m:
            scale_gps = float((S_ @ np.diag(D)) / (a ** 2).sum())
        geo = {"latitude": lat0, "longitude": lon0}
    if np.isfinite(s_alt):
        s, source = s_alt, "altitude"
    elif np.isfinite(scale_gps):
        s, source = scale_gps, "gps"
    elif veh["boxes"] >= cfg.min_vehicle_boxes:
        if not veh["iqr_pct"] <= cfg.max_vehicle_spread_pct:
            raise StageError(f"the vehicles' sizes give no consistent scale: their {veh['boxes']} boxes' scales "
                             f"spread ±{veh['iqr_pct']:.0f} % (quartiles; > {cfg.max_vehicle_spread_pct:g} %): the "
                             f"vehicles are not on the fitted ground; give a flight log with altitude")
        s, source = veh["scale"], "vehicles"
    else:
        raise StageError(f"{layout.frames}: nothing gives the scene metric scale: no altitude, a GPS track shorter "
                         f"than {cfg.min_gps_spread_m:g} m, and {veh['boxes']} usable vehicle boxes (need "
                         f"{cfg.min_vehicle_boxes}); give a flight log or detections of cars")
    uv = s * uv1
    if geo is not None:
        t2 = g.mean(0) - R2 @ uv[has_gps].mean(0)
        gps_res = float(np.sqrt(np.mean(((uv[has_gps] @ R2.T + t2) - g) ** 2) * 2))
        if gps_res > cfg.max_gps_residual_m:
            raise StageError(f"camera centres and GPS disagree by {gps_res:.1f} m RMS after the fit "
                             f"(> {cfg.max_gps_residual_m} m): wrong frames, a broken model, or bad GPS")
    else:
        t2 = -uv.mean(0)  # no geo-reference: the origin under the path's middle
    R3 = np.eye(3)
    R3[:2, :2] = R2
    R = R3 @ B
    t = -s * R @ p0 + np.r_[t2, 0.0]
    sim3 = np.eye(4)
    sim3[:3, :3] = s * R
    sim3[:3, 3] = t
    xyz_g = s * xyz @ R.T + t
    ground = FLAT
    if cfg.local_ground and live.sum() >= 10:
        ground, _ = fit_ground(xyz_g[live], cfg.surface_cell_m, s * threshold, cfg.surface_bend, s * noise[live])
    height_m = ground.above(xyz_g)
    if cfg.local_ground:  # the ground's support is the points on the height field
        inlier = live & (np.abs(height_m) <= s * threshold)
        ratio = float(inlier[live].mean())
        height_sfm = height_m / s
        if ratio < cfg.min_inlier_ratio:
            raise StageError(f"the ground fits badly: {100 * ratio:.1f} % of {int(live.sum())} points lie on it "
                             f"(< {100 * cfg.min_inlier_ratio:.0f} %; the local ground, within "
                             f"{s * threshold:.2f} m of a {cfg.surface_cell_m:g} m height field); the cloud is noisy "
                             f"or the ground is not in view")
    status[live & (height_m < -cfg.below_ground_frac * s * h_med)] = "below_ground"
    counts = {k: int((status == k).sum()) for k in ("kept", "vehicle", "near_camera", "statistical", "below_ground")}

    schema.write_parquet({
        "point_id": pts["point_id"], "xyz_sfm": xyz, "xyz": xyz_g, "height_m": height_m,
        "rgb": pts["rgb"].astype(np.int16), "error": pts["error"], "track_length": pts["track_length"],
        "status": list(status), "ground_inlier": inlier, "frame_span": pts["frame_span"],
    }, "points", layout.points)
    _write_ply(xyz_g[status == "kept"], pts["rgb"][status == "kept"], layout.points_ply)

    # poses in the ground frame
    q, tv, cen = [], [], []
    for r, qq, tt in zip(poses["registered"], poses["qvec"], poses["tvec"]):
        if not r:
            q.append([np.nan] * 4), tv.append([np.nan] * 3), cen.append([np.nan] * 3)
            continue
        Rc = qvec_to_rotmat(qq) @ R.T
        tc = s * np.asarray(tt) - Rc @ t
        q.append(rotmat_to_qvec(Rc)), tv.append(tc), cen.append(-Rc.T @ tc)
    out = dict(poses)
    out.update(qvec=np.array(q), tvec=np.array(tv), centre=np.array(cen))
    schema.write_parquet(out, "poses", layout.poses)
    schema.write_json({
        "plane_sfm": list(map(float, plane)), "inlier_ratio": ratio, "ransac_threshold_m": float(s * threshold),
        "inlier_rms_m": float(s * np.sqrt(np.mean(height_sfm[inlier] ** 2))),
        "scale": s, "scale_gps": scale_gps, "scale_altitude": s_alt, "scale_vehicles": veh,
        "scale_source": source, "R": R.tolist(), "t": t.tolist(), "sim3": sim3.tolist(), "geo_reference": geo,
        "gps_residual_rms_m": gps_res, "altitude_residual_rms_m": alt_res, "counts": counts,
        "ground_surface": ground.to_json(), "ground_relief_m": _relief(ground),
    }, "ground_plane", layout.ground_plane)
    info(f"  points kept {counts['kept']}, vehicle {counts['vehicle']}, near camera {counts['near_camera']}, "
         f"statistical {counts['statistical']}, below ground {counts['below_ground']}; plane inliers {100 * ratio:.1f} %; "
         f"ground relief {_relief(ground)[0]:+.2f} to {_relief(ground)[1]:+.2f} m; scale {s:.4f} m/unit "
         f"from {source} (GPS {scale_gps:.4f}, vehicles {veh['scale']:.4f} from {veh['boxes']} boxes, quartiles "
         f"±{veh['iqr_pct']:.1f} %); GPS residual {gps_res:.2f} m")
    return layout.ground_plane


def inlier_distance(cfg: Config, h_med: float, low_noise: np.ndarray, scale: float) -> float:
    """The ground's inlier distance (model units): ``ransac_threshold_frac`` of the flight height ``h_med``, or
    ``ransac_noise_k`` times the median expected noise of the points that lie low (``low_noise``, at least 10 of
    them) when that is larger, at most ``ransac_max_threshold_m`` where ``scale`` (metres per model unit, NaN
    when unknown) is known."""
    d = max(cfg.ransac_threshold_frac * h_med,
            cfg.ransac_noise_k * float(np.median(low_noise)) if len(low_noise) >= 10 else 0.0)
    return min(d, cfg.ransac_max_threshold_m / scale) if np.isfinite(scale) and scale > 0 else d


def _altitude_scale(alt: np.ndarray, heights: np.ndarray) -> float:
    """Metres per model unit from the flight log's altitudes and the cameras' heights above a plane (model units):
    the median ratio over the frames with both (NaN with fewer than 3)."""
    ok = np.isfinite(alt) & (alt > 1.0) & (heights > 0)
    return float(np.median(alt[ok] / heights[ok])) if ok.sum() >= 3 else float("nan")


def point_noise(obs: dict, pts: dict, poses: dict, xyz: np.ndarray) -> np.ndarray:
    """Expected error (model units) of every point along its rays: Z² σ / (f B), B the distance between the first
    and the last camera that see it, Z its range from them, σ its reprojection error (at least 0.3 px).
    ``obs``: the points' observations (``colmap.observations`` with each one's frame index)."""
    reg = np.array(poses["registered"])
    C = np.array(poses["centre"])
    f = float(np.nanmedian(np.array(poses["fx"], float)))
    fr = obs["frame"]
    first = np.full(len(xyz), np.iinfo(np.int64).max)
    last = np.full(len(xyz), -1)
    np.minimum.at(first, obs["row"], fr)
    np.maximum.at(last, obs["row"], fr)
    ok = (last >= 0) & reg[np.clip(first, 0, len(reg) - 1)] & reg[np.clip(last, 0, len(reg) - 1)]
    out = np.full(len(xyz), np.inf)
    a, b = first[ok], last[ok]
    B = np.linalg.norm(C[b] - C[a], axis=1)
    Z = 0.5 * (np.linalg.norm(xyz[ok] - C[a], axis=1) + np.linalg.norm(xyz[ok] - C[b], axis=1))
    out[ok] = Z ** 2 * np.maximum(pts["error"][ok], 0.3) / (f * np.maximum(B, 1e-9))
    return out


def plane_basis(plane: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows e1, e2, n (SfM -> plane coordinates, right-handed, z along the normal) and a point on the plane."""
    n = plane[:3]
    e1 = np.cross([0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0], n)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(n, e1), n]), -plane[3] * n


def level_with_ground(plane: np.ndarray, xyz: np.ndarray, noise: np.ndarray, s0: float, threshold: float,
                      cfg: Config) -> tuple[np.ndarray, np.ndarray, float]:
    """The plane moved to the mean of the local ground, the points that lie on that ground, and how far the
    ground's own tilt is from level (radians, one sigma).

    The height field is fitted over the plane (at the provisional scale s0, metres per model unit: the
    altitude's, else a guess; it sets only the field's cell and band), and the new plane is the least-squares
    plane through its nodes that have ground points near them: each area of ground counts once, however many
    features it gave. On flat ground the nodes lie within noise of the old plane and it barely moves. A mean plane
    through relief of spread σ_h (the nodes about the plane) over an extent L (their RMS distance from their
    centre) is tilted from level by up to about σ_h / L: relief as long as the area seen shows as a slope, and
    nothing in the points says which way is level (the cameras' horizon does, ``fuse_level_horizon``)."""
    B, p0 = plane_basis(plane)
    P = s0 * (xyz - p0) @ B.T
    g, support = fit_ground(P, cfg.surface_cell_m, s0 * threshold, cfg.surface_bend, s0 * noise)
    if support.sum() < 10:
        return plane, support, 0.0
    ny, nx = g.z.shape
    i = np.clip(np.rint((P[support, 0] - g.x0) / g.cell).astype(int), 0, nx - 1)
    j = np.clip(np.rint((P[support, 1] - g.y0) / g.cell).astype(int), 0, ny - 1)
    seen = np.zeros(g.z.shape, bool)
    seen[j, i] = True
    jj, ii = np.nonzero(seen)
    if len(jj) < 3:
        return plane, support, 0.0
    A = np.column_stack([g.x0 + g.cell * ii, g.y0 + g.cell * jj, np.ones(len(ii))])
    a, b, c = np.linalg.lstsq(A, g.z[jj, ii], rcond=None)[0]
    sigma_h = float(np.std(g.z[jj, ii] - A @ np.array([a, b, c])))
    extent = float(np.sqrt(np.mean(np.sum((A[:, :2] - A[:, :2].mean(0)) ** 2, axis=1))))
    # z = a x + b y + c in plane coordinates, Y = s0 B (X - p0): the same plane in the SfM frame
    n_p = np.array([-a, -b, 1.0])
    n_sfm = B.T @ n_p
    d_sfm = -c / s0 - n_sfm @ p0
    k = np.linalg.norm(n_sfm)
    return np.r_[n_sfm / k, d_sfm / k], support, sigma_h / max(extent, g.cell)


def fuse_level_horizon(plane: np.ndarray, xyz: np.ndarray, noise: np.ndarray, poses: dict,
                       roll_sigma_deg: float, tilt_sigma: float = 0.0) -> np.ndarray:
    """The ground plane with its normal fused with the cameras' level horizon.

    Each registered frame's x axis x_i is perpendicular to up up to its roll, so it contributes x_i x_iᵀ / σ² to
    the normal's information; the plane's inliers contribute their spread across the normal weighted by
    1 / noise² (the least-squares plane's information about its tilt). The fused normal minimises the sum of
    both quadratic forms over tilts of the plane's normal, and the plane keeps its point (the inliers' weighted
    centroid). ``tilt_sigma`` (radians): how far the ground itself may be from level whatever the points say
    (relief, ``level_with_ground``); it adds to the points' uncertainty about the tilt."""
    n = plane[:3] / np.linalg.norm(plane[:3])
    w = 1.0 / np.maximum(noise, 1e-9) ** 2
    c = (w[:, None] * xyz).sum(0) / w.sum()
    T = np.linalg.svd(np.eye(3) - np.outer(n, n))[0][:, :2]  # the plane's tangent directions
    D = (xyz - c) @ T
    A_plane = (w[:, None] * D).T @ D  # information about the normal's tilt, in the tangent basis
    if tilt_sigma > 0:
        A_plane = np.linalg.inv(np.linalg.inv(A_plane) + tilt_sigma ** 2 * np.eye(2))
    X = np.array([qvec_to_rotmat(q)[0] for q, r in zip(poses["qvec"], poses["registered"]) if r])
    A_horizon = X.T @ X / np.radians(roll_sigma_deg) ** 2
    # u = n + T d minimises d' A_plane d + (n + T d)' A_horizon (n + T d)
    d = np.linalg.solve(A_plane + T.T @ A_horizon @ T, -T.T @ A_horizon @ n)
    u = n + T @ d
    u /= np.linalg.norm(u)
    return np.r_[u, -u @ c]


def refine_weighted(xyz: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """Least-squares plane through points weighted by 1 / noise² (a hover's well-triangulated points count most)."""
    w = 1.0 / np.maximum(noise, 1e-9) ** 2
    w = w / w.sum()
    c = (w[:, None] * xyz).sum(0)
    n = np.linalg.svd(np.sqrt(w)[:, None] * (xyz - c), full_matrices=False)[2][-1]
    return np.r_[n, -n @ c]


def _in_vehicle_boxes(obs: dict, n_points: int, frames: dict, layout: Layout, cfg: Config) -> np.ndarray:
    """True for points seen inside dilated detection boxes in more than ``cfg.vehicle_share`` of their observations."""
    from . import vehicle_mask

    W, H = frames["width"][0], frames["height"][0]
    boxes = vehicle_mask.boxes_by_frame(layout.detections, len(frames["frame"]), vehicle_mask.Margin(), W, H)
    hit = vehicle_mask.inside(boxes, obs["frame"], obs["xy"])
    return vehicle_mask.share_inside(obs["row"], hit, n_points) > cfg.vehicle_share


def _vehicle_scale(layout: Layout, frames: dict, poses: dict, B: np.ndarray, p0: np.ndarray, s_guess: float,
                   ground: Ground = FLAT) -> dict:
    """The scale the vehicle boxes give (``scale.fit_boxes`` in plane coordinates, model units, the vehicles on
    ``ground``), summarised."""
    from aatrack_core.geometry import intrinsics_matrix

    from . import scale

    cams = []
    for r, q, tt, fx, fy, cx, cy in zip(poses["registered"], poses["qvec"], poses["tvec"], poses["fx"], poses["fy"],
                                        poses["cx"], poses["cy"]):
        if not r:
            cams.append(None)
            continue
        Ri = qvec_to_rotmat(q)
        cams.append((intrinsics_matrix(fx, fy, cx, cy), Ri @ B.T, Ri @ p0 + np.asarray(tt)))
    det = schema.read_parquet(layout.detections, "detections", columns=["frame", "class_id", "x", "y", "w", "h"]).to_pydict()
    return scale.summary(scale.fit_boxes(cams, det, frames["width"][0], frames["height"][0], 1.0 / s_guess,
                                         ground=ground))


def _write_ply(xyz: np.ndarray, rgb: np.ndarray, path: Path) -> None:
    import trimesh

    from aatrack_core.fsutil import tmp_name

    tmp = tmp_name(path)
    trimesh.PointCloud(xyz, colors=np.c_[rgb, np.full(len(rgb), 255, np.uint8)]).export(str(tmp), file_type="ply")
    tmp.replace(path)
