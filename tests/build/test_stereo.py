"""Two-view stereo: the rectification puts both views of a point on one row, and the depths match the truth."""

from __future__ import annotations

import json

import numpy as np

from aatrack_build import depth, stereo
from aatrack_build.synth.camera import rotation
from aatrack_core import manifest as mf
from aatrack_core import schema
from aatrack_core.geometry import intrinsics_matrix, project


def _scales(H, uv):
    """The singular values of the homography's Jacobian at pixels uv (rectified pixels per pixel), and where
    they land."""

    def warp(u):
        q = np.column_stack([u, np.ones(len(u))]) @ H.T
        return q[:, :2] / q[:, 2:], q[:, 2]

    p0, w = warp(uv)
    J = np.stack([warp(uv + [1e-3, 0])[0] - p0, warp(uv + [0, 1e-3])[0] - p0], -1) / 1e-3
    return np.linalg.svd(J, compute_uv=False), p0, w > 0


def test_rectification_puts_both_views_on_one_row_even_for_a_forward_baseline():
    K = intrinsics_matrix(300.0, 300.0, 320.0, 180.0)
    Ri = rotation(0.3, np.deg2rad(45))  # pitched 45 degrees down, flying along its heading: baseline half along z
    Rj = rotation(0.32, np.deg2rad(46))
    Ci, Cj = np.array([0.0, 0.0, 40.0]), np.array([3.5 * np.cos(0.3), 3.5 * np.sin(0.3), 40.2])
    ti, tj = -Ri @ Ci, -Rj @ Cj
    rng = np.random.default_rng(0)
    X = Ci + 40 * Ri[2] + rng.normal(0, 6, (200, 3))  # points around the view's centre
    ui, zi = project(K, Ri, ti, X)
    uj, _ = project(K, Rj, tj, X)
    p = stereo.StereoParams()
    Rr, Kr, Hi, size, B = stereo._rectifier(K, Ri, Ci, Cj, (640, 360), p.max_stretch, p.max_area * 640 * 360)
    Hj = Kr @ Rr @ Rj.T @ np.linalg.inv(K)

    def warp(H, u):
        q = np.column_stack([u, np.ones(len(u))]) @ H.T
        return q[:, :2] / q[:, 2:]

    a, b = warp(Hi, ui), warp(Hj, uj)
    assert np.abs(a[:, 1] - b[:, 1]).max() < 1e-6  # same row
    Zr = (X - Ci) @ Rr[2]
    np.testing.assert_allclose(a[:, 0] - b[:, 0], Kr[0, 0] * B / Zr, rtol=1e-9)  # disparity > 0: frame i is left
    assert B == np.linalg.norm(Cj - Ci)
    inside = (ui[:, 0] >= 0) & (ui[:, 0] < 640) & (ui[:, 1] >= 0) & (ui[:, 1] < 360)
    sv, _, _ = _scales(Hi, ui)
    held = inside & (sv[:, 0] < 0.9 * p.max_stretch)  # the points the rectified image must hold
    assert held.sum() > 50 and ((a[held] >= -1) & (a[held] <= np.array(size) + 1)).all()


def test_rectification_squeezes_no_pixel_and_holds_those_it_stretches_little():
    """A baseline 0.9 along the optical axis (sweep seed 5004's orbit pairs read 0.83-0.95): some of frame i's rays
    point behind the rectified camera and the epipole lies near the image. Bounds over all of frame i shrank
    the focal length there to 0.02-0.6 of frame i's; now no pixel is squeezed, and every pixel stretched at most
    ``max_stretch`` times is held."""
    K = intrinsics_matrix(300.0, 300.0, 320.0, 180.0)
    Ri = rotation(0.0, np.deg2rad(30))  # 30 degrees below the horizon
    Ci = np.array([0.0, 0.0, 30.0])
    Cj = Ci + 3.0 * Ri[2] + 1.45 * Ri[0]  # 0.9 of the baseline along the axis
    assert abs(np.linalg.norm(Cj - Ci) * 0.9 - 3.0) < 0.05
    p = stereo.StereoParams()
    Rr, Kr, Hi, size, B = stereo._rectifier(K, Ri, Ci, Cj, (640, 360), p.max_stretch, p.max_area * 640 * 360)
    u, v = np.meshgrid(np.arange(0, 640, 8) + 0.5, np.arange(0, 360, 8) + 0.5)
    uv = np.column_stack([u.ravel(), v.ravel()])
    sv, q, front = _scales(Hi, uv)
    assert (~front).sum() > 50  # the case is provoked: rays behind the rectified camera
    held = front & (q >= 0).all(1) & (q[:, 0] < size[0]) & (q[:, 1] < size[1])
    assert sv[held, 1].min() > 0.99  # squeezed nowhere
    assert held[front & (sv[:, 0] < 0.9 * p.max_stretch)].all()
    assert 0.2 < held.mean() < 0.9
    assert size[0] * size[1] <= p.max_area * 640 * 360 + 2 * sum(size)


def test_a_baseline_along_the_optical_axis_gives_no_depth():
    """Flying straight along the view: no rectification exists, and stereo says so with NaN, not an error."""
    K = intrinsics_matrix(300.0, 300.0, 320.0, 180.0)
    Ri = rotation(0.0, np.deg2rad(30))
    Ci = np.array([0.0, 0.0, 30.0])
    Cj = Ci + 3.0 * Ri[2]
    img = np.full((360, 640, 3), 128, np.uint8)
    uv = np.array([[320.0, 180.0], [100.0, 300.0]])
    z, sig = stereo.depth_at(img, img, K, Ri, -Ri @ Ci, Ri, -Ri @ Cj, uv, stereo.StereoParams())
    assert np.isnan(z).all() and np.isnan(sig).all()


def test_stereo_depth_of_the_tiny_sequence_against_its_truth(tiny_build):
    """Measured on the sweep's variants: canopies' depths erred by about 1 % (median); the bar is three times that."""
    lay = tiny_build.layout
    frames = schema.read_parquet(lay.frames, "frames").to_pydict()
    poses = schema.read_parquet(lay.poses, "poses").to_pydict()
    K = intrinsics_matrix(poses["fx"][0], poses["fy"][0], poses["cx"][0], poses["cy"][0])
    S = depth.StereoStructure(lay, mf.load("tiny"), frames, poses, K, depth.Config())
    cam = json.loads((lay.truth / "camera.json").read_text())
    st = cam["depth_stride"]
    errs, n_struct, n_struct_right = [], 0, 0
    for i in (5, 20, 35):
        z, sig, keep = S.stereo(i)
        with np.load(lay.truth / "depth" / f"{i:06d}.npz") as t:
            dt = t["depth"].astype(float)
        r = np.clip((S.uv[:, 1] // st).astype(int), 0, dt.shape[0] - 1)
        c = np.clip((S.uv[:, 0] // st).astype(int), 0, dt.shape[1] - 1)
        truth = dt[r, c]
        ok = np.isfinite(z) & (truth > 0)
        errs.append(np.abs(z[ok] - truth[ok]) / truth[ok])
        k = keep & (truth > 0)
        n_struct += int(k.sum())
        n_struct_right += int((np.abs(z[k] - truth[k]) / truth[k] < 0.1).sum())
    e = np.concatenate(errs)
    assert len(e) > 0.3 * 3 * len(S.uv)  # most of the image matched
    assert np.median(e) < 0.03
    assert n_struct > 100  # tiny's central tree is found
    # the cells kept as structure hold the truth's depth: 0.978 of them within 10 %; 0.952 when matches whose
    # blocks lay on the rectification's black fill counted too
    assert n_struct_right / n_struct > 0.97


def _ground_view(K, R, C, W, H, texture, metres_per_px):
    """A camera's image of a textured flat ground (z = 0), and each pixel's ground point."""
    import cv2

    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ R  # world directions
    s = -C[2] / rays[..., 2]
    X = C[None, None, :2] + s[..., None] * rays[..., :2]
    mx = (X[..., 0] / metres_per_px + texture.shape[1] / 2).astype(np.float32)
    my = (X[..., 1] / metres_per_px + texture.shape[0] / 2).astype(np.float32)
    img = cv2.remap(texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), X


def test_stereo_finds_no_depth_where_the_partner_never_saw_the_ground():
    """Pixels of frame i whose ground the partner frame does not see have nothing to match, and the ground both
    see gets its depth. (On the generated renders SGBM also returned disparities whose match lay on the
    rectification's black fill, structure 12-15 m up at the left edge of sweep seed 5004; this clean textured pair
    provokes few of those, 2-3 % of the unseen cells at 45 and 80 degrees of pitch, so the test holds the
    behaviour and the sweep measures the effect.)"""
    import cv2

    W, H = 640, 360
    K = intrinsics_matrix(300.0, 300.0, W / 2, H / 2)
    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.integers(0, 255, (1600, 1600)).astype(np.uint8), (0, 0), 1.5)
    Ri = rotation(0.0, np.deg2rad(70))  # 70 degrees below the horizon
    Rj = rotation(0.0, np.deg2rad(62))  # the partner pitched up by 8 degrees: it misses the near ground i sees
    Ci, Cj = np.array([0.0, 0.0, 40.0]), np.array([0.0, 3.0, 40.0])
    img_i, Xi = _ground_view(K, Ri, Ci, W, H, texture, 0.05)
    img_j, _ = _ground_view(K, Rj, Cj, W, H, texture, 0.05)
    ti, tj = -Ri @ Ci, -Rj @ Cj
    u, v = np.meshgrid(np.arange(4, W, 8) + 0.5, np.arange(4, H, 8) + 0.5)
    uv = np.column_stack([u.ravel(), v.ravel()])
    z, _ = stereo.depth_at(img_i, img_j, K, Ri, ti, Rj, tj, uv, stereo.StereoParams())
    # where frame j sees each pixel's ground point
    G = np.column_stack([Xi[uv[:, 1].astype(int), uv[:, 0].astype(int)], np.zeros(len(uv))])
    uj, zj = project(K, Rj, tj, G)
    seen_by_j = (zj > 0) & (uj[:, 0] >= 8) & (uj[:, 0] < W - 8) & (uj[:, 1] >= 8) & (uj[:, 1] < H - 8)
    unseen = (zj > 0) & ((uj[:, 0] < -8) | (uj[:, 0] >= W + 8) | (uj[:, 1] < -8) | (uj[:, 1] >= H + 8))
    z_true = (G - Ci) @ Ri[2]
    assert unseen.sum() > 100 and seen_by_j.sum() > 500
    assert np.isfinite(z[unseen]).mean() < 0.02
    ok = seen_by_j & np.isfinite(z)
    assert ok.sum() > 0.5 * seen_by_j.sum()
    assert np.median(np.abs(z[ok] - z_true[ok]) / z_true[ok]) < 0.01


def test_a_pair_whose_poses_disagree_is_calibrated_on_its_ground():
    """A hover's pair a metre apart at 31 m: a rotation error of 0.1 degrees in the partner's pose makes the whole
    ground read 2-6 % off (near or far with the axis), as sweep_6202's pair (85, 53) read it 4-9 % near. Given
    the ground's depth, the pair's disparity error is fitted on the ground and taken out: measured, 0.06 % off
    at most, and no worse than the exact poses read it."""
    import cv2
    from scipy.spatial.transform import Rotation

    W, H = 640, 360
    K = intrinsics_matrix(420.0, 420.0, W / 2, H / 2)
    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.integers(0, 255, (1600, 1600)).astype(np.uint8), (0, 0), 1.5)
    Ri, Rj = rotation(0.0, np.deg2rad(85)), rotation(0.01, np.deg2rad(85))
    Ci, Cj = np.array([0.0, 0.0, 31.0]), np.array([0.3, 0.9, 31.0])
    img_i, Xi = _ground_view(K, Ri, Ci, W, H, texture, 0.05)
    img_j, _ = _ground_view(K, Rj, Cj, W, H, texture, 0.05)
    u, v = np.meshgrid(np.arange(4, W, 8) + 0.5, np.arange(4, H, 8) + 0.5)
    uv = np.column_stack([u.ravel(), v.ravel()])
    G = np.column_stack([Xi[uv[:, 1].astype(int), uv[:, 0].astype(int)], np.zeros(len(uv))])
    z_ground = (G - Ci) @ Ri[2]
    p = stereo.StereoParams()
    exact, _ = stereo.depth_at(img_i, img_j, K, Ri, -Ri @ Ci, Rj, -Rj @ Cj, uv, p, z_ground=z_ground)
    for axis, sign in (([1.0, 0, 0], -1), ([0, 1.0, 0], 1)):  # the ground read near, then far
        Re = Rotation.from_rotvec(np.deg2rad(0.1) * np.array(axis)).as_matrix() @ Rj
        raw, _ = stereo.depth_at(img_i, img_j, K, Ri, -Ri @ Ci, Re, -Re @ Cj, uv, p)
        cal, _ = stereo.depth_at(img_i, img_j, K, Ri, -Ri @ Ci, Re, -Re @ Cj, uv, p, z_ground=z_ground)
        ok = np.isfinite(raw) & np.isfinite(cal) & np.isfinite(exact)
        assert ok.mean() > 0.9
        assert sign * np.median(raw[ok] / z_ground[ok] - 1) > 0.02  # the error is provoked
        assert abs(np.median(cal[ok] / z_ground[ok] - 1)) < 0.005
        e_cal = np.median(np.abs(cal[ok] / z_ground[ok] - 1))
        e_exact = np.median(np.abs(exact[ok] / z_ground[ok] - 1))
        assert e_cal < 1.5 * e_exact
