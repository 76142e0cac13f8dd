"""Errors of the built artifacts against the generated truth (checks and benchmarks only; stages never call this)."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
from scipy.spatial.transform import Rotation

from aatrack_core import schema
from aatrack_core.geometry import qvec_to_rotmat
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
    # the ground's normal as each camera sees it, estimated against true: independent of the path's shape (a
    # rigid fit of a nearly straight forward path leaves its roll about the path free)
    up_est = np.array([qvec_to_rotmat(q)[:, 2] for q in np.array(gnd["qvec"])[reg]])
    up_true = np.array([qvec_to_rotmat(q)[:, 2] for q in np.array(truth["qvec"])[reg]])
    per_frame = np.rad2deg(np.arccos(np.clip(np.einsum("ni,ni->n", up_est, up_true), -1, 1)))
    normal_err = float(np.mean(per_frame))
    return {
        "registered_fraction": float(reg.mean()),
        "trajectory_length_m": path,
        "camera_error_sim3_rms_m": float(np.sqrt(np.mean(e_sim ** 2))),
        "camera_error_sim3_pct_of_path": float(100 * np.sqrt(np.mean(e_sim ** 2)) / path),
        "camera_error_metric_rms_m": float(np.sqrt(np.mean(e_rig ** 2))),
        "camera_error_metric_pct_of_altitude": float(100 * np.sqrt(np.mean(e_rig ** 2)) / alt),
        "scale_error_pct": float(100 * (plane["scale"] / s_true - 1)),
        "ground_normal_error_deg": normal_err,
        "ground_normal_error_worst_deg": float(per_frame.max()),
    }


def _terrain(layout: Layout):
    """The generator's relief (truth/ground.json), or the flat datum."""
    from aatrack_core.ground import FLAT, Ground

    p = layout.truth / "ground.json"
    return Ground.from_json(json.loads(p.read_text())) if p.exists() else FLAT


def ground_shape(layout: Layout) -> dict:
    """The built ground (plane and height field) against the true terrain, its scale taken out: the build's ground
    frame is mapped onto the truth's by the similarity of the camera centres, and at every point the cloud gave the
    ground (``ground_inlier``) the built ground's height is compared with the true terrain's under it. Also the
    plane alone (z = 0 of the ground frame), the ground the build had without the height field."""
    from aatrack_core.ground import Ground

    truth = schema.read_parquet(layout.truth / "poses.parquet", "truth_poses").to_pydict()
    gnd = schema.read_parquet(layout.poses, "poses").to_pydict()
    reg = np.array(gnd["registered"])
    # the rotation from the cameras' orientations (a straight path's centres leave its roll free), then the scale
    # and shift from their centres
    M = sum(qvec_to_rotmat(qt).T @ qvec_to_rotmat(qb) for qt, qb in zip(np.array(truth["qvec"])[reg],
                                                                           np.array(gnd["qvec"])[reg]))
    U, _, Vt = np.linalg.svd(M)
    R_ = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    G, T = np.array(gnd["centre"])[reg], np.array(truth["centre"])[reg]
    Gc, Tc = G - G.mean(0), T - T.mean(0)
    s_ = float(np.sum(Tc * (Gc @ R_.T)) / np.sum(Gc * Gc))
    t_ = T.mean(0) - s_ * R_ @ G.mean(0)
    pts = schema.read_parquet(layout.points, "points", columns=["xyz", "ground_inlier"]).to_pydict()
    xyz = np.array(pts["xyz"]).reshape(-1, 3)[np.array(pts["ground_inlier"], bool)]
    built = Ground.load(layout.ground_plane)
    terrain = _terrain(layout)
    out = {}
    for name, X in (("local", built.lift(xyz[:, :2])), ("plane", Ground().lift(xyz[:, :2])), ("points", xyz)):
        e = terrain.above(s_ * X @ R_.T + t_)
        # the mean is the whole model's height offset (a focal length off by 1 % puts the ground 1 % of the
        # altitude too deep); the spread about it is the ground's shape
        out[f"{name}_offset_m"] = float(np.mean(e))
        out[f"{name}_shape_rms_m"] = float(np.std(e))
        out[f"{name}_shape_p95_m"] = float(np.percentile(np.abs(e - e.mean()), 95))
    out["ground_points"] = int(len(xyz))
    return out


def depth(layout: Layout, every: int = 1, rescale: float = 1.0) -> dict:
    """Depth maps against truth depth: ground AbsRel, structure recall, false structure on pure ground.
    ``rescale``: the built depths are divided by it first (1 + the scale error: the maps' geometry alone)."""
    from aatrack_core.depth import DepthMaps

    cam = json.loads((layout.truth / "camera.json").read_text())
    tp = schema.read_parquet(layout.truth / "poses.parquet", "truth_poses").to_pydict()
    terrain = _terrain(layout)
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
        Xw = C + dt.ravel()[:, None] * (ray @ R)
        z_world = terrain.above(Xw)  # height above the true ground
        ok = (dt.ravel() > 0) & ~veh.ravel()
        ground = ok & (z_world < 0.15)
        struct = ok & (z_world >= 2.0)
        ours = dm.at(f, uv) / rescale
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


def detection_objects(of: dict, det: dict) -> list:
    """The truth object each detection box came from (same frame, same box), None where none did."""
    key = {}
    for o, f, d, b in zip(of["oid"], of["frame"], of["detected"], of["det_box"]):
        if d:
            key[(f, tuple(int(round(v)) for v in b))] = o
    return [key.get((f, (int(x), int(y), int(w), int(h)))) for f, x, y, w, h in
            zip(det["frame"], det["x"], det["y"], det["w"], det["h"])]


def _moving(objs: dict) -> set:
    """The objects the truth has move."""
    return {o for o, mv in zip(objs["oid"], objs["moving"]) if mv}


def _truth_moving(moving: set, det_oid: list) -> set:
    """The moving objects the tracks are scored on: those with at least 5 detected boxes."""
    n_det = Counter(o for o in det_oid if o is not None)
    return {o for o in moving if n_det[o] >= 5}


def tracks(layout: Layout) -> dict:
    """Tracks against truth: IDF1, moving-object selection precision/recall, occlusion-flag F1, counts."""
    from scipy.optimize import linear_sum_assignment

    of = schema.read_parquet(layout.truth / "object_frames.parquet", "truth_object_frames").to_pydict()
    objs = schema.read_parquet(layout.truth / "objects.parquet", "truth_objects").to_pydict()
    det = schema.read_parquet(layout.detections, "detections").to_pydict()
    tr = schema.read_parquet(layout.tracks, "tracks").to_pydict()
    det_oid = detection_objects(of, det)
    vis = {(o, f): v for o, f, v in zip(of["oid"], of["frame"], of["visible_fraction"])}
    moving = _moving(objs)
    truth_moving = _truth_moving(moving, det_oid)
    # detected boxes of the moving objects per track (the moving selection and the why of the misses)
    tids = sorted(set(tr["track_id"]))
    gt = sorted(truth_moving)
    M = np.zeros((len(tids), len(gt)))
    ti = {t: i for i, t in enumerate(tids)}
    gi = {g: i for i, g in enumerate(gt)}
    for t, src, d in zip(tr["track_id"], tr["source"], tr["det_id"]):
        if src != "detected":
            continue
        o = det_oid[d]
        if o in gi:
            M[ti[t], gi[o]] += 1
    r, c = linear_sum_assignment(-M) if M.size else ([], [])
    ident = identity_metrics(tr, det, det_oid, gi)
    # moving selection: each track's majority object
    major = {t: (gt[int(np.argmax(M[ti[t]]))] if M[ti[t]].sum() else None) for t in tids}
    sel_tp = len({o for o in major.values() if o in truth_moving})
    precision = sum(1 for o in major.values() if o in truth_moving) / max(len(tids), 1)
    recall = sel_tp / max(len(truth_moving), 1)
    # occlusion flags on rows whose object is known and in the image
    tp = fp = fn = 0
    fp_by: dict[str, int] = {}
    for t, f, occ, ev in zip(tr["track_id"], tr["frame"], tr["occluded"], tr["evidence"]):
        o = major.get(t)
        v = vis.get((o, f))
        if o is None or v is None:
            continue
        true_occ = v < 0.9
        if occ and not true_occ:
            fp_by[ev] = fp_by.get(ev, 0) + 1
        tp += occ and true_occ
        fp += occ and not true_occ
        fn += (not occ) and true_occ
    # with no occluded row in the truth the F1 score is undefined (any false flag would make it 0): None, and the
    # false flags are counted beside it
    f1 = 2 * tp / max(2 * tp + fp + fn, 1) if tp + fn else None
    occ_objects = {o for o in truth_moving if any(vis.get((o, f), 1) < 0.9 for f in range(10 ** 4) if (o, f) in vis)}
    why = _why(layout, truth_moving, major, M, r, c, det_oid, of, tr, moving)
    why["occlusion_false_flags_by_evidence"] = fp_by
    return {
        "idf1": ident["idf1"], "hota": ident["hota"], "moving_precision": precision, "moving_recall": recall,
        "occlusion_f1": f1, "occlusion_precision": tp / max(tp + fp, 1), "occlusion_recall": tp / max(tp + fn, 1),
        "occlusion_false_flags": fp, "occlusion_true_rows": tp + fn,
        "tracks": len(tids), "tracks_occluded": len({t for t, o in zip(tr["track_id"], tr["occluded"]) if o}),
        "truth_moving_objects": len(truth_moving), "truth_occluded_objects": len(occ_objects),
        "why": why,
    }


def identity_metrics(tr: dict, det: dict, det_oid: list, gt_index: dict) -> dict:
    """IDF1 and HOTA by TrackEval over the detected boxes of the truth's moving objects (``gt_index``: object ->
    0-based id) against the tracks' detected rows; similarity is the boxes' IoU (a detected row's box is its
    detection's, so a track's own object overlaps it by 1)."""
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):  # TrackEval announces the dataset readers it could not import
        from trackeval.datasets._base_dataset import _BaseDataset
        from trackeval.metrics import HOTA, Identity
    frames = sorted(set(det["frame"]) | set(tr["frame"]))
    fi = {f: k for k, f in enumerate(frames)}
    g_ids, g_box = [[] for _ in frames], [[] for _ in frames]
    for i, o in enumerate(det_oid):
        if o in gt_index:
            k = fi[det["frame"][i]]
            g_ids[k].append(gt_index[o])
            g_box[k].append([det["x"][i], det["y"][i], det["w"][i], det["h"][i]])
    tids = {t: k for k, t in enumerate(sorted(set(tr["track_id"])))}
    t_ids, t_box = [[] for _ in frames], [[] for _ in frames]
    for t, f, src, x, y, w, h in zip(tr["track_id"], tr["frame"], tr["source"], tr["x"], tr["y"], tr["w"], tr["h"]):
        if src == "detected":
            t_ids[fi[f]].append(tids[t])
            t_box[fi[f]].append([x, y, w, h])
    sim = [_BaseDataset._calculate_box_ious(np.array(a, float).reshape(-1, 4), np.array(b, float).reshape(-1, 4))
           for a, b in zip(g_box, t_box)]
    data = {"num_timesteps": len(frames), "num_gt_ids": len(gt_index), "num_tracker_ids": len(tids),
            "num_gt_dets": sum(map(len, g_ids)), "num_tracker_dets": sum(map(len, t_ids)),
            "gt_ids": [np.array(a, int) for a in g_ids], "tracker_ids": [np.array(a, int) for a in t_ids],
            "similarity_scores": sim}
    idf1 = Identity({"PRINT_CONFIG": False}).eval_sequence(data)["IDF1"]
    hota = HOTA().eval_sequence(data)["HOTA"]
    return {"idf1": float(idf1), "hota": float(np.mean(hota))}


def _pieces(t: np.ndarray, link_s: float, stitch_s: float, min_det: int) -> str:
    """How an object's detection times (seconds) break up: the pieces that linking could make (gaps up to
    ``link_s``), the longest, and the longest time unseen between pieces against what stitching bridges."""
    gaps = np.diff(t)
    cuts = np.flatnonzero(gaps > link_s + 1e-6)
    sizes = np.diff(np.r_[0, cuts + 1, len(t)])
    if len(sizes) == 1:
        return f"one piece of {sizes[0]} boxes (tracks keep {min_det} or more), dropped or too still"
    unseen = float(gaps[cuts].max())
    return (f"{len(sizes)} pieces, the longest {sizes.max()} boxes (tracks keep {min_det} or more), unseen for up "
            f"to {unseen:.1f} s between them (stitching bridges {stitch_s:g} s)")


def _why(layout: Layout, truth_moving, major, M, r, c, det_oid, of, tr, moving) -> dict:
    """Where the tracks' figures lose against the truth, per cause (the sweep report's "why" for a miss).

    Moving recall: each missed object with its detections and how far it truly moved while detected, and whether
    its detections are in no kept track (dropped: too short, or too still for the moving rule; how its detections
    break into pieces, ``_pieces``) or in a track whose majority is another object. IDF1: the moving objects'
    detected boxes in no kept track, and those in a kept track matched to another identity (merges and
    switches), and each track holding another object's boxes (``_merges``)."""
    from .tracks import Config as TracksConfig

    tc = TracksConfig()
    built = {}  # the build's own values where its effective config states them
    if layout.effective_config.exists():
        built = json.loads(layout.effective_config.read_text()).get("stages", {}).get("tracks", {})
    rule_m = float(built.get("moving_min_extent_m", tc.moving_min_extent_m))
    min_det = int(built.get("min_detections", tc.min_detections))
    link_s = float(built.get("link_max_gap_s", tc.link_max_gap_s))
    stitch_s = float(built.get("stitch_max_s", tc.stitch_max_s))
    time_s = np.asarray(schema.read_parquet(layout.frames, "frames").column("time_s").to_numpy(), float)
    where: dict[int, set] = {}
    for t, src, d in zip(tr["track_id"], tr["source"], tr["det_id"]):
        if src == "detected" and det_oid[d] is not None:
            where.setdefault(det_oid[d], set()).add(t)
    pos: dict[int, list] = {}
    seen: dict[int, list] = {}
    for o, f, d, g in zip(of["oid"], of["frame"], of["detected"], of["ground_xy"]):
        if d and o in truth_moving:
            pos.setdefault(o, []).append(g)
            seen.setdefault(o, []).append(time_s[f])
    recalled = set(major.values())
    missed = []
    for o in sorted(truth_moving - recalled):
        P = np.asarray(pos.get(o, [[0.0, 0.0]]), float)
        moved = float(np.max(np.linalg.norm(P[:, None] - P[None], axis=2)))
        n = sum(1 for x in det_oid if x == o)
        if o in where:
            reason = "its detections are in tracks another object dominates"
        elif moved < rule_m:
            reason = f"moved {moved:.1f} m while detected, under the moving rule's {rule_m:g} m"
        else:
            pieces = _pieces(np.sort(seen.get(o, [])), link_s, stitch_s, min_det)
            reason = f"its detections are in no kept track: {pieces}"
        missed.append({"oid": int(o), "detections": n, "moved_m": round(moved, 2), "reason": reason})
    total = sum(1 for x in det_oid if x in truth_moving)
    in_tracks = int(M.sum())
    matched = float(M[r, c].sum()) if M.size else 0.0
    return {"missed_moving": missed, "moving_boxes": total,
            "moving_boxes_in_no_track": total - in_tracks,
            "moving_boxes_in_other_identity": int(in_tracks - matched),
            "merges": _merges(tr, det_oid, moving)}


def _merges(tr: dict, det_oid: list, moving: set) -> list[dict]:
    """The tracks that hold another object's detected boxes besides their own (the object most of their boxes
    are): per such track and other object, the boxes and their first and last frames, whether the truth has that
    object move (``moving``; a parked one, or a box of no object, ``None``, costs the track's precision), most
    boxes first."""
    rows: dict[int, list] = {}
    for t, f, src, d in zip(tr["track_id"], tr["frame"], tr["source"], tr["det_id"]):
        if src == "detected":
            rows.setdefault(t, []).append((det_oid[d], f))
    out = []
    for t, rs in rows.items():
        own = _majority([o for o, _ in rs])
        for o in sorted({o for o, _ in rs if o != own}, key=lambda o: (o is None, o or 0)):
            fs = [f for x, f in rs if x == o]
            out.append({"track": int(t), "object": own, "object_moving": own in moving, "other": o,
                        "other_moving": o in moving,
                        "boxes": len(fs), "frames": [int(min(fs)), int(max(fs))]})
    return sorted(out, key=lambda x: -x["boxes"])


def identity_splits(layout: Layout, m, cfg) -> list[dict]:
    """Where stitching left a moving object of the truth in pieces (the check's "why" for a missed IDF1): each pair
    of the object's consecutive tracklets (linking's, most of whose boxes are the object's) whose boxes ended in
    different kept tracks, or one of them in none, with the rule ``tracks.join_cost`` names for refusing the join
    under the build's tracks config ``cfg``; "joinable" where it allows it and stitching's greedy choice joined an
    end elsewhere. It runs linking again (the boxes' colours read the frames)."""
    from . import tracks as T

    of = schema.read_parquet(layout.truth / "object_frames.parquet", "truth_object_frames").to_pydict()
    objs = schema.read_parquet(layout.truth / "objects.parquet", "truth_objects").to_pydict()
    tr = schema.read_parquet(layout.tracks, "tracks").to_pydict()
    frames, det, cams, depth = T.stage_inputs(layout)
    _, pieces, ends, plausible = T.tracklet_pieces(cfg, layout, m, frames, det, cams, depth)
    det_oid = detection_objects(of, det)
    truth_moving = _truth_moving(_moving(objs), det_oid)
    track_of = {d: t for t, src, d in zip(tr["track_id"], tr["source"], tr["det_id"]) if src == "detected"}
    fps = m.sample_rate_hz
    own: dict[int, list[int]] = {}  # object -> its tracklets (indices into pieces) in time order
    for k, g in enumerate(pieces):
        ids = [det_oid[i] for i in g]
        o = _majority(ids)
        if o in truth_moving and 2 * ids.count(o) > len(g):
            own.setdefault(o, []).append(k)
    out = []
    for o, ks in sorted(own.items()):
        ks.sort(key=lambda k: (ends[k]["f0"], ends[k]["f1"]))
        for a, b in zip(ks, ks[1:]):
            ta, tb = (_majority([track_of.get(i) for i in pieces[k]]) for k in (a, b))
            if ta == tb:
                continue
            cost, rule = T.join_cost(ends[a], ends[b], cfg, fps, plausible)
            f1, f0 = int(ends[a]["f1"]), int(ends[b]["f0"])
            out.append({"oid": int(o), "frames": [f1, f0], "hidden_s": round((f0 - f1) / fps, 2),
                        "boxes": [len(pieces[a]), len(pieces[b])], "tracks": [ta, tb],
                        "rule": "joinable" if cost is not None else rule})
    return out


def splits_text(splits: list[dict], shown: int = 6) -> str:
    """``identity_splits`` in one line: how many, per rule, and the first ``shown`` of them."""
    if not splits:
        return "no moving object split between tracks"
    rules = Counter(x["rule"] for x in splits)
    head = ", ".join(f"{r} {n}" for r, n in rules.most_common())
    each = "; ".join(f"object {x['oid']} frames {x['frames'][0]}-{x['frames'][1]} ({x['hidden_s']:g} s): {x['rule']}"
                     for x in splits[:shown])
    more = f"; {len(splits) - shown} more" if len(splits) > shown else ""
    return f"{len(splits)} splits of moving objects between tracks, by the rule refusing the join ({head}): {each}{more}"


def merges_text(merges: list[dict], shown: int = 4) -> str:
    """``_merges`` in one line: the tracks holding the most boxes of another object."""
    if not merges:
        return "no track holds another object's boxes"

    def name(o, mv):
        return _object(o) + ("" if mv or o is None else ", not moving")

    each = "; ".join(f"track {x['track']} ({name(x['object'], x['object_moving'])}) holds {x['boxes']} boxes of "
                     f"{name(x['other'], x['other_moving'])}, frames "
                     f"{x['frames'][0]}-{x['frames'][1]}" for x in merges[:shown])
    more = f"; {len(merges) - shown} more" if len(merges) > shown else ""
    return f"{len(merges)} times a track holds another object's boxes: {each}{more}"


def _object(o) -> str:
    return "no object" if o is None else f"object {o}"


def _majority(xs: list):
    """The most frequent item (the first seen of a tie)."""
    return Counter(xs).most_common(1)[0][0]
