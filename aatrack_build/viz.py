"""``aatrack viz``: every artifact of a built sequence as a picture, next to the artifacts (build/<seq>/viz/).

Not a stage: it only reads artifacts, and rewrites its pictures each time.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from aatrack_core import manifest as mf
from aatrack_core import schema
from aatrack_core.errors import AatrackError
from aatrack_core.geometry import intrinsics_matrix, look_at, project
from aatrack_core.ground import Ground
from aatrack_core.layout import Layout

from . import pictures


def _track_colour(tid: int) -> tuple[int, int, int]:
    h = int((tid * 0.618034 % 1.0) * 180)
    c = cv2.cvtColor(np.uint8([[[h, 220, 255]]]), cv2.COLOR_HSV2BGR)[0, 0]
    return int(c[0]), int(c[1]), int(c[2])


def _scene(layout: Layout) -> dict:
    pts = schema.read_parquet(layout.points, "points", columns=["xyz", "height_m", "rgb", "status"]).to_pydict()
    st = np.array(pts["status"])
    xyz = np.array(pts["xyz"])[st == "kept"]
    height = np.array(pts["height_m"], float)[st == "kept"]
    rgb = np.array(pts["rgb"], dtype=np.uint8)[st == "kept"]
    poses = schema.read_parquet(layout.poses, "poses").to_pydict()
    reg = np.array(poses["registered"])
    cams = np.array(poses["centre"])[reg]
    tr = schema.read_parquet(layout.tracks, "tracks", columns=["track_id", "frame", "ground_xy", "occluded"]).to_pydict()
    paths: dict[int, list] = {}
    for t, f, g, o in sorted(zip(tr["track_id"], tr["frame"], tr["ground_xy"], tr["occluded"]), key=lambda r: (r[0], r[1])):
        paths.setdefault(t, []).append((g[0], g[1], bool(o)))
    return {"xyz": xyz, "height": height, "rgb": rgb, "cams": cams, "paths": {t: np.array(p) for t, p in paths.items()},
            "ground": Ground.load(layout.ground_plane)}


def scene_ply(layout: Layout, out: Path, scene: dict | None = None) -> Path:
    """The filtered cloud, a ground-plane quad, the camera path and the object trajectories in one PLY (trimesh)."""
    import trimesh

    s = scene or _scene(layout)
    xyz, cams = s["xyz"], s["cams"]
    lo, hi = np.percentile(xyz[:, :2], 1, axis=0) - 5, np.percentile(xyz[:, :2], 99, axis=0) + 5
    quad = np.array([[lo[0], lo[1], 0], [hi[0], lo[1], 0], [hi[0], hi[1], 0], [lo[0], hi[1], 0]], float)
    verts = [quad, xyz]
    cols = [np.tile([90, 160, 90, 255], (4, 1)), np.column_stack([s["rgb"], np.full(len(xyz), 255)])]

    def dense(path: np.ndarray, step: float = 0.1) -> np.ndarray:
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        n = np.maximum(1, (seg / step).astype(int))
        return np.vstack([path[i] + (path[i + 1] - path[i]) * np.linspace(0, 1, k, endpoint=False)[:, None]
                          for i, k in enumerate(n)] + [path[-1:]])

    if len(cams) > 1:
        c = dense(cams, 0.2)
        verts.append(c)
        cols.append(np.tile([255, 40, 40, 255], (len(c), 1)))
    for t, p in s["paths"].items():
        if len(p) < 2:
            continue
        g = dense(np.column_stack([p[:, :2], np.full(len(p), 0.3)]))
        b, gr, r = _track_colour(t)
        verts.append(g)
        cols.append(np.tile([r, gr, b, 255], (len(g), 1)))
    V = np.vstack(verts)
    mesh = trimesh.Trimesh(V, faces=np.array([[0, 1, 2], [0, 2, 3]]), vertex_colors=np.vstack(cols).astype(np.uint8),
                           process=False)
    out.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(str(out))
    return out


def scene_png(layout: Layout, out: Path, size: tuple[int, int] = (1600, 1000), scene: dict | None = None) -> Path:
    """An oblique 3D view of the same scene (points by their colour, plane grid, camera path red, tracks in colour)."""
    s = scene or _scene(layout)
    xyz, cams = s["xyz"], s["cams"]
    W, H = size
    centre = np.array([*np.median(xyz[:, :2], axis=0), 0.0])
    ext = float(np.percentile(np.linalg.norm(xyz[:, :2] - centre[:2], axis=1), 95))
    reach = max(ext, float(np.linalg.norm(cams[:, :2] - centre[:2], axis=1).max()), float(cams[:, 2].max()))
    eye = centre + 2.5 * reach * np.array([-0.45, -0.6, 0.65])
    R = look_at(eye, centre)
    t = -R @ eye
    # a focal length that fits the cloud's bulk and the whole camera path into the picture
    every = np.vstack([xyz[np.linalg.norm(xyz[:, :2] - centre[:2], axis=1) <= ext], cams])
    Xc = every @ R.T + t
    xy = Xc[:, :2] / Xc[:, 2:3]
    f = 0.92 * min(W / 2 / np.abs(xy[:, 0]).max(), H / 2 / np.abs(xy[:, 1]).max())
    K = intrinsics_matrix(f, f, W / 2, H / 2)
    img = np.full((H, W, 3), 245, np.uint8)

    def pix(X):
        return project(K, R, t, np.atleast_2d(X))

    # plane grid every 10 m
    g0 = np.floor((centre[:2] - 1.3 * ext) / 10) * 10
    for k in np.arange(0, 2.6 * ext + 10, 10):
        for a, b in (((g0[0] + k, g0[1], 0), (g0[0] + k, g0[1] + 2.6 * ext, 0)),
                     ((g0[0], g0[1] + k, 0), (g0[0] + 2.6 * ext, g0[1] + k, 0))):
            uv, z = pix(np.linspace(a, b, 60))
            ok = z > 0
            cv2.polylines(img, [uv[ok].astype(np.int32)], False, (205, 215, 205), 1, cv2.LINE_AA)
    uv, z = pix(xyz)
    order = np.argsort(-z)  # far first
    ok = (z[order] > 0) & (uv[order, 0] >= 0) & (uv[order, 0] < W) & (uv[order, 1] >= 0) & (uv[order, 1] < H)
    o = order[ok]
    for du in (0, 1):
        for dv in (0, 1):
            img[np.minimum(uv[o, 1].astype(int) + dv, H - 1), np.minimum(uv[o, 0].astype(int) + du, W - 1)] = s["rgb"][o][:, ::-1]
    for t_id, p in s["paths"].items():
        q, zz = pix(np.column_stack([p[:, :2], np.full(len(p), 0.3)]))
        if (zz > 0).all() and len(q) > 1:
            cv2.polylines(img, [q.astype(np.int32)], False, _track_colour(t_id), 2, cv2.LINE_AA)
    q, zz = pix(cams)
    cv2.polylines(img, [q[zz > 0].astype(np.int32)], False, (40, 40, 230), 2, cv2.LINE_AA)
    cv2.putText(img, f"{layout.seq}: {len(xyz)} filtered points, ground plane z = 0 (grid 10 m), camera path (red), "
                     f"{len(s['paths'])} tracks", (12, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (30, 30, 30), 2, cv2.LINE_AA)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), img)
    return out


def ground_plot(layout: Layout, out: Path, width_px: int = 1400, scene: dict | None = None) -> Path:
    """Top view of the ground: its relief (the local height field, shaded from blue, low, to brown, high, where it is
    not flat), structure points, camera path and every track (occluded stretches in orange)."""
    s = scene or _scene(layout)
    xyz, cams = s["xyz"], s["cams"]
    allxy = np.vstack([xyz[:, :2], cams[:, :2]] + [p[:, :2] for p in s["paths"].values()])
    lo, hi = np.percentile(allxy, 0.5, axis=0) - 5, np.percentile(allxy, 99.5, axis=0) + 5
    px = width_px / max(hi - lo)
    W, H = (np.ceil((hi - lo) * px)).astype(int) + 1
    img = np.full((H, W, 3), 250, np.uint8)
    g = s["ground"]
    relief = ""
    if not g.flat:
        xx, yy = np.meshgrid(lo[0] + (np.arange(W) + 0.5) / px, hi[1] - (np.arange(H) + 0.5) / px)
        z = g.height(np.column_stack([xx.ravel(), yy.ravel()])).reshape(H, W)
        z0, z1 = np.percentile(g.z, 1), np.percentile(g.z, 99)
        a = np.clip((z - z0) / max(z1 - z0, 1e-6), 0, 1)[..., None]
        low, high = np.array([235, 215, 190]), np.array([175, 205, 235])  # BGR: light blue -> light brown
        img = ((1 - a) * low + a * high).astype(np.uint8)
        relief = f", ground {z0:+.1f} (blue) to {z1:+.1f} m (brown)"

    def pix(xy):
        xy = np.atleast_2d(xy)
        return np.column_stack([(xy[:, 0] - lo[0]) * px, (hi[1] - xy[:, 1]) * px]).astype(np.int32)

    tall = xyz[s["height"] > 1.0]
    q = pix(tall[:, :2])
    ok = (q[:, 0] >= 0) & (q[:, 0] < W) & (q[:, 1] >= 0) & (q[:, 1] < H)
    img[q[ok, 1], q[ok, 0]] = (170, 170, 170)
    cv2.polylines(img, [pix(cams[:, :2])], False, (40, 40, 230), 2, cv2.LINE_AA)
    for t, p in s["paths"].items():
        q = pix(p[:, :2])
        col = _track_colour(t)
        for k in range(len(q) - 1):
            occ = p[k, 2] or p[k + 1, 2]
            cv2.line(img, tuple(q[k]), tuple(q[k + 1]), (0, 140, 255) if occ else col, 2, cv2.LINE_AA)
        cv2.putText(img, str(t), tuple(q[0] + 3), cv2.FONT_HERSHEY_SIMPLEX, 0.6, col, 2, cv2.LINE_AA)
    bar = int(10 * px)
    cv2.line(img, (15, H - 15), (15 + bar, H - 15), (0, 0, 0), 2)
    cv2.putText(img, "10 m", (15, H - 22), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"{layout.seq}: tracks on the ground (orange: occluded), camera path red, structure grey{relief}",
                (12, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (30, 30, 30), 2, cv2.LINE_AA)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), img)
    return out


def detections_preview(layout: Layout, m: mf.Manifest, out: Path, n: int = 4) -> Path:
    """Frames with the AU-AIR boxes as given (class names, no identities)."""
    fr = schema.read_parquet(layout.frames, "frames", columns=["image_name"]).to_pydict()["image_name"]
    dt = schema.read_parquet(layout.detections, "detections").to_pydict()
    _, images = mf.input_paths(m, layout)
    picks = np.linspace(0, len(fr) - 1, n).astype(int)
    tiles = []
    for f in picks:
        img = cv2.imread(str(images / fr[f]))
        for ff, x, y, w, h, c in zip(dt["frame"], dt["x"], dt["y"], dt["w"], dt["h"], dt["class_name"]):
            if ff == f:
                cv2.rectangle(img, (int(x), int(y)), (int(x + w), int(y + h)), (255, 200, 0), 2)
                cv2.putText(img, c, (int(x), max(int(y) - 3, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 200, 0), 1,
                            cv2.LINE_AA)
        cv2.putText(img, f"frame {f}: AU-AIR boxes", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2, cv2.LINE_AA)
        tiles.append(img)
    grid = np.vstack([np.hstack(tiles[k:k + 2]) for k in range(0, len(tiles) - 1, 2)])
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), grid, [cv2.IMWRITE_JPEG_QUALITY, 88])
    return out


def tracker_video(root: Path, m: mf.Manifest, out: Path, track_id: int | None = None, variant: str = "3d",
                  appearance: str = "dcf") -> Path:
    """One tracker run as an overlay video (truth, tracker box, particles, clusters, score-map inset)."""
    from aatrack_track.run import _sequence, track_object
    from aatrack_track.video import write_video

    seq = _sequence(str(m.path), str(root), "tracks")  # the built tracks, as the other pictures
    if track_id is None:  # the longest track with an occlusion: the interesting case
        lengths = {t: len(seq.object(t)["frames"]) for t in seq.objects()}
        occl = [t for t in lengths if seq.object(t)["occluded"].any()]
        track_id = max(occl or lengths, key=lambda t: lengths[t])
    res = track_object(seq, track_id, variant, appearance, 0, keep_debug=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    return write_video(seq, res, out)


def write_all(root: Path, m: mf.Manifest, video: bool = True, track_id: int | None = None) -> list[Path]:
    layout = Layout(root, m.name)
    for p in (layout.frames, layout.detections, layout.points, layout.poses, layout.tracks, layout.depth_index):
        if not p.exists():
            raise AatrackError(f"{p} is missing: build the sequence first (aatrack build {m.name})")
    v = layout.viz
    scene = _scene(layout)  # read once for the three scene pictures
    wrote = [
        detections_preview(layout, m, v / "detections.jpg"),
        pictures.tracks_preview(layout, m, v / "tracks_preview.jpg"),
        pictures.depth_preview(layout, m, v / "depth_preview.jpg"),
        scene_png(layout, v / "scene.png", scene=scene),
        scene_ply(layout, v / "scene.ply", scene=scene),
        ground_plot(layout, v / "tracks_ground.png", scene=scene),
    ]
    if video:
        wrote.append(tracker_video(root, m, v / "tracker_3d.mp4", track_id))
    for name in ("f_curves.png", "f_final.png"):
        if (root / "results" / name).exists():
            wrote.append(root / "results" / name)
    return wrote
