"""Errors of the built artifacts against the generated truth (checks and benchmarks only; stages never call this)."""

from __future__ import annotations

import json

import numpy as np
from scipy.spatial.transform import Rotation

from aatrack_core import schema
from aatrack_core.layout import Layout


def align(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> tuple[float, np.ndarray, np.ndarray]:
    """s, R, t minimising |s R src + t - dst| (Umeyama; Kabsch rotation from scipy)."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    rot, _ = Rotation.align_vectors(b, a)
    R = rot.as_matrix()
    s = float(np.sum(b * (a @ R.T)) / np.sum(a * a)) if with_scale else 1.0
    return s, R, md - s * R @ ms


def reconstruction(layout: Layout) -> dict:
    """Registered fraction, camera-centre errors, scale error and ground-normal error against truth/."""
    truth = schema.read_parquet(layout.truth / "poses.parquet", "truth_poses").to_pydict()
    sfm = schema.read_parquet(layout.poses_sfm, "poses").to_pydict()
    gnd = schema.read_parquet(layout.poses, "poses").to_pydict()
    plane = json.loads(layout.ground_plane.read_text())
    reg = np.array(sfm["registered"])
    T = np.array(truth["centre"])[reg]
    path = float(np.sum(np.linalg.norm(np.diff(np.array(truth["centre"]), axis=0), axis=1)))
    alt = float(np.median(np.array(truth["centre"])[:, 2]))
    S = np.array(sfm["centre"])[reg]
    s_true, R1, t1 = align(S, T, True)
    e_sim = np.linalg.norm(s_true * S @ R1.T + t1 - T, axis=1)
    G = np.array(gnd["centre"])[reg]
    _, R2, t2 = align(G, T, False)
    e_rig = np.linalg.norm(G @ R2.T + t2 - T, axis=1)
    n_est = R2 @ np.array([0.0, 0.0, 1.0])
    normal_err = float(np.rad2deg(np.arccos(np.clip(n_est[2], -1, 1))))
    return {
        "registered_fraction": float(reg.mean()),
        "trajectory_length_m": path,
        "camera_error_sim3_rms_m": float(np.sqrt(np.mean(e_sim ** 2))),
        "camera_error_sim3_pct_of_path": float(100 * np.sqrt(np.mean(e_sim ** 2)) / path),
        "camera_error_metric_rms_m": float(np.sqrt(np.mean(e_rig ** 2))),
        "camera_error_metric_pct_of_altitude": float(100 * np.sqrt(np.mean(e_rig ** 2)) / alt),
        "scale_error_pct": float(100 * (plane["scale"] / s_true - 1)),
        "ground_normal_error_deg": normal_err,
    }


def depth(layout: Layout, every: int = 1) -> dict:
    """Depth maps against truth depth: ground AbsRel, structure recall, false structure on pure ground."""
    from aatrack_core.depth import DepthMaps
    from aatrack_core.geometry import qvec_to_rotmat

    cam = json.loads((layout.truth / "camera.json").read_text())
    tp = schema.read_parquet(layout.truth / "poses.parquet", "truth_poses").to_pydict()
    dm = DepthMaps(layout.depth, cache_frames=2)
    st = cam["depth_stride"]
    rel, s_hit, s_tot, g_false, g_tot = [], 0, 0, 0, 0
    frames = dm.frames()[::every]
    for f in frames:
        if not dm.rows["has_depth"][dm.index[f]]:
            continue
        with np.load(layout.truth / "depth" / f"{f:06d}.npz") as z:
            dt = z["depth"].astype(np.float64)
            veh = np.unpackbits(z["vehicle"])[: dt.size].reshape(dt.shape).astype(bool)
        v, u = np.mgrid[0:dt.shape[0], 0:dt.shape[1]]
        uv = np.column_stack([u.ravel() * st + st // 2 + 0.5, v.ravel() * st + st // 2 + 0.5])
        R = qvec_to_rotmat(tp["qvec"][f])
        C = np.array(tp["centre"][f])
        ray = np.column_stack([(uv[:, 0] - cam["cx"]) / cam["fx"], (uv[:, 1] - cam["cy"]) / cam["fy"], np.ones(len(uv))])
        z_world = C[2] + dt.ravel() * (ray @ R)[:, 2]
        ok = (dt.ravel() > 0) & ~veh.ravel()
        ground = ok & (z_world < 0.15)
        struct = ok & (z_world >= 2.0)
        ours = dm.at(f, uv)
        g = dm.grid(f)
        s = g["stride"]
        ci = np.clip((uv[:, 0] // s).astype(int), 0, g["depth"].shape[1] - 1)
        ri = np.clip((uv[:, 1] // s).astype(int), 0, g["depth"].shape[0] - 1)
        mark = g["structure"][ri, ci]
        gm = ground & np.isfinite(ours)
        rel.append(np.abs(ours[gm] - dt.ravel()[gm]) / dt.ravel()[gm])
        s_hit += int((mark & struct).sum())
        s_tot += int(struct.sum())
        g_false += int((mark & ground).sum())
        g_tot += int(ground.sum())
    r = np.concatenate(rel) if rel else np.array([np.nan])
    return {
        "frames_evaluated": len(frames),
        "ground_median_abs_rel_pct": float(100 * np.median(r)),
        "structure_marked_nearer_pct": float(100 * s_hit / max(s_tot, 1)),
        "ground_marked_structure_pct": float(100 * g_false / max(g_tot, 1)),
        "structure_pixels": s_tot,
        "ground_pixels": g_tot,
    }
