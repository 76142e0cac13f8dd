"""The 3d particle filter's occlusion handling on a hand-made scene: a static nadir camera 40 m above a textured
ground, a block of structure 12 m high, and a round target (so turning does not change its look) that drives
behind the block, turns there and comes out on another side."""

import dataclasses

import cv2
import numpy as np
import pytest

from aatrack_core.depth import structure_depth
from aatrack_core.geometry import pixel_to_plane, project
from aatrack_core.ground import FLAT
from aatrack_track.appearance import DCF, DCFParams, DeepDCF
from aatrack_track.filters import PF3D, PF3DParams

W, H, F = 480, 480, 600.0
BLOCK = (200, 60, 310, 250)  # x0, y0, x1, y1 in pixels: structure 12 m above the ground
R_TARGET = 24  # pixels


class _Depth:
    def at(self, f, uv):
        uv = np.atleast_2d(uv)
        x0, y0, x1, y1 = BLOCK
        inside = (uv[:, 0] >= x0) & (uv[:, 0] < x1) & (uv[:, 1] >= y0) & (uv[:, 1] < y1)
        return np.where(inside, 28.0, 40.0)

    def structure_at(self, f, uv):
        d = self.at(f, uv)
        return np.where(d < 40.0, d, np.inf)

    def structure_depth(self, f):
        return structure_depth(self.grid(f))

    def grid(self, f, stride=4):
        v, u = np.mgrid[0:H:stride, 0:W:stride] + stride / 2
        d = self.at(f, np.column_stack([u.ravel(), v.ravel()])).reshape(u.shape)
        return {"depth": d.astype(np.float16), "structure": d < 40.0, "valid": np.ones(u.shape, bool), "stride": stride}


class _Scene:
    """What PF3D reads of a built sequence: frames, cameras, the ground (flat) and the depth maps."""

    def __init__(self, path_uv):
        rng = np.random.default_rng(3)
        ground = rng.integers(90, 150, (H // 8 + 1, W // 8 + 1, 3)).astype(np.uint8)
        self.backdrop = np.ascontiguousarray(np.repeat(np.repeat(ground, 8, 0), 8, 1)[:H, :W])
        self.ground = FLAT
        leaves = rng.integers(0, 90, (H // 6 + 1, W // 6 + 1)).astype(np.uint8)
        self.leaves = np.repeat(np.repeat(leaves, 6, 0), 6, 1)[:H, :W]
        self.path = np.asarray(path_uv, float)
        self.size = (W, H)
        n = len(self.path)
        self.K = [np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]])] * n
        self.R = [np.diag([1.0, -1.0, -1.0])] * n  # camera z looks down
        self.t = [np.array([0.0, 0.0, 40.0])] * n
        self.depth = _Depth()

    def image(self, f):
        im = self.backdrop.copy()
        c = tuple(int(round(v)) for v in self.path[f])
        cv2.circle(im, c, R_TARGET, (30, 200, 240), -1)
        cv2.circle(im, c, R_TARGET // 2, (40, 40, 40), -1)
        x0, y0, x1, y1 = BLOCK
        im[y0:y1, x0:x1] = np.stack([self.leaves[y0:y1, x0:x1] // 2, self.leaves[y0:y1, x0:x1] + 60,
                                     self.leaves[y0:y1, x0:x1] // 3], -1)
        return im

    def hidden(self, f):
        x0, y0, x1, y1 = BLOCK
        u, v = self.path[f]
        return u + R_TARGET > x0 and u - R_TARGET < x1 and v + R_TARGET > y0 and v - R_TARGET < y1

    def to_ground(self, f, uv, height):
        X, _ = pixel_to_plane(self.K[f], self.R[f], self.t[f], np.atleast_2d(uv), (0.0, 0.0, 1.0, height))
        return X[:, :2]

    def project(self, f, xy, height):
        xy = np.atleast_2d(xy)
        return project(self.K[f], self.R[f], self.t[f], np.column_stack([xy, np.full(len(xy), height)]))


def _path(turn: bool):
    """15 px (about 1 m) a frame to the right; with turn, 45 degrees downwards once under the block's middle."""
    pts, u, v = [], 60.0, 150.0
    for _ in range(30):
        pts.append((u, v))
        if turn and u >= 255:
            u, v = u + 15 / np.sqrt(2), v + 15 / np.sqrt(2)
        else:
            u += 15
    return pts


def _track(scene, params=PF3DParams(), seed=0):
    tr = PF3D(DCF(DCFParams()), scene, np.random.default_rng(seed), params)
    c = scene.path[0]
    tr.init(0, (c[0] - R_TARGET, c[1] - R_TARGET, 2 * R_TARGET, 2 * R_TARGET), 1)
    out = []
    for f in range(1, len(scene.path)):
        b, conf, d = tr.step(f)
        out.append((f, b[:2] + b[2:] / 2, conf, d["occluded"]))
    return out


def _after(scene, out):
    """Centre errors (pixels) on the frames after the target came out from behind the block."""
    hidden = [scene.hidden(f) for f, *_ in out]
    last = max(i for i, h in enumerate(hidden) if h)
    return [np.linalg.norm(c - scene.path[f]) for f, c, _, _ in out[last + 1:]]


@pytest.mark.parametrize("turn", [False, True])
def test_hidden_target_is_declared_occluded_and_found_again(turn):
    scene = _Scene(_path(turn))
    out = _track(scene)
    hidden = np.array([scene.hidden(f) for f, *_ in out])
    declared = np.array([o for *_, o in out])
    # while wholly under the block the tracker says so (it may say so a little early or late at the edges)
    x0, y0, x1, y1 = BLOCK
    deep = np.array([x0 + R_TARGET <= scene.path[f][0] <= x1 - R_TARGET and y0 + R_TARGET <= scene.path[f][1] <= y1
                     for f, *_ in out])
    assert declared[deep].all()
    assert not declared[:5].any()  # clear of the block at the start
    err = _after(scene, out)
    assert hidden.sum() >= 8 and len(err) >= 4
    # found again within three frames of coming out, and held
    assert max(err[3:]) < R_TARGET, err


def test_a_turn_behind_structure_needs_the_search_over_the_particles():
    """The constant-velocity prediction leaves the block on its right while the target comes out below it: only
    the windows over the particle cloud find it (the check that the test above exercises that search)."""
    scene = _Scene(_path(True))
    err = _after(scene, _track(scene, dataclasses.replace(PF3DParams(), redetect_windows=0)))
    assert min(err) > 2 * R_TARGET


@pytest.mark.parametrize("start,dx", [(305, 30), (310, 30), (315, 40)])
def test_structure_over_the_first_box_is_neither_learnt_nor_matched(start, dx):
    """The target starts with part of it under the block and drives out. With the mask the 3d filter passes
    (structure in front of the object), the deep model learns and matches the target alone and finds it in the
    next frame; without it, it holds on to the block's edge that it learnt as the target."""
    x0, y0, x1, y1 = BLOCK
    scene = _Scene([(start, 150.0), (start + dx, 150.0)])
    mask = np.ones((H, W), np.float32)
    mask[y0:y1, x0:x1] = 0
    err = []
    for m in (mask, None):
        model = DeepDCF()
        model.init(scene.image(0), (start - R_TARGET, 150 - R_TARGET, 2 * R_TARGET, 2 * R_TARGET), mask=m)
        sm = model.score(scene.image(1), np.array([start, 150.0]), np.array([2.0 * R_TARGET] * 2), mask=m)
        err.append(float(np.linalg.norm(sm.box[:2] + sm.box[2:] / 2 - scene.path[1])))
    assert err[0] < R_TARGET / 4, err
    assert err[1] > R_TARGET, err


def test_the_filter_masks_only_structure_in_front_of_the_object():
    scene = _Scene(_path(False))
    tr = PF3D(DCF(DCFParams()), scene, np.random.default_rng(0))
    x0, y0, x1, y1 = BLOCK
    m = tr._mask(0, 40.0)  # the block (28 m) is in front of an object on the ground (40 m)
    s = 4  # the depth grid's stride
    assert m.shape == (H // s, W // s) and m[(y0 + 4) // s:(y1 - 4) // s, (x0 + 4) // s:(x1 - 4) // s].max() == 0
    assert m[:y0 // s].min() == 1
    assert tr._mask(0, 29.0) is None  # nothing more than the margin nearer
    assert PF3D(DCF(DCFParams()), scene, np.random.default_rng(0),
                dataclasses.replace(PF3DParams(), mask_structure=False))._mask(0, 40.0) is None


def test_the_box_keeps_its_heading_while_the_target_waits():
    """Right at 15 px a frame, then standing still for 15 frames: the box (the cuboid turned to the heading) stays
    as wide as it is high. The particles' mean velocity, the heading before, swings with the noise at a stop."""
    path = [(60.0 + 15 * min(k, 8), 380.0) for k in range(24)]
    scene = _Scene(path)

    def narrowest(params):
        out = []
        for seed in range(5):
            tr = PF3D(DCF(DCFParams()), scene, np.random.default_rng(seed), params)
            c = scene.path[0]
            tr.init(0, (c[0] - R_TARGET, c[1] - R_TARGET, 2 * R_TARGET, 2 * R_TARGET), 1)
            boxes = [tr.step(f)[0] for f in range(1, len(path))]
            out.append(min(b[2] / b[3] for b in boxes[3:]))
        return out

    cuboid_only = dataclasses.replace(PF3DParams(), box_model_share=0.0)  # the heading's part of the box alone
    assert min(narrowest(cuboid_only)) > 0.85
    assert min(narrowest(dataclasses.replace(cuboid_only, heading_frames=0))) < 0.7
    assert min(narrowest(PF3DParams())) > 0.85


def test_a_car_pulling_away_from_standstill_is_held():
    """At rest over the first two frames, then 6 px (0.4 m) a frame faster every frame: the first velocity is
    zero, so only particles started with other velocities keep up. Over 20 seeds, the median error over the last
    eight frames: with the spread 5.0 / 5.5 px and 6 / 7 seeds past half the target's size; without it 99.5 / 72.5 px
    and 14 / 15 seeds (the model learning from extracted patches / from its shifted search features: ``range(20)``
    below, with ``DCFParams(reuse_search=False)`` for the first). Ten seeds here."""
    path, u, sp = [], 40.0, 0.0
    for _ in range(20):
        path.append((u, 400.0))
        u, sp = u + sp, min(sp + 6.0, 40.0)
    scene = _Scene(path)

    def final_errors(params):
        out = [_track(scene, params, seed=seed) for seed in range(10)]
        return np.array([np.median([np.linalg.norm(c - scene.path[f]) for f, c, _, _ in o][-8:]) for o in out])

    spread = final_errors(PF3DParams())
    none = final_errors(dataclasses.replace(PF3DParams(), init_vel_spread_m=0.0))
    assert np.median(spread) < R_TARGET / 2 < 2 * R_TARGET < np.median(none), (spread, none)
    assert (spread > R_TARGET / 2).sum() < (none > R_TARGET / 2).sum()


def test_the_box_share_changes_the_reported_box_only():
    """The reported box's size blends the cuboid's box with the appearance model's size; the filter's estimate and
    what the model learns do not depend on the blend (same seed: same centres, sizes linear in the share)."""
    path = [(60.0 + 12 * k, 380.0) for k in range(14)]
    scene = _Scene(path)

    def boxes(share):
        tr = PF3D(DCF(DCFParams()), scene, np.random.default_rng(1), dataclasses.replace(PF3DParams(),
                                                                                         box_model_share=share))
        c = scene.path[0]
        tr.init(0, (c[0] - R_TARGET, c[1] - R_TARGET, 2 * R_TARGET, 2 * R_TARGET), 1)
        return np.array([tr.step(f)[0] for f in range(1, len(path))])

    def centre(b):
        return b[:, :2] + b[:, 2:] / 2

    cuboid, model, mixed = boxes(0.0), boxes(1.0), boxes(0.25)
    np.testing.assert_allclose(centre(mixed), centre(cuboid), atol=1e-6)
    np.testing.assert_allclose(centre(model), centre(cuboid), atol=1e-6)
    np.testing.assert_allclose(mixed[:, 2:], 0.25 * model[:, 2:] + 0.75 * cuboid[:, 2:], atol=1e-6)
    assert np.abs(model[:, 2:] - cuboid[:, 2:]).max() > 2  # the two sizes differ, so the blend is seen


def _evidence(**kw):
    from aatrack_track.appearance import ScoreMap
    from aatrack_track.filters import Evidence

    sm = ScoreMap(np.zeros((5, 5)), np.zeros(2), 1.0, np.array([0.0, 0.0, 2.0, 2.0]), kw.pop("confidence", 1.0))
    base = dict(sm=sm, pred=np.zeros(2), puv=np.zeros((1, 2)), pz=np.ones(1), size=np.ones(2), uv=np.zeros((1, 2)),
                occluded_particles=np.zeros(1, bool), clusters=[np.arange(1)], hidden_particles=0.0, hidden_box=0.0,
                flat=False, score_at_prediction=1.0)
    base.update(kw)
    return Evidence(**base)


def test_the_visibility_rules_enter_and_leave_hidden():
    """Each rule alone puts a visible target behind structure; leaving needs every rule clear and a score; part of
    the box behind structure is measured but not learnt."""
    from aatrack_track.filters import Vis, classify_visibility

    p = dataclasses.replace(PF3DParams(), occluded_fraction=0.5)  # the paper's 50 % rule switched on

    def vis(was_hidden, **kw):
        return classify_visibility(_evidence(**kw), was_hidden, p, 1.0)[0]

    # off by default: the particles' share behind structure alone does not hide the target
    assert classify_visibility(_evidence(hidden_particles=0.99), False, PF3DParams(), 1.0)[0] is Vis.VISIBLE
    assert vis(False) is Vis.VISIBLE
    assert vis(False, hidden_particles=p.occluded_fraction) is Vis.HIDDEN
    assert vis(False, hidden_box=0.99) is Vis.PARTLY_HIDDEN  # the box alone does not hide it
    assert vis(False, flat=True) is Vis.HIDDEN
    assert vis(False, hidden_box=p.freeze_fraction) is Vis.PARTLY_HIDDEN
    # leaving: a flat map no longer matters, the score does
    assert vis(True, flat=True) is Vis.VISIBLE
    faint = 0.9 * p.reappear_score
    assert vis(True, score_at_prediction=faint, confidence=faint) is Vis.HIDDEN
    assert vis(True, score_at_prediction=faint, confidence=p.reappear_score) is Vis.VISIBLE
    assert vis(True, hidden_particles=p.occluded_fraction) is Vis.HIDDEN
    assert vis(True, hidden_box=p.freeze_fraction) is Vis.PARTLY_HIDDEN
    state, reasons = classify_visibility(_evidence(hidden_particles=0.6, flat=True), False, p, 1.0)
    assert state is Vis.HIDDEN and len(reasons) == 2 and "particles behind structure" in reasons[0]


def test_the_filter_reports_its_states_through_an_occlusion():
    """Through the block and out after a turn: visible, partly hidden on the way in, hidden, then found by a
    search window; the model learns only on visible and reacquired frames."""
    scene = _Scene(_path(True))
    tr = PF3D(DCF(DCFParams()), scene, np.random.default_rng(0))
    c = scene.path[0]
    tr.init(0, (c[0] - R_TARGET, c[1] - R_TARGET, 2 * R_TARGET, 2 * R_TARGET), 1)
    learnt, states = [], []
    update = tr.m.update
    tr.m.update = lambda *a, **k: (learnt.append(True), update(*a, **k))[1]
    for f in range(1, len(scene.path)):
        n = len(learnt)
        d = tr.step(f)[2]
        states.append(d["state"])
        assert d["reasons"]
        assert (len(learnt) > n) == (d["state"] in ("visible", "reacquired")), (f, d["state"])
        assert d["occluded"] == (d["state"] == "hidden")
    assert states[0] == "visible" and {"partly hidden", "hidden", "reacquired"} <= set(states), states
    assert states[-1] == "visible"
