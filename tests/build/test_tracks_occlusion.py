"""The hidden-fraction estimate behind the tracks stage's depth evidence, on a hand-made scene.

A nadir camera 50 m above a car (4.4 m long, along x); a wall of structure 10 m above the ground covers every
pixel left of the principal point (ground x < 0), so exactly the car's half with x < 0 is hidden. Stitching's veto
on a band of canopy seen by the same camera. The fractions evaluated frame by frame across tracks, and the boxes'
colours.
"""

import dataclasses

import numpy as np
import pytest

from aatrack_build import tracks
from tests.build.test_ground_and_motion import _nadir_cams

W, H, S = 960, 540, 2
DIMS = (4.4, 1.8, 1.45)


class _Depth:
    """The part of DepthMaps the estimate reads: one frame's grid."""

    def __init__(self, wall: bool):
        gh, gw = H // S, W // S
        structure = np.zeros((gh, gw), bool)
        if wall:
            structure[:, : gw // 2] = True
        self._g = {"depth": np.full((gh, gw), 40.0, np.float32), "structure": structure,
                   "valid": np.ones((gh, gw), bool), "stride": S}

    def grid(self, f):
        return self._g


@pytest.fixture(scope="module")
def cams():
    # 180 degrees about x: camera z looks down; centre at (0, 0, 50)
    poses = {"registered": [True], "qvec": [[0.0, 1.0, 0.0, 0.0]], "tvec": [[0.0, 0.0, 50.0]],
             "fx": [500.0], "fy": [500.0], "cx": [W / 2], "cy": [H / 2]}
    return tracks.Cameras(poses)


def _frac(cams, wall, xy, det_box=None):
    return tracks.occluded_fraction(_Depth(wall), cams, 0, np.array(xy), 0.0, DIMS, tracks.Config(), det_box)


def test_half_hidden_car_reads_about_half(cams):
    assert _frac(cams, False, (0.0, 0.0)) == 0.0
    assert 0.4 < _frac(cams, True, (0.0, 0.0)) < 0.6
    assert _frac(cams, True, (5.0, 0.0)) == 0.0  # clear of the wall
    assert _frac(cams, True, (-5.0, 0.0)) == 1.0  # under it


def test_a_box_cut_by_the_occluder_moves_the_car_back_behind_it(cams):
    # The detector's box covers only the visible half (x from 0 to 2.2 m); a path through that box's centre
    # puts the car at x = 1.1 m, where only a quarter of it would be hidden.
    u0, u1 = W / 2, W / 2 + 500 * 2.2 / (50 - 1.45)
    v0, v1 = H / 2 - 500 * 0.9 / (50 - 1.45), H / 2 + 500 * 0.9 / (50 - 1.45)
    box = np.array([u0, v0, u1 - u0, v1 - v0])
    naive = _frac(cams, True, (1.1, 0.0))
    assert 0.15 < naive < 0.35
    assert 0.4 < _frac(cams, True, (1.1, 0.0), det_box=box) < 0.6


def test_a_bus_cut_by_the_image_edge_is_placed_from_its_whole_box_not_under_the_structure_beyond_it():
    # A bus drives down the image and out across its bottom edge; structure begins half a metre beyond its front
    # end. The cut box's centre lies inside the visible part, so a cuboid placed there reaches under the structure;
    # completed from the bus's last whole box (the stage's path, ``path_whole_boxes``) it stays clear.
    cfg = tracks.Config()
    assert cfg.path_whole_boxes
    bus, yaw, n = (11.0, 2.5, 3.1), -np.pi / 2, 12
    cams = _nadir_cams(n, 0.0, W, H)  # a hover 50 m up
    centres = np.array([[0.0, -14.0 - f] for f in range(n)])
    det = {k: [] for k in ("frame", "x", "y", "w", "h")}
    for f, c in enumerate(centres):
        b, _ = cams.box_of(f, c, yaw, bus)
        x0, y0, x1, y1 = max(b[0], 0), max(b[1], 0), min(b[0] + b[2], W), min(b[1] + b[3], H)
        for k, v in zip(("frame", "x", "y", "w", "h"), (f, x0, y0, x1 - x0, y1 - y0)):
            det[k].append(v)
    det["class_id"] = [6] * n
    last = n - 1
    assert det["y"][last] + det["h"][last] >= H - cfg.border_px and det["y"][0] + det["h"][0] < H - 10
    uv = np.column_stack([np.array(det["x"]) + np.array(det["w"]) / 2, np.array(det["y"]) + np.array(det["h"]) / 2])
    det["_xy"] = np.vstack([cams.to_ground(f, uv[f:f + 1], tracks.centre_height(6, cfg)) for f in range(n)])
    whole = tracks.unclipped_positions([list(range(n))], det, cams, cfg, W, H)
    front_v = cams.box_of(last, centres[last], yaw, bus)[0][1]  # the front end's image row
    depth = _Depth(False)
    depth._g["structure"][: int(front_v - 5) // S, :] = True  # from half a metre beyond the front end
    hidden = [tracks.occluded_fraction(depth, cams, last, xy, yaw, bus, cfg) for xy in (det["_xy"][last], whole[last])]
    assert np.linalg.norm(det["_xy"][last] - centres[last]) > 1.0 > np.linalg.norm(whole[last] - centres[last])
    assert hidden[0] > cfg.depth_min_fraction > hidden[1]


class _Band:
    """A canopy band 10 m up over ground -10 m < x < 10 m, as the nadir cameras 50 m up see it from x = 0 (or
    none)."""

    def __init__(self, there: bool = True):
        self.there = there

    def grid(self, f):
        gh, gw = H // S, W // S
        structure = np.zeros((gh, gw), bool)
        structure[:, (W // 2 - 100) // S:(W // 2 + 100) // S] = self.there  # 10 px per metre on the ground
        return {"depth": np.full((gh, gw), 40.0, np.float32), "structure": structure,
                "valid": np.ones((gh, gw), bool), "stride": S}


def test_a_car_behind_structure_longer_than_the_stitching_gap_is_joined_not_one_that_left_the_view():
    """A hover over the band; a car at 2 m/s along y = 0 is hidden under it for 10 s (x from -10 to 10 m)."""
    cfg, fps, n = tracks.Config(), 5.0, 150
    x = -30.0 + 2.0 * np.arange(n) / fps
    seen = np.flatnonzero(np.abs(x) >= 10.0)
    a, b = [int(i) for i in seen if x[i] < 0], [int(i) for i in seen if x[i] > 0]
    assert (b[0] - a[-1]) / fps > cfg.stitch_max_s
    det = {"frame": list(range(n)), "class_id": [1] * n}
    xy, colour = np.column_stack([x, np.zeros(n)]), np.zeros((n, 3))

    def cams(away=()):  # frames in ``away`` look at x = 200 m instead
        return tracks.Cameras({"registered": [True] * n, "qvec": [[0.0, 1.0, 0.0, 0.0]] * n,
                               "tvec": [[-200.0 if k in away else 0.0, 0.0, 50.0] for k in range(n)],
                               "fx": [500.0] * n, "fy": [500.0] * n, "cx": [W / 2] * n, "cy": [H / 2] * n})

    def stitched(cfg, veto, pieces=(a, b)):
        return tracks.stitch(list(pieces), det, xy, colour, cfg, fps, veto) == [a + b]

    veto = tracks.gap_veto(cams(), _Band(), cfg, W, H)
    assert stitched(cfg, veto)
    assert not stitched(dataclasses.replace(cfg, stitch_hidden_any_gap=False), veto)
    # no band: it would have been in plain view
    assert not stitched(cfg, tracks.gap_veto(cams(), _Band(False), cfg, W, H))
    # the view turned away for part of the gap: it may have gone anywhere, and a look-alike come back
    assert not stitched(cfg, tracks.gap_veto(cams(range(70, 80)), _Band(), cfg, W, H))
    # a car standing at the band's far side is not the one that drove under it
    xy[b] = [10.5, 0.0]
    assert not stitched(cfg, veto)


def test_hidden_fractions_frame_by_frame_are_the_track_by_track_ones():
    """The stage evaluates every track's hidden fractions frame by frame across the tracks (each depth map read
    once); they equal each track's own, frame after frame, smoothed the same way. Two cars cross the wall in
    overlapping frames, one with detection boxes; frame 3 is not registered."""
    n = 6
    poses = {"registered": [True] * n, "qvec": [[0.0, 1.0, 0.0, 0.0]] * n, "tvec": [[0.0, 0.0, 50.0]] * n,
             "fx": [500.0] * n, "fy": [500.0] * n, "cx": [W / 2] * n, "cy": [H / 2] * n}
    poses["registered"][3] = False
    cams = tracks.Cameras(poses)
    depth, cfg = _Depth(True), tracks.Config()
    boxes = np.array([[W / 2 - 10, H / 2 - 10, 30.0, 20.0], [W / 2, H / 2 - 10, 25.0, 20.0]])
    plans = []
    for tid, (f0, f1, x0, det_at) in enumerate([(0, 5, -4.0, {}), (1, 4, 3.0, {1: 0, 4: 1})]):
        allf = np.arange(f0, f1 + 1)
        path = np.column_stack([np.linspace(x0, -x0 * 1.5, len(allf)), np.zeros(len(allf))])
        plans.append(tracks._Plan(tid, 1, list(det_at.values()), allf, allf, path, np.zeros(len(allf)), DIMS,
                                  det_at, np.zeros(len(allf), int), {}, {}, 1.0))
    got = tracks.hidden_fractions(plans, depth, cams, boxes, cfg)
    for P, h in zip(plans, got):
        own = np.array([tracks.occluded_fraction(depth, cams, int(f), P.path[k], 0.0, DIMS, cfg,
                                                 boxes[P.det_at[int(f)]] if int(f) in P.det_at else None)
                        if cams.ok[int(f)] else np.nan for k, f in enumerate(P.allf)])
        own = tracks._moving_median(P.allf, own, cfg.depth_smooth_frames // 2)
        assert np.array_equal(h, own, equal_nan=True)
        assert np.nanmax(h) > 0.3 and np.nanmin(h) < 0.1  # the car does cross the wall's edge


def test_box_colours_are_the_means_of_the_whole_frame_in_lab(tmp_path):
    """The boxes' mean colours, converted box by box, equal those of the whole frame converted to CIELAB (L in
    0-100, a and b round 0), boxes at the image's edges and of one pixel included."""
    import cv2

    rng = np.random.default_rng(3)
    im = rng.integers(0, 256, (90, 160, 3)).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), im)
    det = {"frame": [0] * 5, "x": [0.0, 150.3, 40.7, 10.0, 0.0], "y": [0.0, 80.2, 33.3, 70.0, 0.0],
           "w": [12.0, 9.7, 50.2, 1.0, 160.0], "h": [8.0, 9.8, 20.9, 1.0, 90.0]}
    got = tracks.box_colours({"image_name": ["a.png"]}, det, tmp_path)
    lab = cv2.cvtColor(im, cv2.COLOR_BGR2Lab).astype(np.float32)
    lab[..., 0] *= 100 / 255
    lab[..., 1:] -= 128
    for i in range(5):
        x, y, w, h = (det[k][i] for k in ("x", "y", "w", "h"))
        x0, y0 = int(x + w / 4), int(y + h / 4)
        x1, y1 = max(int(x + 3 * w / 4), x0 + 1), max(int(y + 3 * h / 4), y0 + 1)
        assert np.array_equal(got[i], lab[y0:y1, x0:x1].reshape(-1, 3).mean(0))
    assert np.abs(got[:, 1:]).max() < 128 and 0 < got[4, 0] < 100
