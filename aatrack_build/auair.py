"""Reading AU-AIR's annotation format, with its real quirks.

Quirks handled (all present in the public AU-AIR files):
- longitude is spelled ``longtitude``;
- some records spell the width key ``image_width:`` (with a colon);
- altitude is in millimetres;
- time is a dict ``{year, month, day, hour, min, sec, ms}`` where date..sec is
  the video's start and ``ms`` the offset into it in milliseconds;
- a box's ``class`` is a position in the top-level ``categories`` list;
- frames are 5 fps stills named ``frame_<YYYYMMDDhhmmss>_<x|xx>_<number>.jpg``;
  the video id is the part between ``frame_`` and the number.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

from aatrack_core.errors import InputError

NAME_RE = re.compile(r"^frame_(\d{14})_(x+)_(\d+)\.jpg$")
FLIGHT_KEYS = ("latitude", "longtitude", "altitude", "linear_x", "linear_y", "linear_z",
               "angle_phi", "angle_theta", "angle_psi")
TIME_KEYS = ("year", "month", "day", "hour", "min", "sec", "ms")
BOX_KEYS = ("top", "left", "height", "width", "class")


@dataclass(frozen=True)
class Box:
    left: float
    top: float
    width: float
    height: float
    class_id: int


@dataclass(frozen=True)
class Record:
    index: int
    image_name: str
    video: str
    video_frame: int
    width: int
    height: int
    timestamp_ms: int
    latitude: float
    longitude: float
    altitude_m: float
    linear: tuple[float, float, float]
    angles: tuple[float, float, float]
    boxes: tuple[Box, ...]


def parse_name(name: str) -> tuple[str, int] | None:
    m = NAME_RE.match(name)
    if not m:
        return None
    return f"{m.group(1)}_{m.group(2)}", int(m.group(3))


def load_json(path: Path) -> dict:
    if not path.exists():
        raise InputError(path, "annotation file not found")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read annotation file ({e})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(path, f"not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    if not isinstance(data, dict):
        raise InputError(path, f"top level must be an object with 'annotations' and 'categories', not {type(data).__name__}")
    for key in ("annotations", "categories"):
        if key not in data:
            raise InputError(path, "missing key", field=key)
        if not isinstance(data[key], list):
            raise InputError(path, f"must be a list, not {type(data[key]).__name__}", field=key)
    for i, c in enumerate(data["categories"]):
        if not isinstance(c, str):
            raise InputError(path, f"category {i} must be a string, not {type(c).__name__}", field="categories")
    return data


def _num(path, rec_id, rec: dict, key: str, integer: bool = False) -> float:
    if key not in rec:
        raise InputError(path, "missing key", record=rec_id, field=key)
    v = rec[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError(path, f"must be a number, got {type(v).__name__} {v!r}", record=rec_id, field=key)
    if not math.isfinite(v):
        raise InputError(path, f"must be finite, got {v!r}", record=rec_id, field=key)
    if integer and float(v) != int(v):
        raise InputError(path, f"must be a whole number, got {v!r}", record=rec_id, field=key)
    return v


def parse_record(path: Path, index: int, rec, n_classes: int, box_tolerance: float = 0.0) -> Record:
    if not isinstance(rec, dict):
        raise InputError(path, f"must be an object, not {type(rec).__name__}", record=index)
    name = rec.get("image_name")
    if name is None:
        raise InputError(path, "missing key", record=index, field="image_name")
    if not isinstance(name, str):
        raise InputError(path, f"must be a string, got {type(name).__name__}", record=index, field="image_name")
    rid = f"{index} ({name})"
    parsed = parse_name(name)
    if parsed is None:
        raise InputError(path, f"{name!r} is not an AU-AIR frame name frame_<YYYYMMDDhhmmss>_<x|xx>_<number>.jpg",
                         record=index, field="image_name")
    video, vframe = parsed
    wkey = "image_width" if "image_width" in rec else ("image_width:" if "image_width:" in rec else "image_width")
    width = _num(path, rid, rec, wkey, integer=True)
    height = _num(path, rid, rec, "image_height", integer=True)
    if width <= 0 or height <= 0:
        raise InputError(path, f"image size must be positive, got {width}x{height}", record=rid, field=wkey)
    t = rec.get("time")
    if t is None:
        raise InputError(path, "missing key", record=rid, field="time")
    if not isinstance(t, dict):
        raise InputError(path, f"must be an object {{year, month, day, hour, min, sec, ms}}, got {type(t).__name__}",
                         record=rid, field="time")
    tv = {k: _num(path, rid, t, k, integer=(k != "ms")) for k in TIME_KEYS}
    try:
        start = dt.datetime(int(tv["year"]), int(tv["month"]), int(tv["day"]), int(tv["hour"]), int(tv["min"]),
                            int(tv["sec"]), tzinfo=dt.timezone.utc)
    except ValueError as e:
        raise InputError(path, f"not a valid date/time ({e})", record=rid, field="time") from None
    ts = int(round(start.timestamp() * 1000 + tv["ms"]))
    fl = {k: float(_num(path, rid, rec, k)) for k in FLIGHT_KEYS}
    if not -90 <= fl["latitude"] <= 90:
        raise InputError(path, f"latitude {fl['latitude']} outside [-90, 90]", record=rid, field="latitude")
    if not -180 <= fl["longtitude"] <= 180:
        raise InputError(path, f"longitude {fl['longtitude']} outside [-180, 180]", record=rid, field="longtitude")
    raw_boxes = rec.get("bbox")
    if raw_boxes is None:
        raise InputError(path, "missing key", record=rid, field="bbox")
    if not isinstance(raw_boxes, list):
        raise InputError(path, f"must be a list, got {type(raw_boxes).__name__}", record=rid, field="bbox")
    boxes = []
    for j, b in enumerate(raw_boxes):
        bid = f"bbox[{j}]"
        if not isinstance(b, dict):
            raise InputError(path, f"must be an object, got {type(b).__name__}", record=rid, field=bid)
        vals = {k: _num(path, rid, b, k, integer=True) if k in b else None for k in BOX_KEYS}
        for k in BOX_KEYS:
            if vals[k] is None:
                raise InputError(path, "missing key", record=rid, field=f"{bid}.{k}")
        cls = int(vals["class"])
        if not 0 <= cls < n_classes:
            raise InputError(path, f"class {cls} is not a position in 'categories' (0..{n_classes - 1})",
                             record=rid, field=f"{bid}.class")
        l, tp, w, h = vals["left"], vals["top"], vals["width"], vals["height"]
        if w <= 0 or h <= 0:
            raise InputError(path, f"box size must be positive, got {w}x{h}", record=rid, field=f"{bid}.width")
        tol = box_tolerance
        if l < -tol or tp < -tol or l + w > width + tol or tp + h > height + tol:
            raise InputError(path, f"box left={l} top={tp} width={w} height={h} lies outside the {int(width)}x{int(height)} image",
                             record=rid, field=bid)
        boxes.append(Box(float(l), float(tp), float(w), float(h), cls))
    return Record(
        index=index, image_name=name, video=video, video_frame=vframe, width=int(width), height=int(height),
        timestamp_ms=ts, latitude=fl["latitude"], longitude=fl["longtitude"], altitude_m=fl["altitude"] / 1000.0,
        linear=(fl["linear_x"], fl["linear_y"], fl["linear_z"]),
        angles=(fl["angle_phi"], fl["angle_theta"], fl["angle_psi"]), boxes=tuple(boxes),
    )


def jpeg_size(path: Path) -> tuple[int, int]:
    """(width, height) from a JPEG's SOF header; raises ValueError for a broken or truncated file."""
    data = path.read_bytes()
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG file (no SOI marker)")
    if b"\xff\xd9" not in data[-4096:]:
        raise ValueError(f"truncated JPEG ({len(data)} bytes, no end-of-image marker)")
    i = 2
    n = len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise ValueError(f"corrupt JPEG marker at byte {i}")
        marker = data[i + 1]
        if marker == 0xFF:
            i += 1
            continue
        seg = int.from_bytes(data[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 9 > n:
                break
            h = int.from_bytes(data[i + 5:i + 7], "big")
            w = int.from_bytes(data[i + 7:i + 9], "big")
            return w, h
        i += 2 + seg
    raise ValueError("no frame header (SOF) found")
