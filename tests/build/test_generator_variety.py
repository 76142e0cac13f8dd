"""The generator's scene families, flights and random variants: geometry that holds by construction."""

from __future__ import annotations

from collections import Counter
from dataclasses import replace

import numpy as np
import pytest

from aatrack_build.synth import SCENE_EDGE_MARGIN_M, Config, World, draw, effective
from aatrack_build.synth.camera import FLIGHTS
from aatrack_build.synth.families import FAMILIES, _Free
from aatrack_build.synth.traffic import TYPES, clear_of

SMALL = Config(seed=3, frames=30, width=160, height=90, scene_extent_m=70.0, texture_res_m=0.1,
               traffic_rate_per_s=1.0)


@pytest.mark.parametrize("family", [f for f in FAMILIES if f != "roundabout"])
def test_a_family_puts_traffic_on_its_roads_and_trees_beside_them(family):
    w = World(replace(SMALL, scene=family))
    lay = w.lay
    free = _Free(lay)
    assert lay.roads and lay.routes
    # every moving vehicle drives on the asphalt (roads, the junction box or a parking lot's aisle)
    xy = np.vstack([s[np.isfinite(s[:, 0]), :2] for s in w.states.values() if np.isfinite(s[:, 0]).any()])
    assert len(xy) > 20
    on_road = free.to_edge(xy) < 0.3
    in_lot = np.array([free.in_lot(p, 0.5) for p in xy])
    assert (on_road | in_lot).all()
    # no trunk stands on a road, no building covers one
    trunks = np.array([t[:2] for t in lay.trees])
    assert (free.to_edge(trunks) > 0.5).all()
    for x, y, sx, sy, yaw, h in lay.buildings:
        assert free.to_edge(np.array([[x, y]]))[0] > max(sx, sy) / 2
    # the ground texture draws the roads: asphalt is grey where the first road runs
    tex = w.texture()
    a, b = lay.roads[0][0][0], lay.roads[0][0][-1]
    d = (b - a) / np.linalg.norm(b - a)
    lane = a + 0.8 * (b - a) + 1.0 * np.array([d[1], -d[0]])  # in a lane, off the centre line and crossings
    col, row = int((lane[0] + 70) / 0.1), int((70 - lane[1]) / 0.1)
    r, g, bl = tex[row, col].astype(int)
    assert abs(r - g) < 25 and abs(g - bl) < 25  # grey, not grass green


def test_no_parked_car_stands_where_a_moving_vehicle_drives():
    # every bay that can take a car gets one; the lot's driveways cut the first bays of its rows
    w = World(replace(SMALL, scene="parking", parked=500))
    moving = [v for v in w.vehicles if v.moving]
    parked = [v for v in w.vehicles if not v.moving]
    lanes = np.vstack([v.route for v in moving])
    widest = max(v.dims[1] for v in moving) / 2
    crossed = [b for b in w.lay.parking if not clear_of(b, TYPES["Car"][0], lanes, widest)]
    assert 0 < len(crossed) < len(w.lay.parking) and len(parked) == len(w.lay.parking) - len(crossed)
    for v in parked:
        assert clear_of(v.pose, v.dims, lanes, widest)
    # the rule itself: a car across a lane is not clear of it, one a metre beyond the lane's widest vehicle is
    lane = np.column_stack([np.arange(-10, 10, 0.25), np.zeros(80)])
    assert not clear_of((0.0, 1.0, np.pi / 2), (4.4, 1.8), lane, 1.25)
    assert clear_of((0.0, 2.2 + 1.25 + 1.0, np.pi / 2), (4.4, 1.8), lane, 1.25)


@pytest.mark.parametrize("flight", [f for f in FLIGHTS if f != "orbit"])
def test_a_flight_holds_its_altitude_and_pitch(flight):
    cfg = replace(SMALL, flight=flight, pitch_deg=55.0, altitude_min_m=30.0, altitude_max_m=34.0, speed_mps=4.0)
    f = World(cfg).flight
    assert (f.centres[:, 2] >= 29.0).all() and (f.centres[:, 2] <= 35.0).all()
    pitch = np.rad2deg(np.arcsin(-f.R[:, 2, 2]))  # optical axis below the horizon
    assert np.abs(pitch - 55.0).max() < 4.0  # gimbal noise only
    # the optical axis meets the ground where the flight says it looks
    d = f.targets - f.centres
    assert np.abs(f.targets[:, 2]).max() < 1e-6 and (np.einsum("ni,ni->n", d, f.R[:, 2]) > 0).all()
    if flight in ("forward", "lawnmower"):
        step = np.linalg.norm(np.diff(f.centres[:, :2], axis=0), axis=1) * cfg.fps
        assert abs(np.median(step) - 4.0) < 1.0


def test_nadir_camera_is_well_defined():
    f = World(replace(SMALL, flight="hover", pitch_deg=90.0)).flight
    assert np.isfinite(f.R).all()
    assert np.allclose(np.einsum("nij,nkj->nik", f.R, f.R), np.eye(3), atol=1e-9)


def test_the_rendered_focal_length_differs_from_the_nominal_one_by_the_focal_error():
    nominal = (SMALL.width / 2) / np.tan(np.deg2rad(SMALL.hfov_deg) / 2)
    assert World(replace(SMALL, focal_error=0.02)).K[0, 0] == pytest.approx(1.02 * nominal)


def test_random_variants_span_the_ranges_and_are_deterministic():
    ds = [draw(s) for s in range(300, 400)]
    assert set(Counter(d["scene"] for d in ds)) == set(FAMILIES)
    assert set(Counter(d["flight"] for d in ds)) == set(FLIGHTS)
    for d in ds:
        assert 15 <= d["altitude_min_m"] <= d["altitude_max_m"] <= 60
        assert 40 <= d["pitch_deg"] <= 90 and 60 <= d["hfov_deg"] <= 95 and abs(d["focal_error"]) <= 0.03
    a = effective(replace(SMALL, variant="random", seed=11))
    assert a == effective(replace(SMALL, variant="random", seed=11))
    assert (a.frames, a.width) == (SMALL.frames, SMALL.width)  # what is not drawn is kept
    assert a != effective(replace(SMALL, variant="random", seed=12))


def test_a_long_forward_pass_keeps_its_view_inside_the_scene():
    seed = next(s for s in range(6400, 6500) if draw(s)["flight"] == "forward")
    short = effective(replace(SMALL, variant="random", seed=seed, frames=200))
    assert short.scene_extent_m == draw(seed)["scene_extent_m"]  # the sweep's 200 frames keep their scene
    cfg = effective(replace(SMALL, variant="random", seed=seed, frames=400, width=64, height=36))
    assert cfg.scene_extent_m > short.scene_extent_m
    f = World(cfg).flight
    reach = np.abs(f.targets[:, :2]).max()  # the view's centre, in the scene's square
    assert reach <= cfg.scene_extent_m - SCENE_EDGE_MARGIN_M + 5.0  # the side wander: a few metres
