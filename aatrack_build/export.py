"""A built sequence in the layouts tracker toolkits read: GOT-10k, LaSOT, MOTChallenge, VOT (docs/export.md).

The single-object formats get one folder per tracked object, spanning its first to its last row; MOTChallenge gets
the whole sequence with every track. The evaluated box G_t is the project's: a row flagged occluded, or a frame of
the span with no row, is an empty G_t (absent in VOT, ``absence.label`` in GOT-10k, ``full_occlusion.txt`` in
LaSOT). Frames are hard-linked where the file system allows (copied otherwise, or with ``copy=True``). Beside them,
``aatrack/<seq>/`` holds the sidecars: camera poses in the ground frame, intrinsics, the ground plane and the depth
maps. Each sequence's folders are written aside and moved into place when complete.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np

from aatrack_core import manifest as mf
from aatrack_core import schema
from aatrack_core.errors import AatrackError
from aatrack_core.fsutil import atomic_write_text
from aatrack_core.layout import Layout
from aatrack_core.ui import info, progress
from aatrack_core.vehicles import CATEGORIES

from .tracks import Config as TracksConfig
from .tracks import border_cut

FORMATS = ("got10k", "lasot", "mot", "vot")
MOT_CLASS = {"Human": 1, "Bicycle": 4, "Motorbike": 5}
"""MOT17's class ids for the AU-AIR classes it has; every other vehicle is 3 (car)."""


def cover_level(visible: np.ndarray, occluded: np.ndarray) -> np.ndarray:
    """GOT-10k's cover levels, 0-8: 0 fully hidden, 1-7 the visible fraction in steps of 15 % from 0, 8 in full view.
    Rows with no estimate (NaN: imported flags) read 0 when flagged occluded, 8 when not."""
    v = np.where(np.isfinite(visible), visible, np.where(occluded, 0.0, 1.0))
    return np.where(v <= 0, 0, np.where(v >= 1, 8, np.minimum(1 + np.floor(v / 0.15), 7))).astype(int)


class _Objects:
    """Per tracked object: the frames of its span, their boxes (NaN without a row), flags and visible fractions."""

    def __init__(self, layout: Layout, W: int, H: int):
        if not layout.tracks.exists():
            raise AatrackError(f"{layout.tracks} is missing: build the tracks stage first (aatrack build {layout.seq})")
        t = schema.read_parquet(layout.tracks, "tracks").to_pydict()
        self.items = []
        tid = np.asarray(t["track_id"])
        for k in sorted(set(tid.tolist())):
            idx = np.flatnonzero(tid == k)
            idx = idx[np.argsort(np.asarray(t["frame"])[idx])]
            fr = np.asarray(t["frame"])[idx]
            span = np.arange(fr[0], fr[-1] + 1)
            pos = fr - fr[0]
            box = np.full((len(span), 4), np.nan)
            box[pos] = np.column_stack([np.asarray(t[c])[idx] for c in "xywh"])
            has = np.zeros(len(span), bool)
            has[pos] = True
            occ = np.zeros(len(span), bool)  # flagged rows; a frame with no row (its box outside the image) is absent
            occ[pos] = np.asarray(t["occluded"])[idx]
            vis = np.zeros(len(span))
            vis[pos] = np.asarray(t["visible_fraction"], float)[idx]
            cut = np.zeros(len(span), bool)
            cut[pos] = border_cut(box[pos], W, H, TracksConfig().border_px).any(1)
            cls = int(np.bincount(np.asarray(t["class_id"])[idx]).argmax())
            self.items.append({"track_id": int(k), "frames": span, "box": box, "has": has, "occluded": occ,
                               "visible": vis, "cut": cut, "cls": cls, "absent": occ | ~has})


def _fmt_box(b: np.ndarray) -> str:
    return "nan,nan,nan,nan" if not np.isfinite(b).all() else ",".join(f"{v:.2f}" for v in b)


def _place(src: Path, dst: Path, copy: bool) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if src.suffix.lower() not in (".jpg", ".jpeg"):
        import cv2

        img = cv2.imread(str(src))
        if img is None:
            raise AatrackError(f"{src}: cannot read the frame to export it")
        cv2.imwrite(str(dst), img)
        return
    if not copy:
        try:
            os.link(src, dst)
            return
        except OSError:
            pass
    shutil.copy2(src, dst)


def export(m: mf.Manifest, layout: Layout, fmt: str, out: Path, copy: bool = False) -> list[Path]:
    """Write ``m``'s built sequence in ``fmt`` under ``out``; returns the folders written."""
    if fmt not in FORMATS:
        raise AatrackError(f"unknown export format {fmt!r}: one of {', '.join(FORMATS)}")
    for p in (layout.frames, layout.poses):
        if not p.exists():
            raise AatrackError(f"{p} is missing: build the sequence first (aatrack build {m.name})")
    frames = schema.read_parquet(layout.frames, "frames").to_pydict()
    W, H = int(frames["width"][0]), int(frames["height"][0])
    objs = _Objects(layout, W, H)
    _, image_dir = mf.input_paths(m, layout)
    images = [image_dir / n for n in frames["image_name"]]
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out, prefix=".export-") as tmp:
        stage = Path(tmp)
        written = {"got10k": _got10k, "lasot": _lasot, "mot": _mot, "vot": _vot}[fmt](
            m, objs, images, W, H, stage, copy)
        _sidecars(m, layout, frames, stage / "aatrack" / m.name, copy)
        written.append(Path("aatrack") / m.name)
        for rel in written:
            dst = out / rel
            if dst.exists():
                shutil.rmtree(dst)
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(stage / rel, dst)
    _update_list(fmt, out, m.name, [r for r in written if r.parts[0] != "aatrack"])
    info(f"  {m.name}: {len(objs.items)} tracked objects exported as {fmt} under {out}")
    return [out / r for r in written]


def _name(m: mf.Manifest, o: dict) -> str:
    return f"{m.name}_{o['track_id']:03d}"


def _frames_txt(o: dict, images: list[Path]) -> str:
    return "".join(f"{i + 1} {f} {images[f].name}\n" for i, f in enumerate(o["frames"]))


def _objects_placed(m, objs, images, stage, copy, fmt, folder, img_dir):
    """Each object's folder (``folder(o)``, relative) with its frames in ``img_dir`` and ``frames.txt``."""
    for o in progress(objs.items, f"{m.name}: {fmt}"):
        rel = folder(o)
        d = stage / rel
        for i, f in enumerate(o["frames"]):
            _place(images[f], d / img_dir / f"{i + 1:08d}.jpg", copy)
        (d / "frames.txt").write_text(_frames_txt(o, images))
        yield o, rel, d


def _got10k(m, objs, images, W, H, stage, copy) -> list[Path]:
    out = []
    for o, rel, d in _objects_placed(m, objs, images, stage, copy, "got10k", lambda o: Path("val") / _name(m, o), "."):
        (d / "groundtruth.txt").write_text("".join(_fmt_box(b) + "\n" for b in o["box"]))
        (d / "absence.label").write_text("".join(f"{int(a)}\n" for a in o["absent"]))
        (d / "cover.label").write_text("".join(f"{c}\n" for c in cover_level(o["visible"], o["occluded"])))
        (d / "cut_by_image.label").write_text("".join(f"{int(c)}\n" for c in o["cut"]))
        (d / "meta_info.ini").write_text(
            "[METAINFO]\n" f"url: aatrack {m.name} track {o['track_id']}\n"
            f"begin_frame: {o['frames'][0]}\nend_frame: {o['frames'][-1]}\nobject_class: {_category(o)}\n"
            "motion_class: driving\nmajor_class: vehicle\nroot_class: object\nmotion_adverb: ahead\n"
            f"resolution: ({W}, {H})\n")
        out.append(rel)
    return out


def _category(o: dict) -> str:
    return CATEGORIES[o["cls"]].lower()


def _lasot(m, objs, images, W, H, stage, copy) -> list[Path]:
    out = []
    for o, rel, d in _objects_placed(m, objs, images, stage, copy, "lasot",
                                     lambda o: Path(_category(o)) / f"{_category(o)}-{_name(m, o)}", "img"):
        (d / "groundtruth.txt").write_text("".join(_fmt_box(b) + "\n" for b in o["box"]))
        (d / "full_occlusion.txt").write_text(",".join(str(int(a)) for a in o["absent"]) + "\n")
        (d / "out_of_view.txt").write_text(",".join(str(int(not h)) for h in o["has"]) + "\n")
        (d / "nlp.txt").write_text(f"the {_category(o)} of track {o['track_id']} in {m.name}\n")
        out.append(rel)
    return out


def _vot(m, objs, images, W, H, stage, copy) -> list[Path]:
    out = []
    for o, rel, d in _objects_placed(m, objs, images, stage, copy, "vot", lambda o: Path(_name(m, o)), "color"):
        gt = np.where(o["absent"][:, None], np.nan, o["box"])
        (d / "groundtruth.txt").write_text("".join(_fmt_box(b) + "\n" for b in gt))
        (d / "occlusion.tag").write_text("".join(f"{int(x)}\n" for x in o["occluded"]))
        (d / "absence.tag").write_text("".join(f"{int(x)}\n" for x in o["absent"]))
        (d / "sequence").write_text(f"channels.color=color/%08d.jpg\nfps={m.sample_rate_hz:g}\nformat=default\n"
                                    f"width={W}\nheight={H}\nlength={len(o['frames'])}\n")
        out.append(rel)
    return out


def _mot(m, objs, images, W, H, stage, copy) -> list[Path]:
    rel = Path(m.name)
    d = stage / rel
    for i, p in enumerate(progress(images, f"{m.name}: mot frames")):
        _place(p, d / "img1" / f"{i + 1:06d}.jpg", copy)
    lines = []
    for o in objs.items:
        cls = MOT_CLASS.get(CATEGORIES[o["cls"]], 3)
        for f, b, h, v, occ in zip(o["frames"], o["box"], o["has"], o["visible"], o["occluded"]):
            if h:
                vis = v if np.isfinite(v) else (0.0 if occ else 1.0)
                lines.append((f + 1, o["track_id"] + 1, *b, 1, cls, vis))
    lines.sort()
    (d / "gt").mkdir(parents=True, exist_ok=True)
    (d / "gt" / "gt.txt").write_text("".join(
        f"{f},{t},{x:.2f},{y:.2f},{w:.2f},{h:.2f},{c},{k},{v:.3f}\n" for f, t, x, y, w, h, c, k, v in lines))
    (d / "seqinfo.ini").write_text(f"[Sequence]\nname={m.name}\nimDir=img1\nframeRate={m.sample_rate_hz:g}\n"
                                   f"seqLength={len(images)}\nimWidth={W}\nimHeight={H}\nimExt=.jpg\n")
    return [rel]


def _sidecars(m: mf.Manifest, layout: Layout, frames: dict, d: Path, copy: bool) -> None:
    """poses.txt (frame, registered, qw qx qy qz, tx ty tz: world -> camera in the ground frame, metres),
    intrinsics.txt (frame, fx fy cx cy), ground_plane.json and the depth maps (depth/, as the build has them)."""
    d.mkdir(parents=True, exist_ok=True)
    P = schema.read_parquet(layout.poses, "poses").to_pydict()
    (d / "poses.txt").write_text("# frame registered qw qx qy qz tx ty tz (world -> camera, ground frame, m)\n" + "".join(
        f"{f} {int(r)} " + " ".join(f"{v:.9g}" for v in (*q, *t)) + "\n"
        for f, r, q, t in zip(P["frame"], P["registered"], P["qvec"], P["tvec"])))
    (d / "intrinsics.txt").write_text("# frame fx fy cx cy (pixels, pinhole)\n" + "".join(
        f"{f} {a:.6f} {b:.6f} {c:.6f} {e:.6f}\n" for f, a, b, c, e in zip(P["frame"], P["fx"], P["fy"], P["cx"], P["cy"])))
    (d / "frames.txt").write_text("".join(f"{f} {n}\n" for f, n in zip(frames["frame"], frames["image_name"])))
    if layout.ground_plane.exists():
        shutil.copy2(layout.ground_plane, d / "ground_plane.json")
    if layout.depth.exists():
        for p in sorted(layout.depth.iterdir()):
            if p.is_file():
                dst = d / "depth" / p.name
                dst.parent.mkdir(parents=True, exist_ok=True)
                try:
                    if copy:
                        raise OSError
                    os.link(p, dst)
                except OSError:
                    shutil.copy2(p, dst)
    atomic_write_text(d / "sidecars.json", json.dumps({"sequence": m.name, "width": int(frames["width"][0]),
                                                       "height": int(frames["height"][0]),
                                                       "fps": m.sample_rate_hz}, indent=1))


def _update_list(fmt: str, out: Path, seq: str, written: list[Path]) -> None:
    """The format's index of sequences (list.txt, MOT's seqmap.txt), keeping other sequences' entries."""
    if fmt == "lasot":
        return  # LaSOT is read by globbing its category folders
    lst = {"got10k": out / "val" / "list.txt", "vot": out / "list.txt", "mot": out / "seqmap.txt"}[fmt]
    names = [r.name for r in written]
    old = lst.read_text().split() if lst.exists() else []
    if fmt == "mot":
        old = old[1:]
    mine = re.compile(rf"{re.escape(seq)}(_\d{{3}})?")
    keep = [n for n in old if not mine.fullmatch(n)]
    body = sorted(set(keep + names))
    atomic_write_text(lst, ("name\n" if fmt == "mot" else "") + "".join(n + "\n" for n in body))
