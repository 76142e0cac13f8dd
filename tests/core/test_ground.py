"""The local ground: a height field on the plane, its ray intersection, and its robust fit."""

import numpy as np

from aatrack_core.depth import ground_depth
from aatrack_core.geometry import intrinsics_matrix, look_at, pixel_to_plane, project
from aatrack_core.ground import FLAT, Ground, fit


def _relief(xy, amplitude=2.0, wavelength=200.0):
    x, y = xy[:, 0], xy[:, 1]
    k = 2 * np.pi / wavelength
    return amplitude * (np.sin(k * x + 0.3) * np.cos(k * y / 1.3 + 1.0) + 0.5 * np.sin(k * (x + y) / 0.7)) / 1.5


def _camera(C, target):
    R = look_at(np.asarray(C, float), np.asarray(target, float), 0.03)
    return intrinsics_matrix(700, 700, 480, 270), R, -R @ np.asarray(C, float)


def _field(amplitude=2.0):
    g = np.arange(-200, 201, 5.0)
    xx, yy = np.meshgrid(g, g)
    z = _relief(np.column_stack([xx.ravel(), yy.ravel()]), amplitude).reshape(xx.shape)
    return Ground(-200.0, -200.0, 5.0, z)


def test_flat_ground_is_the_plane_bit_for_bit():
    K, R, t = _camera([10.0, -40.0, 30.0], [0.0, 0.0, 0.0])
    uv = np.random.default_rng(0).uniform([0, 0], [960, 540], (200, 2))
    for h in (0.0, 0.75):
        X, s = FLAT.intersect(K, R, t, uv, h)
        X0, s0 = pixel_to_plane(K, R, t, uv, (0.0, 0.0, 1.0, h))
        assert np.array_equal(X, X0) and np.array_equal(s, s0)
    assert Ground.from_json(None).flat and Ground.from_json(FLAT.to_json()).flat


def test_intersection_inverts_projection_on_relief():
    g = _field()
    rng = np.random.default_rng(1)
    for C, target in (([0.0, -60.0, 25.0], [0.0, 0.0, 0.0]), ([30.0, 10.0, 50.0], [30.0, 12.0, 0.0])):
        K, R, t = _camera(C, target)
        xy = np.asarray(target[:2]) + rng.uniform(-15, 15, (100, 2))
        for h in (0.0, 0.75):
            X = g.lift(xy, h)
            uv, z = project(K, R, t, X)
            Xb, zb = g.intersect(K, R, t, uv, h)
            assert np.abs(Xb - X).max() < 1e-3 and np.abs(zb - z).max() < 1e-3
            if h == 0.0:
                assert np.abs(ground_depth(K, R, t, uv, g) - z).max() < 1e-3
    # the plane alone misses the relief by metres: the case the height field is for
    K, R, t = _camera([0.0, -60.0, 25.0], [0.0, 0.0, 0.0])
    uv, z = project(K, R, t, g.lift(rng.uniform(-15, 15, (100, 2))))
    assert np.abs(ground_depth(K, R, t, uv) - z).max() > 0.5


def test_json_round_trip():
    g = _field()
    back = Ground.from_json(g.to_json())
    xy = np.random.default_rng(2).uniform(-250, 250, (500, 2))
    assert np.abs(back.height(xy) - g.height(xy)).max() < 1e-4


def test_fit_follows_relief_and_ignores_what_stands_on_it():
    """Ground points (clumped, or spread) with noise and a third as many points metres up (canopies, roofs): the
    field follows 2 m of gentle relief (300 m waves: a slope change of about a percent per 10 m cell, what
    ``cloud.Config.surface_bend`` expects) and keeps a flat ground flat. Measured: 0.015, 0.063 and 0.015 m RMS on
    relief, 0.014 and 0.035 m on flat ground."""
    rng = np.random.default_rng(1)
    n = 3000
    for amplitude, noise, clumped, bar in ((2.0, 0.05, False, 0.04), (2.0, 0.3, False, 0.12), (2.0, 0.05, True, 0.04),
                                           (0.0, 0.05, True, 0.04), (0.0, 0.3, True, 0.08)):
        if clumped:
            centres = rng.uniform(-150, 150, (60, 2))
            xy = centres[rng.integers(60, size=n)] + rng.normal(0, 12, (n, 2))
        else:
            xy = rng.uniform(-150, 150, (n, 2))
        z = _relief(xy, amplitude, 300.0) + rng.normal(0, noise, n)
        txy = rng.uniform(-150, 150, (n // 2, 2))
        tz = _relief(txy, amplitude, 300.0) + rng.uniform(1.5, 12, n // 2)
        P = np.vstack([np.column_stack([xy, z]), np.column_stack([txy, tz])])
        g, support = fit(P, 10.0, max(0.15, 2.5 * noise), 0.01, np.full(len(P), noise))
        q = xy[rng.integers(n, size=2000)]
        err = g.height(q) - _relief(q, amplitude, 300.0)
        rms = float(np.sqrt(np.mean(err ** 2)))
        assert rms < bar, (amplitude, noise, clumped, rms)
        assert support[:n].mean() > 0.95 and support[n:].mean() < 0.02, (amplitude, noise, clumped)
        if amplitude:  # the plane alone would miss by the relief itself
            assert np.sqrt(np.mean(_relief(q, amplitude, 300.0) ** 2)) > 10 * rms


def test_noisy_points_keep_to_the_plane():
    """The same few points moved 1 m: well measured, the field follows them; measured to 1 m, it barely moves
    (each point weighs 1 / sigma², the bending prior does not change). Measured: 1.08 m at the centre against 0.40 m."""
    rng = np.random.default_rng(3)
    xy = rng.uniform(-60, 60, (2000, 2))
    z = np.where(np.hypot(xy[:, 0], xy[:, 1]) < 20, 1.0, 0.0)  # a 1 m bump, 40 m across
    P = np.column_stack([xy, z])
    sharp, _ = fit(P, 10.0, 1.5, 0.01, np.full(len(P), 0.05))
    vague, _ = fit(P, 10.0, 1.5, 0.01, np.full(len(P), 1.0))
    centre = np.zeros((1, 2))
    assert sharp.height(centre)[0] > 0.6 and vague.height(centre)[0] < 0.5 * sharp.height(centre)[0]


def test_a_cuboid_stands_on_the_ground_under_it():
    g = _field()
    xy, dims = np.array([37.0, -12.0]), (4.5, 1.8, 1.5)
    c = g.cuboid(xy, 0.4, dims)
    base = c[:, 2].min()
    assert base == g.height(xy[None])[0] and np.allclose(c[:, 2].max() - base, dims[2])
    assert np.allclose(c[:, :2].mean(0), xy) and np.array_equal(FLAT.cuboid(xy, 0.4, dims)[:, 2] + base, c[:, 2])
