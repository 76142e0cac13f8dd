"""The ground plane under a canopy layer, and the moving rule against a parked car's jittered boxes."""

from __future__ import annotations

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


def test_weighted_refinement_trusts_the_well_triangulated_points():
    rng = np.random.default_rng(1)
    good = np.column_stack([rng.uniform(-20, 20, (50, 2)), rng.normal(0, 0.02, 50)])
    bad = np.column_stack([rng.uniform(-20, 20, (200, 2)), np.zeros(200)])
    bad[:, 2] = 0.05 * bad[:, 0] + rng.normal(0, 0.5, 200)  # noisy points, tilted by a bias
    plane = cloud.refine_weighted(np.vstack([good, bad]), np.r_[np.full(50, 0.02), np.full(200, 0.5)])
    assert np.rad2deg(np.arccos(abs(plane[2]))) < 0.5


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
