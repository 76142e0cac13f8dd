"""The ground plane under a canopy layer and under a noisy hover's structure, and the moving rule against a parked
car's jittered boxes."""

from __future__ import annotations

import dataclasses

import numpy as np

from aatrack_build import cloud, tracks


def test_the_ground_is_the_lowest_plane_with_support_not_the_canopy_layer():
    rng = np.random.default_rng(0)
    ground = np.column_stack([rng.uniform(-40, 40, (300, 2)), rng.normal(0, 0.1, 300)])
    canopy = np.column_stack([rng.uniform(-40, 40, (1700, 2)), rng.normal(6.0, 0.15, 1700)])  # a wooded scene
    xyz = np.vstack([ground, canopy])
    cams = np.array([[0.0, 0.0, 40.0], [10.0, 0.0, 40.0]])
    best, _ = cloud.fit_plane(xyz, 0.4, 2000, 0)
    assert abs(abs(best[3]) - 6.0) < 0.5  # RANSAC's best plane is the canopies'
    plane, inl = cloud.lowest_plane(xyz, cams, 0.4, 2000, 0, max_below=0.05)
    assert plane[2] > 0.999 and abs(plane[3]) < 0.1
    assert inl[:300].mean() > 0.95 and inl[300:].mean() < 0.01


def test_a_noisy_hover_keeps_its_ground_band_under_the_structure():
    """A hover's cloud (sweep_6501's shape, in metres): ground triangulated to 0.6 m, structure from 1.5 m up (low
    roofs, canopy edges) and more of it. Its noise alone gives a 2.7 m inlier distance, and that slab takes in
    structure as ground (on sweep_6501 the plane then settled 6 m up). Capped at 1 m, the depth stage's structure
    height, no point above 1 m supports the ground."""
    rng = np.random.default_rng(3)
    ground = np.column_stack([rng.uniform(-30, 30, (240, 2)), rng.normal(0, 0.6, 240)])
    roofs = np.column_stack([rng.uniform(-30, 30, (480, 2)), rng.uniform(1.5, 11.0, 480)])
    xyz = np.vstack([ground, roofs])
    cams = np.array([[0.0, 0.0, 44.0], [2.0, 0.0, 44.0], [0.0, 2.0, 44.0]])
    cfg = cloud.Config()
    low_noise = np.full(200, 1.08)  # the expected noise of the low points: 2.5 x 1.08 = 2.7 m
    uncapped = cloud.inlier_distance(cfg, 44.0, low_noise, float("nan"))  # no altitude: no metres, no cap
    assert abs(uncapped - 2.7) < 1e-9
    _, inl = cloud.lowest_plane(xyz, cams, uncapped, 2000, 0, max_below=cfg.max_below_fraction)
    assert inl[240:].sum() > 50  # structure taken for ground
    capped = cloud.inlier_distance(cfg, 44.0, low_noise, 1.0)
    assert capped == cfg.ransac_max_threshold_m == 1.0
    assert cloud.inlier_distance(cfg, 44.0, low_noise, 0.5) == 2.0  # 1 m is 2 units at 0.5 m a unit
    plane, inl = cloud.lowest_plane(xyz, cams, capped, 2000, 0, max_below=cfg.max_below_fraction)
    assert plane[2] > 0.999 and abs(plane[3]) < 0.2
    assert not np.any(inl & (xyz[:, 2] > 1.2)) and inl[:240].mean() > 0.85
    # a quiet cloud's distance is its own, under the cap
    assert abs(cloud.inlier_distance(cfg, 44.0, np.full(200, 0.2), 1.0) - 0.5) < 1e-9


def test_weighted_refinement_trusts_the_well_triangulated_points():
    rng = np.random.default_rng(1)
    good = np.column_stack([rng.uniform(-20, 20, (50, 2)), rng.normal(0, 0.02, 50)])
    bad = np.column_stack([rng.uniform(-20, 20, (200, 2)), np.zeros(200)])
    bad[:, 2] = 0.05 * bad[:, 0] + rng.normal(0, 0.5, 200)  # noisy points, tilted by a bias
    plane = cloud.refine_weighted(np.vstack([good, bad]), np.r_[np.full(50, 0.02), np.full(200, 0.5)])
    assert np.rad2deg(np.arccos(abs(plane[2]))) < 0.5


def _level_cameras(yaws_deg, roll_deg=0.0, pitch_deg=60.0):
    """Poses (qvec) of cameras looking down at pitch below the horizon, their x axes level but for roll."""
    from aatrack_core.geometry import rotmat_to_qvec

    q = []
    p, r = np.radians(pitch_deg), np.radians(roll_deg)
    for y in np.radians(yaws_deg):
        f = np.array([np.cos(y), np.sin(y), 0.0])
        x = np.array([np.sin(y), -np.cos(y), 0.0])
        z = np.cos(p) * f - np.sin(p) * np.array([0.0, 0.0, 1.0])
        yy = np.cross(z, x)
        x, yy = np.cos(r) * x + np.sin(r) * yy, -np.sin(r) * x + np.cos(r) * yy
        q.append(rotmat_to_qvec(np.stack([x, yy, z])))  # world -> camera: rows are the camera's axes
    return {"qvec": q, "registered": [True] * len(q)}


def test_the_level_horizon_pins_a_hovering_drone_s_ground_normal():
    """A hover's ground points are triangulated metres deep: their plane tilts by degrees. Cameras turning through
    90 degrees with level horizons (roll 0.3 degrees) pin up; cameras that keep one heading pin only the tilt
    about the axis they look along, and the tilt about their x axis stays the plane's."""
    rng = np.random.default_rng(3)
    xy = rng.uniform(-20, 20, (400, 2))
    xyz = np.c_[xy, 0.05 * xy[:, 0] + rng.normal(0, 0.5, 400)]  # a plane tilted 2.9 degrees about y, and noise
    noise = np.full(400, 3.0)  # what the points' rays say of their depth: a hover's short baseline
    plane = cloud.refine_weighted(xyz, noise)
    plane = plane if plane[2] > 0 else -plane
    tilt = lambda p: np.degrees(np.arccos(abs(p[2]) / np.linalg.norm(p[:3])))
    assert tilt(plane) > 2.0
    turning = _level_cameras(np.linspace(0, 90, 40), roll_deg=0.3)
    fused = cloud.fuse_level_horizon(plane, xyz, noise, turning, 0.5)
    assert tilt(fused) < 0.5
    across = _level_cameras(np.full(40, 90.0))  # x axes along world x: the tilt about y is seen
    assert tilt(cloud.fuse_level_horizon(plane, xyz, noise, across, 0.5)) < 0.5
    along = _level_cameras(np.zeros(40))  # x axes along world y: the tilt about y is not seen
    assert abs(tilt(cloud.fuse_level_horizon(plane, xyz, noise, along, 0.5)) - tilt(plane)) < 0.2


def test_a_parked_cars_jittered_boxes_do_not_make_it_move():
    cfg = tracks.Config()
    rng = np.random.default_rng(2)
    fr = np.arange(60)
    parked = rng.normal(0, 0.12, (60, 2))  # a box centre's jitter, cast to the ground: about a tenth of a metre
    old = np.percentile(np.linalg.norm(np.diff(parked, axis=0), axis=1) * 5.0, 75)
    assert old > cfg.moving_min_speed_ms  # frame to frame, the jitter alone reads as moving
    extent, sp = tracks.ground_motion(fr, parked, 5.0, cfg)
    assert np.percentile(sp, 75) < 0.3 * cfg.moving_min_speed_ms and extent < cfg.moving_min_extent_m
    moving = parked + np.column_stack([fr * 3.0 / 5.0, np.zeros(60)])  # 3 m/s
    extent, sp = tracks.ground_motion(fr, moving, 5.0, cfg)
    assert abs(np.median(sp) - 3.0) < 0.3 and extent > 30
    # a car that waits most of the time and drives for two seconds still reads as moving where it drives
    stop_go = parked.copy()
    stop_go[40:50, 0] += np.arange(10) * 0.8
    stop_go[50:, 0] += 8.0
    _, sp = tracks.ground_motion(fr, stop_go, 5.0, cfg)
    assert sp.max() > 2.0


def _nadir_cams(n, step_m, W=960, H=540):
    """n nadir cameras 50 m up (10 px per metre), moving along x by step_m a frame."""
    return tracks.Cameras({"registered": [True] * n, "qvec": [[0.0, 1.0, 0.0, 0.0]] * n,
                           "tvec": [[-k * step_m, 0.0, 50.0] for k in range(n)],  # t = -R C, R = diag(1, -1, -1)
                           "fx": [500.0] * n, "fy": [500.0] * n, "cx": [W / 2] * n, "cy": [H / 2] * n})


def test_a_parked_car_leaving_the_frame_does_not_drift_with_its_cut_boxes():
    cfg = tracks.Config()
    W, H, n = 960, 540, 40
    cams = _nadir_cams(n, 1.5)  # a forward flight at 7.5 m/s
    car = np.array([-20.0, 0.0])  # parked, in view at first, then leaving across the left border
    det = {k: [] for k in ("frame", "x", "y", "w", "h")}
    for f in range(n):
        b, _ = cams.box_of(f, car, 0.0, (4.4, 1.8, 1.45))
        x0, y0, x1, y1 = max(b[0], 0), max(b[1], 0), min(b[0] + b[2], W), min(b[1] + b[3], H)
        if x1 - x0 < 12:
            break
        for k, v in zip(("frame", "x", "y", "w", "h"), (f, x0, y0, x1 - x0, y1 - y0)):
            det[k].append(v)
    fr = np.array(det["frame"])
    det["class_id"] = [1] * len(fr)
    cut = np.array(det["x"]) <= cfg.border_px
    assert cut.sum() >= 2 and (~cut).sum() >= 10  # the car is seen whole, then cut by the border
    uv = np.column_stack([np.array(det["x"]) + np.array(det["w"]) / 2, np.array(det["y"]) + np.array(det["h"]) / 2])
    det["_xy"] = np.vstack([cams.to_ground(int(f), uv[k:k + 1], tracks.centre_height(1, cfg))
                            for k, f in enumerate(fr)])
    plain = np.linalg.norm(det["_xy"] - det["_xy"][0], axis=1).max()
    whole = tracks.unclipped_positions([list(range(len(fr)))], det, cams, cfg, W, H)
    assert plain > 1.0  # the cut boxes' centres walk inwards with the visible part
    assert np.linalg.norm(whole - whole[0], axis=1).max() < 0.3
    extent, _ = tracks.ground_motion(fr, whole, 5.0, cfg)
    assert extent < 0.5 * cfg.moving_min_extent_m


def test_a_car_entering_the_view_in_the_last_frames_is_completed_from_its_class_box():
    cfg = tracks.Config()
    W, H, n = 960, 540, 12
    cams = _nadir_cams(n, 0.0)  # the image's left edge lies at x = -48 m
    det = {k: [] for k in ("frame", "x", "y", "w", "h")}
    truth = []
    for f in range(n):
        car = np.array([-50.0 + 0.4 * f, 0.0])  # 2 m/s along +x, entering across the left border
        b, _ = cams.box_of(f, car, 0.0, tracks.CLASS_DIMS[1])
        x1 = b[0] + b[2]
        if x1 < 12 or b[0] > 0:  # too little of it in view, or whole
            continue
        for k, v in zip(det, (f, 0.0, b[1], x1, b[3])):
            det[k].append(v)
        truth.append(car)
    det["class_id"] = [1] * len(det["frame"])
    fr = np.array(det["frame"])
    assert len(fr) >= 5 and all(x <= cfg.border_px for x in det["x"])  # never seen whole
    uv = np.column_stack([np.array(det["x"]) + np.array(det["w"]) / 2, np.array(det["y"]) + np.array(det["h"]) / 2])
    det["_xy"] = np.vstack([cams.to_ground(int(f), uv[k:k + 1], tracks.centre_height(1, cfg))
                            for k, f in enumerate(fr)])
    truth = np.array(truth)
    whole = tracks.unclipped_positions([list(range(len(fr)))], det, cams, cfg, W, H)
    assert np.abs(det["_xy"][:, 0] - truth[:, 0]).max() > 1.0  # the cut casts lag, by up to half a car
    assert np.abs(whole - truth).max() < 0.3
    plain = tracks.unclipped_positions([list(range(len(fr)))], det, cams, tracks.Config(unclip_class_size=False), W, H)
    assert np.array_equal(plain, det["_xy"])


def test_a_short_glimpse_of_a_passing_car_reads_its_whole_extent():
    cfg = tracks.Config()
    fr = np.arange(5)
    P = np.column_stack([fr * 1.2, np.zeros(5)])  # 6 m/s at 5 fps: 4.8 m in five detections
    extent, sp = tracks.ground_motion(fr, P, 5.0, cfg)
    assert extent > 0.7 * 4.8 and extent > cfg.moving_min_extent_m and np.percentile(sp, 75) > 0.7 * 6.0


def test_stitching_joins_a_car_that_drove_on_not_one_that_would_have_reversed():
    cfg = tracks.Config()
    fps = 5.0
    a = [(f, f * 1.0) for f in range(10)]  # 5 m/s along +x, last seen at x = 9 (frame 9)
    on = [(f, 9.0 + (f - 9) * 1.0) for f in range(20, 30)]  # reappears 11 frames later 11 m on, same heading
    back = [(f, 20.0 - (f - 20) * 1.0) for f in range(20, 30)]  # the same place and speed, driving towards it
    rows = a + on + back
    det = {"frame": [f for f, _ in rows], "class_id": [1] * len(rows)}
    xy = np.array([[x, 0.0] for _, x in rows])
    colour = np.zeros((len(rows), 3))
    ga, gon, gback = list(range(10)), list(range(10, 20)), list(range(20, 30))
    assert tracks.stitch([ga, gon], det, xy, colour, cfg, fps) == [ga + gon]
    # speed and colour would allow the second join: only the heading rules it out
    assert sorted(tracks.stitch([ga, gback], det, xy, colour, cfg, fps)) == [ga, gback]
    assert tracks.stitch([ga, gback], det, xy, colour, tracks.Config(stitch_max_turn_deg=180.0), fps) == [ga + gback]
    # a tracklet standing still has no heading to keep
    assert tracks._forward(np.array([-1.0, 0.0]), np.array([0.01, 0.0]), 0.05, cfg)


def _stitch_two(cfg, fps, a, b):
    """stitch() of two tracklets given as (time s, x m) lists: joined or not."""
    rows = a + b
    det = {"frame": [int(round(t * fps)) for t, _ in rows], "class_id": [1] * len(rows)}
    xy = np.array([[x, 0.0] for _, x in rows])
    ga, gb = list(range(len(a))), list(range(len(a), len(rows)))
    return tracks.stitch([ga, gb], det, xy, np.zeros((len(rows), 3)), cfg, fps) == [ga + gb]


def test_a_refused_join_names_the_rule_that_refused_it():
    cfg, fps = tracks.Config(), 5.0
    seen = [(k / fps, 7.0 * k / fps) for k in range(10)]  # 7 m/s, last seen at 1.8 s

    def cost(b):
        rows = seen + b
        det = {"frame": [int(round(t * fps)) for t, _ in rows], "class_id": [1] * len(rows)}
        xy = np.array([[x, 0.0] for _, x in rows])
        ends = [tracks.tracklet_ends(g, det, xy, np.zeros((len(rows), 3)), cfg, fps)
                for g in (list(range(len(seen))), list(range(len(seen), len(rows))))]
        return tracks.join_cost(ends[0], ends[1], cfg, fps)

    on = lambda t0, v: [(t0 + k / fps, 12.6 + v * (t0 - 1.8) + 7.0 * k / fps) for k in range(5)]  # noqa: E731
    c, why = cost(on(3.4, 7.0))  # 1.6 s hidden at its own speed
    assert c is not None and why == ""
    assert cost(on(3.4, 11.0)) == (None, "speed")
    assert cost(on(1.8 + 1.5 * cfg.stitch_max_s, 7.0)) == (None, "gap")
    assert cost([(3.4 + k / fps, 20.0 - 7.0 * k / fps) for k in range(5)]) == (None, "heading")  # driving back
    assert cost(on(1.0, 7.0)) == (None, "overlap")


def test_stitching_tests_the_gap_speed_against_both_ends_not_their_mean():
    cfg = tracks.Config()
    fps = 5.0
    seen = [(k / fps, 7.0 * k / fps) for k in range(10)]  # 7 m/s, last seen at 1.8 s
    # two frames 1.6 s on, 7.7 m/s needed across the gap, their own apparent speed 2 m/s (the boxes' jitter):
    # against the mean end speed (4.5 m/s) the gap is 3.2 m/s too fast; between the end speeds it fits
    x0 = 7.0 * 1.8 + 7.7 * 1.6
    assert _stitch_two(cfg, fps, seen, [(3.4, x0), (3.6, x0 + 0.4)])
    # a gap needing 11 m/s is more than the slack above the faster end: not the same car
    x1 = 7.0 * 1.8 + 11.0 * 1.6
    assert not _stitch_two(cfg, fps, seen, [(3.4, x1), (3.6, x1 + 0.4)])


def test_stitching_does_not_join_two_vehicles_standing_in_different_places():
    cfg = tracks.Config()
    fps = 5.0
    standing = [(k / fps, 0.02 * (k % 3)) for k in range(25)]  # 5 s at rest, jittering by centimetres
    later = lambda x: [(8.0 + k / fps, x + 0.02 * (k % 3)) for k in range(25)]  # noqa: E731 - seen again at rest
    # 3 s later, 0.5 m on: the same car, still waiting (a tree hid it)
    assert _stitch_two(cfg, fps, standing, later(0.5))
    # 3 s later, 6 m on (2 m/s across the gap, inside the speed slack): a parked car and a waiting one
    assert not _stitch_two(cfg, fps, standing, later(6.0))
    # the same gap where the second one drives off: a car that crept on while hidden
    assert _stitch_two(cfg, fps, standing, [(8.0 + k / fps, 6.0 + 1.5 * k / fps) for k in range(25)])


def test_a_parked_car_hidden_longer_than_the_stitching_gap_is_joined_to_itself_not_to_a_passer_by():
    fps = 5.0
    parked = lambda t0: [(t0 + k / fps, 0.02 * (k % 3)) for k in range(25)]  # noqa: E731 - 5 s at rest at x = 0
    cfg = tracks.Config()
    gap = 3 * cfg.stitch_max_s
    assert _stitch_two(cfg, fps, parked(0.0), parked(5.0 + gap))
    assert not _stitch_two(tracks.Config(stitch_standing_any_gap=False), fps, parked(0.0), parked(5.0 + gap))
    # a car driving at 5 m/s that goes under the same tree 3 s before the parked car comes out: the speeds allow
    # either join, and the parked car's own earlier tracklet takes its later one
    t_hide = 5.0 + gap - 3.0
    passer = [(t_hide - 2.0 + k / fps, -15.0 + 5.0 * (k + 1) / fps) for k in range(10)]
    rows = parked(0.0) + passer + parked(5.0 + gap)
    det = {"frame": [int(round(t * fps)) for t, _ in rows], "class_id": [1] * len(rows)}
    xy = np.array([[x, 0.0] for _, x in rows])
    g1, g2, g3 = list(range(25)), list(range(25, 35)), list(range(35, 60))
    assert sorted(tracks.stitch([g1, g2, g3], det, xy, np.zeros((len(rows), 3)), cfg, fps)) == [g1 + g3, g2]
    assert tracks.stitch([g2, g3], det, xy, np.zeros((len(rows), 3)), cfg, fps) == [g2 + g3]  # alone, it may


def test_stitching_joins_the_two_parts_of_a_car_that_linking_split_in_consecutive_frames():
    fps = 5.0
    car = [(k / fps, 6.0 * k / fps) for k in range(20)]  # 6 m/s; linking lost it between frames 9 and 10
    assert _stitch_two(tracks.Config(), fps, car[:10], car[10:])


def test_stitching_allows_the_cast_positions_of_the_joined_boxes_their_error():
    fps = 5.0
    car = [(k / fps, 6.0 * k / fps) for k in range(20)]  # 6 m/s; linking lost it between frames 9 and 10
    # a canopy's edge cuts the box anew from frame 10: its centre casts 1.5 m further on (13.5 m/s across the step)
    cut = car[:10] + [(t, x + 1.5) for t, x in car[10:]]
    assert _stitch_two(tracks.Config(), fps, cut[:10], cut[10:])
    assert not _stitch_two(tracks.Config(stitch_position_error_m=0.0), fps, cut[:10], cut[10:])
    # the slack shrinks with the gap: across 3.2 s, 3.5 m/s above both ends is still too fast (1 m is 0.31 m/s there)
    fast = car[:10] + [(t + 3.0, x + 9.5 * 3.2 - 1.2) for t, x in car[10:]]  # 30.4 m in the 3.2 s from 1.8 s
    assert not _stitch_two(tracks.Config(), fps, fast[:10], fast[10:])


def test_a_car_cut_by_a_canopy_on_both_sides_of_its_gap_is_stitched_by_its_boxes_errors():
    cfg, fps, L = tracks.Config(), 5.0, 4.4
    n = 40
    cams = _nadir_cams(n, 0.0)  # 10 px per metre
    det = {k: [] for k in ("frame", "x", "y", "w", "h", "class_id")}
    seen_frac = []
    for f in range(n):
        xc = -30.0 + 9.0 * f / fps  # 9 m/s along +x under a canopy over -5 < x < 5
        lo, hi = xc - L / 2, xc + L / 2
        lo, hi = (lo, min(hi, -5.0)) if xc < 0 else (max(lo, 5.0), hi)
        if hi - lo < 0.3 * L:
            continue
        b, _ = cams.box_of(f, np.array([xc, 0.0]), 0.0, tracks.CLASS_DIMS[1])
        x0 = 480 + lo * 10 if lo > xc - L / 2 else b[0]
        x1 = 480 + hi * 10 if hi < xc + L / 2 else b[0] + b[2]
        for k, v in zip(det, (f, x0, b[1], x1 - x0, b[3], 1)):
            det[k].append(v)
        seen_frac.append((hi - lo) / L)
    fr = np.array(det["frame"])
    uv = np.column_stack([np.array(det["x"]) + np.array(det["w"]) / 2, np.array(det["y"]) + np.array(det["h"]) / 2])
    det["_xy"] = np.vstack([cams.to_ground(int(f), uv[k:k + 1], tracks.centre_height(1, cfg)) for k, f in enumerate(fr)])
    cut = int(np.flatnonzero(np.diff(fr) > 1)[0])
    a, b = list(range(cut + 1)), list(range(cut + 1, len(fr)))
    assert seen_frac[a[-1]] < 0.7 and seen_frac[b[0]] < 0.7 and seen_frac[0] > 0.999
    err = tracks.cut_centre_errors([a, b], det, cams, fps, cfg)
    for i in (a[0], a[-1], b[0], b[-1]):  # half the hidden length, and nothing for a whole box
        assert abs(err[i] - (1 - seen_frac[i]) * L / 2) < 0.25, (i, err[i], seen_frac[i])
    colour = np.zeros((len(fr), 3))
    assert tracks.stitch([a, b], det, det["_xy"], colour, cfg, fps, None, err) == [a + b]
    assert tracks.stitch([a, b], det, det["_xy"], colour, cfg, fps) == [a, b]  # the 1 m of a whole box's error


def test_the_stitching_gap_is_a_time_not_a_frame_count():
    cfg = tracks.Config()
    for fps in (5.0, 10.0, 25.0):
        seen = [(k / fps, 5.0 * k / fps) for k in range(int(2 * fps))]  # 5 m/s for 2 s
        for gap_s, joined in ((0.8 * cfg.stitch_max_s, True), (1.2 * cfg.stitch_max_s, False)):
            t0 = seen[-1][0] + gap_s
            back = [(t0 + k / fps, 5.0 * (t0 + k / fps)) for k in range(int(2 * fps))]
            assert _stitch_two(cfg, fps, seen, back) == joined, (fps, gap_s)


def test_linking_bridges_the_same_hidden_time_at_any_frame_rate():
    cfg = tracks.Config()
    for fps in (5.0, 10.0, 30.0):
        n = int(6 * fps)
        cams = _nadir_cams(n, 0.0)
        for hidden_s, one_track in ((0.8 * cfg.link_max_gap_s, True), (1.4 * cfg.link_max_gap_s, False)):
            gap = set(range(int(2 * fps), int(2 * fps) + int(round(hidden_s * fps))))
            fr = [f for f in range(n) if f not in gap]
            x = np.array([-10.0 + 5.0 * f / fps for f in fr])  # 5 m/s along x, seen from 50 m (10 px a metre)
            u, v = 500 * x / 49.25 + 480, np.full(len(fr), 270.0)
            det = {"frame": fr, "x": list(u - 22), "y": list(v - 9), "w": [44.0] * len(fr), "h": [18.0] * len(fr),
                   "class_id": [1] * len(fr)}
            groups = tracks.link(n, cams, det, cfg, fps)
            assert (len(groups) == 1) == one_track, (fps, hidden_s, [len(g) for g in groups])


def test_a_vehicle_that_stops_keeps_the_heading_it_arrived_with():
    """A bus drives 30° south of east at 3.5 m/s for 4 s, slows over 2 s and waits 8 s, its cast positions jittered
    by 0.15 m. Over a fixed 1 s window the end of its path points anywhere; the chord widened to 3 m does not."""
    rng = np.random.default_rng(3)
    fps, d = 5, np.array([np.cos(np.radians(-30)), np.sin(np.radians(-30))])
    speed = np.r_[np.full(20, 0.7), np.linspace(0.7, 0.0, 10), np.zeros(40)]  # metres a frame
    path = np.cumsum(speed)[:, None] * d + rng.normal(0, 0.15, (len(speed), 2))
    yaw = np.degrees(tracks.headings(path, fps, tracks.Config().heading_chord_m))
    assert np.abs(yaw + 30).max() < 8
    # the window alone, the heading held below 0.05 m a frame (the rule before), swings the waiting bus round
    i = np.arange(len(path))
    v = (path[np.minimum(i + fps, len(path) - 1)] - path[np.maximum(i - fps, 0)]) / (2 * fps)
    old = np.degrees(tracks._hold(np.arctan2(v[:, 1], v[:, 0]), np.linalg.norm(v, axis=1) > 0.05))
    assert np.abs(old + 30).max() > 90


def test_a_car_waiting_where_another_drove_through_is_in_traffic_and_faces_along_the_lane():
    cfg = tracks.Config()
    fr = np.arange(40)
    lane = np.column_stack([np.linspace(-20, 20, 40), np.full(40, 0.3)])  # a car drove along y = 0.3, frames 0-39
    spot = np.array([2.0, 0.0])
    fps = 5.0  # the passer at 5.1 m/s
    yaw = tracks.in_traffic(spot, 60, 90, [(fr, lane)], cfg, fps)  # one stands there later
    assert yaw is not None and abs(np.sin(yaw)) < 1e-9
    # while the passer drove through it: two vehicles in one place, one track is wrong
    assert tracks.in_traffic(spot, 10, 30, [(fr, lane)], cfg, fps) is None
    # a bay beside the lane: the footprints do not overlap
    assert tracks.in_traffic(np.array([2.0, 2.5]), 60, 90, [(fr, lane)], cfg, fps) is None
    # a path that ends at the spot braking to a stop (3 m/s^2) may be the waiting car itself, before it stopped
    t = np.arange(20) / fps
    braking = np.column_stack([2.0 - 1.5 * (t[-1] - t) ** 2, np.full(20, 0.3)])
    assert tracks.in_traffic(spot, 60, 90, [(fr[:20], braking)], cfg, fps) is None
    # ... one that ends (begins) there at speed left (came into) the view there driving through
    assert tracks.in_traffic(spot, 60, 90, [(fr[:23], lane[:23])], cfg, fps) is not None
    assert tracks.in_traffic(spot, 60, 90, [(fr[:18], lane[22:])], cfg, fps) is not None
    # ... unless that is switched off: a car's length either side is then needed
    off = dataclasses.replace(cfg, traffic_through_speed_ms=0.0)
    assert tracks.in_traffic(spot, 60, 90, [(fr[:23], lane[:23])], off, fps) is None


def test_a_box_centre_is_cast_at_its_class_s_middle_height():
    """A bus and a car 25 m off a nadir camera's axis (their boxes seen 27 degrees off the vertical): the box centre,
    cast at half each class's height, lands near the footprint's centre; cast at a quarter, it lands short."""
    cams = _nadir_cams(1, 0.0)
    err = {}
    for frac in (tracks.Config().centre_height_frac, 0.25):
        cfg = tracks.Config(centre_height_frac=frac)
        for cls, dims in ((1, (4.4, 1.8, 1.45)), (6, (11.0, 2.5, 3.1))):
            b, _ = cams.box_of(0, np.array([25.0, 0.0]), 0.0, dims)
            det = {"frame": [0], "x": [b[0]], "y": [b[1]], "w": [b[2]], "h": [b[3]], "class_id": [cls]}
            tracks.link(1, cams, det, cfg, 5.0)
            err[frac, cls] = float(np.linalg.norm(det["_xy"][0] - (25.0, 0.0)))
    # the bus's box is not its centre's projection (its far end looks smaller): 0.2 m is left
    assert err[0.5, 1] < 0.1 and err[0.5, 6] < 0.25
    assert err[0.25, 6] > 0.5


def test_a_car_that_waits_then_drives_off_moves_and_a_parked_one_does_not():
    cfg = tracks.Config()
    fps = 5.0
    fr = np.arange(80)  # 16 s in view
    waits = np.column_stack([np.where(fr < 65, 0.0, (fr - 65) * 1.5), np.zeros(80)])  # 13 s still, then 7.5 m/s
    extent, sp = tracks.ground_motion(fr, waits, fps, cfg)
    assert np.percentile(sp, 75) < cfg.moving_min_speed_ms  # fast for under a quarter of its track
    assert tracks.moves(fr, extent, sp, fps, cfg)
    rng = np.random.default_rng(5)
    parked = rng.normal(0.0, 0.1, (80, 2))  # the cast positions' jitter
    assert not tracks.moves(fr, *tracks.ground_motion(fr, parked, fps, cfg), fps, cfg)
    # the same car seen for half a second of its drive is too little motion to tell
    brief = np.column_stack([np.where(fr < 77, 0.0, (fr - 77) * 1.5), np.zeros(80)])
    assert not tracks.moves(fr, *tracks.ground_motion(fr, brief, fps, cfg), fps, cfg)


def test_linking_follows_a_box_whose_colour_changes_step_by_step_not_one_that_jumps():
    """A car drives out of a canopy's shade: its boxes' mean colour rises 10 a frame, from 30 to 100; the running
    mean falls 23 behind, more than the gate, the last box does not. A car whose colour jumps by 40 is another car."""
    cfg = tracks.Config()
    fps, n = 5.0, 14
    cams = _nadir_cams(n, 0.0)
    fr = list(range(n))
    x = np.array([-10.0 + 1.0 * f for f in fr])  # 5 m/s, 10 px a metre
    det = {"frame": fr, "x": list(500 * x / 49.25 + 480 - 22), "y": [261.0] * n, "w": [44.0] * n, "h": [18.0] * n,
           "class_id": [1] * n}
    ramp = np.column_stack([np.minimum(30.0 + 10.0 * np.arange(n), 100.0), np.zeros(n), np.zeros(n)])
    assert len(tracks.link(n, cams, dict(det), cfg, fps, ramp)) == 1
    jump = np.column_stack([np.where(np.arange(n) < 7, 45.0, 85.0), np.zeros(n), np.zeros(n)])
    assert len(tracks.link(n, cams, dict(det), cfg, fps, jump)) == 2
