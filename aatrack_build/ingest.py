"""Stage ``ingest``: the input -> frames.parquet, detections.parquet.

AU-AIR annotation JSON with its frames (``auair``, ``synth``), or a folder of
frames or a video file with MOTChallenge / VisDrone detections, a single-object
target and optional flight data (``frames``, ``video``: see ``sources``).
Every record and box is validated; the first problem stops the stage with one
line naming the file, the record and the field, and nothing is published.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aatrack_core import manifest as mf
from aatrack_core import schema
from aatrack_core.errors import InputError
from aatrack_core.layout import Layout
from aatrack_core.ui import info, progress

from . import auair

CODE = ("aatrack_build.auair", "aatrack_build.sources", "aatrack_core.formats")


@dataclass(frozen=True)
class Config:
    max_gap_s: float = 1.0
    """Gaps between consecutive frames of one video longer than this are reported."""
    box_tolerance_px: float = 0.0
    """How far a box may reach outside the image before it is an error."""
    check_images: bool = True
    """Open every selected image: it must exist, be a whole JPEG and have the declared size."""


def outputs(layout: Layout) -> list[Path]:
    return [layout.frames, layout.detections, layout.ingest_report]


def _selected_by_name(m: mf.Manifest, name: str) -> bool:
    parsed = auair.parse_name(name)
    if parsed is None:
        return False
    video, n = parsed
    s = m.source
    if s.video != "*" and video != s.video:
        return False
    if n < s.first_frame or (s.last_frame >= 0 and n > s.last_frame):
        return False
    return (n - s.first_frame) % s.stride == 0


def inputs(layout: Layout, m: mf.Manifest, cfg: Config) -> list[Path]:
    ann, images = mf.input_paths(m, layout)
    if m.source.kind == "synth":
        return []  # the synth stage's outputs are inputs already
    if m.source.kind in ("frames", "video"):
        s = m.source
        files = [p for p in (s.detections, s.target, s.video_file) if p is not None]
        if s.flight_log not in ("", "exif"):
            files.append(Path(s.flight_log))
        if s.kind == "frames" and images.is_dir():
            files += sorted(p for p in images.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
        return [Path(p) for p in files]
    found = sorted(p for p in images.glob("frame_*.jpg") if _selected_by_name(m, p.name)) if images.is_dir() else []
    return [ann, *found]


def read(ann_path: Path, images: Path, m: mf.Manifest, cfg: Config) -> tuple[list[auair.Record], list[str], dict]:
    """Parse, select and validate; returns records in time order, categories and a report."""
    if not images.is_dir():
        raise InputError(images, "image folder not found")
    data = auair.load_json(ann_path)
    cats = data["categories"]
    recs: list[auair.Record] = []
    seen: dict[str, int] = {}
    n_total = len(data["annotations"])
    for i, raw in enumerate(data["annotations"]):
        name = raw.get("image_name") if isinstance(raw, dict) else None
        if isinstance(name, str) and auair.parse_name(name) and not _selected_by_name(m, name):
            continue
        r = auair.parse_record(ann_path, i, raw, len(cats), cfg.box_tolerance_px)
        if r.image_name in seen:
            raise InputError(ann_path, f"duplicate frame: {r.image_name} is also record {seen[r.image_name]}",
                             record=f"{i} ({r.image_name})", field="image_name")
        seen[r.image_name] = i
        recs.append(r)
    if not recs:
        raise InputError(ann_path, f"no record matches the manifest's selection (video={m.source.video!r}, "
                                   f"frames {m.source.first_frame}..{m.source.last_frame}); {n_total} records in file")
    recs.sort(key=lambda r: (r.video, r.video_frame))
    gaps = []
    for a, b in zip(recs, recs[1:]):
        if a.video != b.video:
            continue
        if b.timestamp_ms <= a.timestamp_ms:
            raise InputError(ann_path, f"time going backwards: {b.timestamp_ms - a.timestamp_ms} ms after the "
                                       f"earlier frame {a.image_name}", record=f"{b.index} ({b.image_name})", field="time")
        g = (b.timestamp_ms - a.timestamp_ms) / 1000.0
        if g > cfg.max_gap_s:
            gaps.append({"after": a.image_name, "before": b.image_name, "gap_s": g})
    if cfg.check_images:
        for r in progress(recs, "checking images"):
            p = images / r.image_name
            rid = f"{r.index} ({r.image_name})"
            if not p.exists():
                raise InputError(p, "image file missing", record=rid, field="image_name")
            try:
                w, h = auair.jpeg_size(p)
            except (ValueError, OSError) as e:
                raise InputError(p, f"image unreadable: {e}", record=rid, field="image_name") from None
            if (w, h) != (r.width, r.height):
                raise InputError(p, f"image is {w}x{h} but the annotation says {r.width}x{r.height}",
                                 record=rid, field="image_width")
    videos: dict[str, int] = {}
    for r in recs:
        videos[r.video] = videos.get(r.video, 0) + 1
    report = {
        "annotations": str(ann_path),
        "records_in_file": n_total,
        "frames": len(recs),
        "boxes": sum(len(r.boxes) for r in recs),
        "videos": videos,
        "boxes_per_class": {c: sum(1 for r in recs for b in r.boxes if b.class_id == k) for k, c in enumerate(cats)},
        "gaps_over_max": gaps,
        "max_gap_s": cfg.max_gap_s,
    }
    return recs, cats, report


def tables(recs: list[auair.Record], cats: list[str]) -> tuple[dict, dict]:
    ts = np.array([r.timestamp_ms for r in recs], dtype=np.int64)
    gap = np.zeros(len(recs))
    for i in range(1, len(recs)):
        if recs[i].video == recs[i - 1].video:
            gap[i] = (ts[i] - ts[i - 1]) / 1000.0
    frames = {
        "frame": np.arange(len(recs), dtype=np.int32),
        "image_name": [r.image_name for r in recs],
        "video": [r.video for r in recs],
        "video_frame": [r.video_frame for r in recs],
        "timestamp_ms": ts,
        "time_s": np.maximum((ts - ts[0]) / 1000.0, 0.0),
        "gap_s": gap,
        "width": [r.width for r in recs],
        "height": [r.height for r in recs],
        "latitude": [r.latitude for r in recs],
        "longitude": [r.longitude for r in recs],
        "altitude_m": [r.altitude_m for r in recs],
        "linear_x": [r.linear[0] for r in recs],
        "linear_y": [r.linear[1] for r in recs],
        "linear_z": [r.linear[2] for r in recs],
        "angle_phi": [r.angles[0] for r in recs],
        "angle_theta": [r.angles[1] for r in recs],
        "angle_psi": [r.angles[2] for r in recs],
    }
    rows = [(f, b) for f, r in enumerate(recs) for b in r.boxes]
    dets = {
        "det_id": np.arange(len(rows), dtype=np.int32),
        "frame": [f for f, _ in rows],
        "class_id": [b.class_id for _, b in rows],
        "class_name": [cats[b.class_id] for _, b in rows],
        "x": [b.left for _, b in rows],
        "y": [b.top for _, b in rows],
        "w": [b.width for _, b in rows],
        "h": [b.height for _, b in rows],
        "hint_id": np.full(len(rows), -1, np.int32),
    }
    return frames, dets


def read_other(cfg: Config, layout: Layout, m: mf.Manifest) -> tuple[dict, dict, dict]:
    """Tables and report of a ``frames`` or ``video`` source (decoding a video into the build's source/images)."""
    from . import sources

    s = m.source
    if s.kind == "frames":
        fr, total = sources.folder_frames(m, cfg.check_images)
        label = Path(s.images).name
    else:
        fr, total = sources.decode_video(m, layout.images)
        label = Path(s.video_file).stem
    dets = sources.detections(m, fr, total)
    fl, camera = sources.flight_data(m, fr)
    t = np.array([f.time_s for f in fr])
    t = t - t[0]
    gap = np.r_[0.0, np.diff(t)]
    nan = np.full(len(fr), np.nan)
    frames = {
        "frame": np.arange(len(fr), dtype=np.int32), "image_name": [f.name for f in fr], "video": [label] * len(fr),
        "video_frame": [f.number for f in fr], "timestamp_ms": np.round(t * 1000).astype(np.int64), "time_s": t,
        "gap_s": gap, "width": [f.width for f in fr], "height": [f.height for f in fr],
        "latitude": fl["latitude"], "longitude": fl["longitude"], "altitude_m": fl["altitude_m"],
        **{k: nan for k in ("linear_x", "linear_y", "linear_z", "angle_phi", "angle_theta", "angle_psi")},
    }
    from aatrack_core.vehicles import CATEGORIES

    cls = np.asarray(dets["class_id"], int)
    report = {
        "annotations": str(s.detections or s.target or ""), "source": s.kind, "records_in_file": int(total),
        "frames": len(fr), "boxes": int(len(cls)), "videos": {label: len(fr)},
        "boxes_per_class": {c: int((cls == k).sum()) for k, c in enumerate(CATEGORIES)},
        "gaps_over_max": [{"after": a.name, "before": b.name, "gap_s": float(g)}
                          for a, b, g in zip(fr, fr[1:], gap[1:]) if g > cfg.max_gap_s],
        "max_gap_s": cfg.max_gap_s,
        "flight": {"log": s.flight_log or None, "frames_with_gps": int(np.isfinite(fl["latitude"]).sum()),
                   "frames_with_altitude": int(np.isfinite(fl["altitude_m"]).sum())},
        "camera": camera or None,
    }
    return frames, dets, report


def run(cfg: Config, layout: Layout, m: mf.Manifest) -> Path:
    ann, images = mf.input_paths(m, layout)
    if m.source.kind in ("frames", "video"):
        frames, dets, report = read_other(cfg, layout, m)
    else:
        recs, cats, report = read(ann, images, m, cfg)
        frames, dets = tables(recs, cats)
    exp = m.expected
    if "frames" in exp and exp["frames"] != report["frames"]:
        raise InputError(ann or m.path, f"manifest {m.path.name} expects {exp['frames']} frames, the selection has {report['frames']}")
    if "boxes" in exp and exp["boxes"] != report["boxes"]:
        raise InputError(ann or m.path, f"manifest {m.path.name} expects {exp['boxes']} boxes, the selection has {report['boxes']}")
    report["annotations"] = _portable(report["annotations"], layout.dir)
    # validate both before publishing either
    schema.to_table(frames, schema.load("frames"), layout.frames)
    schema.to_table(dets, schema.load("detections"), layout.detections)
    schema.write_parquet(frames, "frames", layout.frames)
    schema.write_parquet(dets, "detections", layout.detections)
    schema.write_json(report, "ingest_report", layout.ingest_report)
    info(f"  {report['frames']} frames, {report['boxes']} boxes in {len(report['videos'])} video(s); "
         f"{len(report['gaps_over_max'])} gap(s) over {cfg.max_gap_s} s")
    return layout.frames


def _portable(path: str, folder: Path) -> str:
    """A path inside the sequence's folder (a generated source's annotations) relative to it: the report is then the
    same bytes wherever the build folder lies. Other paths as given."""
    if not path:
        return path
    try:
        return Path(path).resolve().relative_to(folder.resolve()).as_posix()
    except ValueError:
        return path


__all__ = ["Config", "run", "outputs", "inputs", "read", "tables", "json"]
