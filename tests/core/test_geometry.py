import numpy as np
import pycolmap

from aatrack_core.geometry import intrinsics_matrix, look_at, pixel_to_plane, project, qvec_to_rotmat, rotmat_to_qvec


def test_quaternions_match_colmap():
    rng = np.random.default_rng(0)
    for _ in range(20):
        R = look_at(rng.normal(size=3) * 20 + [0, 0, 30], rng.normal(size=3), rng.normal() * 0.2)
        q = rotmat_to_qvec(R)
        x, y, z, w = pycolmap.Rotation3d(R).quat  # pycolmap stores (x, y, z, w)
        assert np.allclose(q, np.sign(w) * np.array([w, x, y, z]), atol=1e-9)
        assert np.allclose(qvec_to_rotmat(q), R, atol=1e-9)


def test_look_at_axes_follow_colmap():
    R = look_at(np.array([0.0, -10.0, 10.0]), np.zeros(3))
    assert np.allclose(R[0], [1, 0, 0])  # x right = east when looking north
    assert R[1, 2] < 0  # y points down (negative world z component)


def test_pixel_to_plane_inverts_projection():
    K = intrinsics_matrix(600, 600, 480, 270)
    R = look_at(np.array([5.0, -20.0, 18.0]), np.array([0.0, 0.0, 0.0]), 0.05)
    t = -R @ np.array([5.0, -20.0, 18.0])
    X = np.column_stack([np.random.default_rng(1).uniform(-10, 10, (50, 2)), np.zeros(50)])
    uv, z = project(K, R, t, X)
    Xb, zb = pixel_to_plane(K, R, t, uv)
    assert np.allclose(Xb, X, atol=1e-6) and np.allclose(zb, z, atol=1e-6)
