"""Stage ``depth``: bake a depth map approximation for every registered frame.

The ground is dense and exact: pixel -> ground plane (SPEC eqs. 4-6). Above it,
the filtered cloud's above-ground points are clustered (DBSCAN) and each
cluster becomes a solid convex hull (trees, buildings), written as
``depth/structure.ply`` and ray-cast per frame with Open3D. Points seen in only two
images are left out; pieces with few points, above vehicle height and well fitted
(a canopy seen in part, at the image border) are grown instead of shrunk. (A height field of
columns was tried first: on the tiny sequence it marked 11 % of pure ground
as structure at 83 % structure recall; hulls gave 3 % at 75 %.)
Frames are baked on a grid of one ray per stride x stride pixels; the reader
(``aatrack_core.depth``) recomputes ground depth exactly at any pixel.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from aatrack_core import manifest as mf
from aatrack_core import schema
from aatrack_core.depth import ground_depth
from aatrack_core.fsutil import publish, remove
from aatrack_core.geometry import intrinsics_matrix, pixel_rays, qvec_to_rotmat
from aatrack_core.layout import Layout
from aatrack_core.ui import info, progress

CODE = ("aatrack_core.depth", "aatrack_core.o3d")


@dataclass(frozen=True)
class Config:
    grid_width: int = 480
    """Rays per image row; stride = ceil(image width / grid_width) pixels per cell."""
    min_height_m: float = 1.0
    """Points higher than this above the plane are structure."""
    cluster_eps_m: float = 1.0
    """DBSCAN neighbour distance: structure points closer than this belong to one object."""
    cluster_min_points: int = 5
    """DBSCAN core size; smaller groups of structure points are noise."""
    max_piece_m: float = 10.0
    """Clusters wider than this are split (recursively, at the median of their widest axis) into convex pieces,
    so neighbouring canopies and non-convex buildings are not bridged by one hull."""
    grow_m: float = -0.5
    """Push hull vertices outwards by this much; negative shrinks (the outermost points of a canopy are the
    noisiest: on seq0, every 10th frame, -0.5 m gave 87 % structure recall at 2.5 % false structure,
    -0.35 m 91 % at 3.2 %, -0.2 m 94 % at 4.1 %)."""
    min_track_length: int = 3
    """Structure points seen in fewer images are left out: two-view points are poorly constrained (on seq1 the
    two clusters made of them floated 16-18 m up, three times nearer the camera than the surface they belonged to,
    and hid cars on the road; on its own the rule moves seq1's occlusion F1 from 0.822 to 0.824)."""
    sparse_points: int = 40
    """A piece with fewer points than this is an object seen only in part (a canopy at the image border, in view
    for a few seconds): its points cover less than the object, so its hull is grown by ``grow_sparse_m`` instead
    of shrunk by ``grow_m`` ..."""
    grow_sparse_m: float = 0.25
    """... by this much (occlusion F1 seq0 / seq1 of the tracks stage, measured against the generated truth:
    0.25 m 0.902 / 0.910; before, sparse pieces shrunk like the others, 0.902 / 0.822; with 60 points instead of
    40: kept as they are 0.900 / 0.873, grown 0.15 m 0.899 / 0.905, 0.25 m 0.899 / 0.910, 0.5 m 0.895 / 0.910) ..."""
    sparse_min_height_m: float = 3.2
    """... when it lies above the tallest vehicle (its lowest tenth of points higher than this: a vehicle that
    waited long enough to be reconstructed must not grow over the road) ..."""
    sparse_max_error_px: float = 1.0
    """... and its points fit their images well (median reprojection error below this: a piece floating in front
    of a tree, triangulated from a passing vehicle, had 1.14 px against 0.3-0.7 px on real canopies). Seq1 with
    0.5 m and 60 points: neither rule 0.661, the height rule alone 0.675, both 0.910."""
    structure_label_m: float = 0.5
    """A ray's first hit counts as structure when it is this far nearer than the ground."""
    max_ground_range_m: float = 400.0
    """Ground farther than this from the camera is marked invalid."""


def outputs(layout: Layout) -> list[Path]:
    return [layout.depth]


def structure_mesh(xyz: np.ndarray, error: np.ndarray, cfg: Config) -> tuple[np.ndarray, np.ndarray, int]:
    """Solid surfaces for the structure above the ground: one convex hull per DBSCAN cluster of above-ground points.

    Tree canopies and buildings are close to convex, so a hull makes a canopy solid where the sparse cloud
    has only its surface points; separate trees stay separate as long as their points are further than
    ``cluster_eps_m`` apart. ``error`` (the points' reprojection errors) lets sparse pieces grow (see
    ``Config.sparse_points``). Returns vertices, triangles and the number of clusters.
    """
    from scipy.spatial import ConvexHull, QhullError

    from aatrack_core.o3d import o3d

    above = xyz[:, 2] > cfg.min_height_m
    S = xyz[above]
    err = np.asarray(error)[above]
    if len(S) < 4:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), 0
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(S))
    lab = np.asarray(pc.cluster_dbscan(eps=cfg.cluster_eps_m, min_points=cfg.cluster_min_points))
    pieces = []
    todo = [np.flatnonzero(lab == k) for k in range(lab.max() + 1)]
    while todo:
        ix = todo.pop()
        P = S[ix]
        ext = P[:, :2].max(0) - P[:, :2].min(0)
        ax = int(np.argmax(ext))
        if ext[ax] > cfg.max_piece_m and len(P) >= 2 * cfg.cluster_min_points:
            cut = np.median(P[:, ax])
            todo += [ix[P[:, ax] <= cut], ix[P[:, ax] > cut]]
        else:
            pieces.append(ix)
    V, F, off, n = [], [], 0, 0
    for ix in pieces:
        P = S[ix]
        if len(P) < 4:
            continue
        try:
            h = ConvexHull(P)
        except QhullError:  # flat or degenerate cluster
            continue
        v = P[h.vertices]
        sparse = (len(P) < cfg.sparse_points and np.percentile(P[:, 2], 10) > cfg.sparse_min_height_m
                  and np.median(err[ix]) < cfg.sparse_max_error_px)
        grow = cfg.grow_sparse_m if sparse else cfg.grow_m
        if grow:
            d = v - P.mean(0)
            v = v + grow * d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-6)
        idx = np.full(len(P), -1)
        idx[h.vertices] = np.arange(len(h.vertices))
        V.append(v)
        F.append(idx[h.simplices] + off)
        off += len(v)
        n += 1
    if not V:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), 0
    return np.vstack(V).astype(np.float32), np.vstack(F).astype(np.int32), n


def structure_points(layout: Layout, cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """The cloud's kept points seen in at least ``min_track_length`` images, and their reprojection errors."""
    pts = schema.read_parquet(layout.points, "points", columns=["xyz", "status", "track_length", "error"]).to_pydict()
    use = (np.array(pts["status"]) == "kept") & (np.array(pts["track_length"]) >= cfg.min_track_length)
    return np.array(pts["xyz"]).reshape(-1, 3)[use], np.array(pts["error"])[use]


class Baker:
    """Bakes one frame's depth grid from the structure mesh and the ground plane."""

    def __init__(self, V: np.ndarray, F: np.ndarray, cfg: Config, K: np.ndarray, width: int, height: int):
        from aatrack_core.o3d import RayScene

        self.cfg = cfg
        self.stride = int(np.ceil(width / cfg.grid_width))
        s = self.stride
        self.gw, self.gh = int(np.ceil(width / s)), int(np.ceil(height / s))
        u = (np.arange(self.gw) * s + s / 2.0)
        v = (np.arange(self.gh) * s + s / 2.0)
        self.uv = np.stack(np.meshgrid(u, v), -1).reshape(-1, 2)
        # ray directions with camera z = 1 through the grid centres
        Kg = K.copy()
        Kg[0, 2] = (K[0, 2]) / s
        Kg[1, 2] = (K[1, 2]) / s
        Kg[0, 0] /= s
        Kg[1, 1] /= s
        self.rays_c = pixel_rays(Kg, self.gw, self.gh).reshape(-1, 3)
        self.K = K
        self.scene = RayScene() if len(F) else None
        if self.scene is not None:
            self.scene.add(V, F)

    def bake(self, R: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
        C = -R.T @ t
        zg = ground_depth(self.K, R, t, self.uv)
        depth = np.where(np.isfinite(zg), zg, np.inf).astype(np.float32)
        struct = np.zeros(len(depth), bool)
        if self.scene is not None:
            dirs = (self.rays_c @ R.astype(np.float32)).astype(np.float32)
            rays = np.concatenate([np.broadcast_to(C.astype(np.float32), dirs.shape), dirs], 1)
            hit = self.scene.cast(rays)["t"]
            struct = hit < depth - self.cfg.structure_label_m
            depth = np.where(struct, hit, depth)
        valid = np.isfinite(depth) & (depth < self.cfg.max_ground_range_m)
        depth = np.where(valid, depth, 0)
        shp = (self.gh, self.gw)
        return {"depth": depth.reshape(shp).astype(np.float16), "structure": np.packbits(struct),
                "valid": np.packbits(valid), "structure_fraction": float(struct.mean())}


def run(cfg: Config, layout: Layout, m: mf.Manifest) -> Path:
    import trimesh

    frames = schema.read_parquet(layout.frames, "frames").to_pydict()
    poses = schema.read_parquet(layout.poses, "poses").to_pydict()
    V, F, n_clusters = structure_mesh(*structure_points(layout, cfg), cfg)
    W, Hh = frames["width"][0], frames["height"][0]
    reg = [i for i, r in enumerate(poses["registered"]) if r]
    i0 = reg[0]
    K = intrinsics_matrix(poses["fx"][i0], poses["fy"][i0], poses["cx"][i0], poses["cy"][i0])
    baker = Baker(V, F, cfg, K, W, Hh)

    work = layout.work("depth")
    key = hashlib.sha256(json.dumps([asdict(cfg), _sha(layout.poses), _sha(layout.points)]).encode()).hexdigest()
    if work.exists() and (not (work / "key").exists() or (work / "key").read_text() != key):
        shutil.rmtree(work)
    (work / "maps").mkdir(parents=True, exist_ok=True)
    (work / "key").write_text(key)
    fracs = {}
    todo = [i for i in reg if not (work / "maps" / f"{i:06d}.npz").exists()]
    if len(todo) < len(reg):
        info(f"  resuming: {len(reg) - len(todo)} of {len(reg)} depth maps already baked")
    for i in progress(todo, f"baking depth {m.name}"):
        out = baker.bake(qvec_to_rotmat(poses["qvec"][i]), np.array(poses["tvec"][i]))
        tmp = work / "maps" / f".{i:06d}.tmp.npz"
        np.savez_compressed(tmp, depth=out["depth"], structure=out["structure"], valid=out["valid"])
        tmp.replace(work / "maps" / f"{i:06d}.npz")
    tmp = layout.dir / ".depth.tmp"
    remove(tmp)
    shutil.copytree(work / "maps", tmp)
    rows = {k: [] for k in ("frame", "has_depth", "file", "stride", "grid_width", "grid_height", "qvec", "tvec", "fx", "fy",
                            "cx", "cy", "structure_fraction", "bytes")}
    regset = set(reg)
    for i in frames["frame"]:
        ok = i in regset
        f = f"{i:06d}.npz" if ok else ""
        if ok:
            with np.load(tmp / f) as z:
                sf = float(np.unpackbits(z["structure"])[: baker.gw * baker.gh].mean())
        rows["frame"].append(i)
        rows["has_depth"].append(ok)
        rows["file"].append(f)
        rows["stride"].append(baker.stride)
        rows["grid_width"].append(baker.gw if ok else 0)
        rows["grid_height"].append(baker.gh if ok else 0)
        rows["qvec"].append(poses["qvec"][i] if ok else [np.nan] * 4)
        rows["tvec"].append(poses["tvec"][i] if ok else [np.nan] * 3)
        for k in ("fx", "fy", "cx", "cy"):
            rows[k].append(poses[k][i] if ok else np.nan)
        rows["structure_fraction"].append(sf if ok else np.nan)
        rows["bytes"].append((tmp / f).stat().st_size if ok else 0)
    rows["qvec"] = np.array(rows["qvec"], float)
    rows["tvec"] = np.array(rows["tvec"], float)
    schema.write_parquet(rows, "depth_index", tmp / "depth_index.parquet")
    if len(F):
        trimesh.Trimesh(V, F, process=False).export(str(tmp / "structure.ply"))
    publish(tmp, layout.depth)
    shutil.rmtree(work, ignore_errors=True)
    unreg = [i for i in frames["frame"] if i not in regset]
    info(f"  {len(reg)} depth maps ({baker.gw}x{baker.gh}, stride {baker.stride}); {n_clusters} structure hulls; "
         f"mean structure fraction {np.nanmean(rows['structure_fraction']):.3f}"
         + (f"; no depth for unregistered frames {unreg}" if unreg else ""))
    return layout.depth


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()
