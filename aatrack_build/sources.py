"""Inputs besides AU-AIR JSON: a folder of frames or a video file, detections in MOTChallenge or VisDrone-MOT text,
a single-object target (UAV123 / OTB boxes), flight data from EXIF/XMP or a DJI SRT log, or none.

Frames are numbered from 1 as MOTChallenge and OTB count them (a video's decode order, a folder's natural name
order); the detection and target files use that count, and the manifest's ``first_frame``/``last_frame``/
``stride`` (and, for a video, ``target_rate_hz``) select from it. What comes out has the shape AU-AIR input gets in
``ingest``: a frames table (flight data NaN where there is none) and a detections table.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aatrack_core import manifest as mf
from aatrack_core.errors import ConfigError, InputError
from aatrack_core.formats import read_detection_text, read_sot_boxes
from aatrack_core.fsutil import remove
from aatrack_core.ui import info, progress
from aatrack_core.vehicles import CATEGORIES

IMAGE_EXT = (".jpg", ".jpeg", ".png")
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)


@dataclass(frozen=True)
class Frame:
    number: int
    """1-based frame number in the folder or video."""
    name: str
    """File name in the image folder."""
    time_s: float
    """Seconds from the folder's or video's first frame."""
    width: int
    height: int


def _natural(name: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _selected(number: int, s: mf.Source) -> bool:
    first = max(s.first_frame, 1)
    if number < first or (s.last_frame >= 0 and number > s.last_frame):
        return False
    return (number - first) % max(s.stride, 1) == 0


def folder_frames(m: mf.Manifest, check: bool = True) -> tuple[list[Frame], int]:
    """The selected images of a ``frames`` source and the folder's image count; every selected image is opened
    (it must decode, all of one size) unless ``check`` is false."""
    import cv2

    folder = Path(m.source.images)
    if not folder.is_dir():
        raise InputError(folder, "image folder not found")
    names = sorted((p.name for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXT), key=_natural)
    if not names:
        raise InputError(folder, f"no images ({', '.join(IMAGE_EXT)}) in the folder")
    rate = m.sample_rate_hz * max(m.source.stride, 1)  # the folder's own rate
    out, size = [], None
    for k, n in enumerate(progress(names, "checking images") if check else names, start=1):
        if not _selected(k, m.source):
            continue
        if check or size is None:
            img = cv2.imread(str(folder / n), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise InputError(folder / n, "image unreadable", record=f"frame {k}", field="image")
            if size is not None and img.shape[:2] != size:
                raise InputError(folder / n, f"image is {img.shape[1]}x{img.shape[0]}, the first selected one "
                                             f"{size[1]}x{size[0]}; one camera needs one size", record=f"frame {k}",
                                 field="image")
            size = img.shape[:2]
        out.append(Frame(k, n, (k - 1) / rate, size[1], size[0]))
    if not out:
        raise InputError(folder, f"no frame matches the selection (frames {m.source.first_frame}.."
                                 f"{m.source.last_frame}, stride {m.source.stride}); {len(names)} images in the folder")
    return out, len(names)


def decode_video(m: mf.Manifest, out_dir: Path) -> tuple[list[Frame], int]:
    """Decode a ``video`` source once (PyAV), keeping the selected frames as JPEGs ``frame_<number>.jpg`` in
    ``out_dir`` (written under a temporary name, renamed when complete)."""
    import av
    import cv2

    path = Path(m.source.video_file)
    if not path.exists():
        raise InputError(path, "video file not found")
    tmp = out_dir.with_name(out_dir.name + ".tmp")
    remove(tmp)
    tmp.mkdir(parents=True)
    s = m.source
    out: list[Frame] = []
    k = 0
    try:
        container = av.open(str(path))
    except av.FFmpegError as e:
        raise InputError(path, f"not a video FFmpeg can read ({e})") from None
    with container:
        if not container.streams.video:
            raise InputError(path, "no video stream")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        t_first, next_tick = None, 0.0
        total = stream.frames or None
        try:
            for k, frame in enumerate(progress(container.decode(stream), "decoding video", total=total), start=1):
                if s.last_frame >= 0 and k > s.last_frame:
                    break
                t = float(frame.time) if frame.time is not None else (k - 1) / float(stream.average_rate or 1)
                if not _selected(k, s):
                    continue
                if t_first is None:
                    t_first = t
                if s.target_rate_hz > 0:
                    if t - t_first < next_tick - 1e-6:
                        continue
                    next_tick = (math.floor((t - t_first) * s.target_rate_hz + 1e-6) + 1) / s.target_rate_hz
                img = frame.to_ndarray(format="bgr24")
                name = f"frame_{k:06d}.jpg"
                if not cv2.imwrite(str(tmp / name), img, [cv2.IMWRITE_JPEG_QUALITY, 95]):
                    raise OSError(f"{tmp / name}: could not write the frame")
                out.append(Frame(k, name, t, img.shape[1], img.shape[0]))
        except av.FFmpegError as e:
            raise InputError(path, f"decoding failed after {len(out)} kept frames ({e})",
                             record=f"frame {k}", field="video") from None
    if len(out) < 2:
        raise InputError(path, f"{len(out)} frame(s) match the selection (frames {s.first_frame}..{s.last_frame}, "
                               f"stride {s.stride}, target_rate_hz {s.target_rate_hz})")
    kept = (len(out) - 1) / max(out[-1].time_s - out[0].time_s, 1e-9)
    if abs(kept / m.sample_rate_hz - 1) > 0.05:
        raise ConfigError(f"{m.path}: the kept frames come at {kept:.2f} Hz but sample_rate_hz is "
                          f"{m.sample_rate_hz:g}; set sample_rate_hz = {kept:.2f} (or change stride / target_rate_hz)")
    remove(out_dir)
    tmp.replace(out_dir)
    return out, k


def detections(m: mf.Manifest, frames: list[Frame], total: int) -> dict[str, np.ndarray]:
    """The detections of the selected frames: from ``detections``, else from ``target``, else none. Columns as
    ``detections.parquet`` (``frame`` is the index into ``frames``); ``total`` is the input's frame count."""
    s = m.source
    index = {f.number: i for i, f in enumerate(frames)}
    W, H = frames[0].width, frames[0].height
    if s.detections is not None:
        fmt = s.detections_format
        if fmt == "auto":
            name = Path(s.detections).name.lower()
            if name in ("det.txt", "gt.txt"):
                fmt = "mot"
            else:
                raise InputError(s.detections, "cannot tell the format from the name: set [source] "
                                               "detections_format = 'mot' or 'visdrone'", field="detections_format")
        d = read_detection_text(Path(s.detections), fmt, s.detection_class)
        path = Path(s.detections)
    elif s.target is not None:
        boxes = read_sot_boxes(Path(s.target))
        ok = np.all(np.isfinite(boxes), 1) & (boxes[:, 2] > 0) & (boxes[:, 3] > 0)
        n = np.flatnonzero(ok)
        d = {"frame": n + 1, "hint_id": np.zeros(len(n), int), "x": boxes[n, 0], "y": boxes[n, 1],
             "w": boxes[n, 2], "h": boxes[n, 3], "class_id": np.full(len(n), category_index(s.target, s.target_class)),
             "line": n + 1}
        path = Path(s.target)
    else:
        return _det_table([], {}, W, H, path=None)
    keep = []
    for i in range(len(d["frame"])):
        fr = int(d["frame"][i])
        if s.last_frame < 0 and fr > total:
            raise InputError(path, f"frame {fr} is past the input's last frame {total}", record=f"line {d['line'][i]}",
                             field="frame")
        if fr in index:
            keep.append(i)
    return _det_table(keep, d, W, H, path, index)


def _det_table(keep: list[int], d: dict, W: int, H: int, path: Path | None, index: dict | None = None) -> dict:
    rows = {"det_id": np.arange(len(keep), dtype=np.int32), "frame": [], "class_id": [], "class_name": [], "x": [],
            "y": [], "w": [], "h": [], "hint_id": np.array([int(d["hint_id"][i]) for i in keep], np.int32)}
    for i in keep:
        x, y, w, h = (float(d[k][i]) for k in ("x", "y", "w", "h"))
        x0, y0 = max(x, 0.0), max(y, 0.0)
        w, h = min(x + w, W) - x0, min(y + h, H) - y0
        if w <= 0 or h <= 0:
            raise InputError(path, f"box {x:g},{y:g},{float(d['w'][i]):g},{float(d['h'][i]):g} lies outside the "
                                   f"{W}x{H} image", record=f"line {d['line'][i]}", field="x")
        rows["frame"].append(index[int(d["frame"][i])])
        rows["class_id"].append(int(d["class_id"][i]))
        rows["class_name"].append(CATEGORIES[int(d["class_id"][i])])
        rows["x"].append(x0), rows["y"].append(y0), rows["w"].append(w), rows["h"].append(h)
    order = np.argsort(np.asarray(rows["frame"], int), kind="stable")
    out = {k: (np.asarray(v)[order] if k != "det_id" else v) for k, v in rows.items()}
    out["class_name"] = [str(c) for c in out["class_name"]]
    return out


def category_index(path, name: str) -> int:
    if name not in CATEGORIES:
        raise InputError(path, f"class {name!r} is not one of {CATEGORIES}", field="target_class")
    return CATEGORIES.index(name)


# ------------------------------------------------------------------------------------------------ flight data


FLIGHT = ("latitude", "longitude", "altitude_m")


def flight_data(m: mf.Manifest, frames: list[Frame]) -> tuple[dict[str, np.ndarray], dict]:
    """Per selected frame latitude, longitude and altitude above the take-off point (NaN where unknown), and what
    the source says of the camera (``focal_35mm_mm`` where it gives one)."""
    s = m.source
    n = len(frames)
    out = {k: np.full(n, np.nan) for k in FLIGHT}
    camera: dict = {}
    if not s.flight_log:
        return out, camera
    if s.flight_log == "exif":
        f35 = []
        folder = Path(s.images)
        for i, fr in enumerate(frames):
            e = read_exif(folder / fr.name)
            for k in FLIGHT:
                out[k][i] = e.get(k, np.nan)
            if "focal_35mm_mm" in e:
                f35.append(e["focal_35mm_mm"])
        if f35:
            camera = {"focal_35mm_mm": float(np.median(f35)), "source": "exif"}
        return out, camera
    log = read_srt(Path(s.flight_log))
    starts = np.array([r["t0"] for r in log])
    for i, fr in enumerate(frames):
        j = int(np.searchsorted(starts, fr.time_s + 1e-6, side="right")) - 1
        if j < 0 or fr.time_s > log[j]["t1"] + 0.5:
            continue  # the log does not cover this frame
        for k in FLIGHT:
            out[k][i] = log[j].get(k, np.nan)
    f35 = [r["focal_35mm_mm"] for r in log if "focal_35mm_mm" in r]
    if f35:
        camera = {"focal_35mm_mm": float(np.median(f35)), "source": "srt"}
    return out, camera


_SRT_TIME = re.compile(r"(\d+):(\d+):(\d+)[,.](\d+)\s*-->\s*(\d+):(\d+):(\d+)[,.](\d+)")
_SRT_FIELDS = {
    "latitude": (r"\[\s*latitude\s*:\s*([-+\d.]+)", r"GPS\s*\(\s*[-+\d.]+\s*,\s*([-+\d.]+)"),
    "longitude": (r"\[\s*longitude\s*:\s*([-+\d.]+)", r"GPS\s*\(\s*([-+\d.]+)"),
    "altitude_m": (r"rel_alt\s*:\s*([-+\d.]+)", r"\bH\s*[:]?\s*([-+\d.]+)\s*m\b", r"BAROMETER\s*:\s*([-+\d.]+)"),
    "focal_35mm_mm": (r"focal_len\s*:\s*([\d.]+)",),
}


def read_srt(path: Path) -> list[dict]:
    """A DJI subtitle flight log: per cue its start and end (s) and the latitude, longitude, relative altitude
    (m above take-off) and 35 mm focal length it states. Both of DJI's layouts are read: ``[latitude: ..]
    [longitude: ..] [rel_alt: .. abs_alt: ..]`` and the older ``GPS(lon, lat, alt) ... H 50.0m`` /
    ``BAROMETER:50.0``."""
    if not path.exists():
        raise InputError(path, "flight log not found")
    text = path.read_text(errors="replace")
    cues = []
    for block in re.split(r"\n\s*\n", text.replace("\r", "")):
        mt = _SRT_TIME.search(block)
        if not mt:
            continue
        g = [int(x) for x in mt.groups()]
        t0 = g[0] * 3600 + g[1] * 60 + g[2] + g[3] / 10 ** len(mt.group(4))
        t1 = g[4] * 3600 + g[5] * 60 + g[6] + g[7] / 10 ** len(mt.group(8))
        body = re.sub(r"<[^>]+>", " ", block[mt.end():])
        cue = {"t0": t0, "t1": t1}
        for key, pats in _SRT_FIELDS.items():
            for pat in pats:
                mv = re.search(pat, body, re.IGNORECASE)
                if mv:
                    try:
                        cue[key] = float(mv.group(1))
                    except ValueError:
                        raise InputError(path, f"not a number: {mv.group(1)!r}", record=f"cue at {t0:.3f} s",
                                         field=key) from None
                    break
        for key, lim in (("latitude", 90), ("longitude", 180)):
            if key in cue and abs(cue[key]) > lim:
                raise InputError(path, f"{key} {cue[key]} outside [-{lim}, {lim}]", record=f"cue at {t0:.3f} s", field=key)
        if cue.get("latitude") == 0 and cue.get("longitude") == 0:
            cue.pop("latitude"), cue.pop("longitude")  # DJI writes 0, 0 before the GPS fix
        cues.append(cue)
    if not cues:
        raise InputError(path, "no subtitle cues (HH:MM:SS,mmm --> HH:MM:SS,mmm) in the file")
    cues.sort(key=lambda c: c["t0"])
    return cues


_XMP_REL_ALT = re.compile(rb"RelativeAltitude\s*(?:=\s*\"|>)\s*([-+]?[\d.]+)")


def read_exif(path: Path) -> dict:
    """GPS latitude/longitude, the altitude above take-off (DJI's XMP ``RelativeAltitude``; GPS altitude is above
    sea level, so it gives no scale) and the 35 mm equivalent focal length of one photo; keys only where known."""
    import exifread

    with open(path, "rb") as fh:
        tags = exifread.process_file(fh, details=False)
        fh.seek(0)
        head = fh.read(1 << 18)
    out: dict = {}

    def deg(key: str, ref: str, neg: str) -> float | None:
        v, r = tags.get(key), tags.get(ref)
        if v is None or r is None:
            return None
        d, mnt, sec = (float(x.num) / float(x.den) if x.den else 0.0 for x in v.values)
        return -(d + mnt / 60 + sec / 3600) if str(r.values).upper().startswith(neg) else d + mnt / 60 + sec / 3600

    lat = deg("GPS GPSLatitude", "GPS GPSLatitudeRef", "S")
    lon = deg("GPS GPSLongitude", "GPS GPSLongitudeRef", "W")
    if lat is not None and lon is not None and not (lat == 0 and lon == 0):
        out["latitude"], out["longitude"] = lat, lon
    mv = _XMP_REL_ALT.search(head)
    if mv:
        out["altitude_m"] = float(mv.group(1))
    f35 = tags.get("EXIF FocalLengthIn35mmFilm")
    if f35 is not None and f35.values and float(f35.values[0]) > 0:
        out["focal_35mm_mm"] = float(f35.values[0])
    return out


def hfov_from_35mm(f35: float, width: int, height: int) -> float:
    """Horizontal field of view (degrees) of a 35 mm equivalent focal length: the equivalence is on the diagonal
    (43.3 mm), so an image of another aspect ratio than 3:2 has its width's share of it."""
    diag_px = math.hypot(width, height)
    return math.degrees(2 * math.atan(FULL_FRAME_DIAGONAL_MM * width / diag_px / (2 * f35)))
