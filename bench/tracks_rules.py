"""Does each rule of the tracks stage pay on the sweeps? ``python -m bench.tracks_rules [ROOT ...]``

The tracks stage runs into a scratch folder on every built sweep variant under each build folder given (default
``build``, ``build/fresh`` and ``build/third``: the three sweeps of the README), on the same depth maps and poses:
once with the defaults, once with each rule of ``RULES`` switched off and once with each setting of
``ALTERNATIVES`` in place of its default. Each run is scored against the generator's truth (``quality.tracks``).
Writes ``bench/out/tracks_rules.{json,md}``: median and worst of IDF1, moving precision and recall and occlusion
F1 for the tune half (the even seeds of every sweep given) and the held-out half (the odd seeds), how many variants
miss each bar, and each half's occlusion F1 with its rows counted together (pooled); and the extent the moving rule
measures for the pure parked tracks, with the boxes cut by the image border as they are and completed. A rule is
kept when it pays on the tune half; the held-out column shows whether that holds.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from aatrack_build import quality, tracks
from aatrack_core import manifest as mf
from aatrack_core import schema
from aatrack_core.depth import DepthMaps
from aatrack_core.fsutil import atomic_write_text
from aatrack_core.layout import Layout

from .depth_oracle import _Scratch

OUT = Path(__file__).resolve().parent / "out"
ROOTS = ("build", "build/fresh", "build/third")
KEYS = {"idf1": 0.95, "moving_precision": 0.95, "moving_recall": 0.95, "occlusion_f1": 0.90}
POOLED = ("occlusion_true_rows", "occlusion_false_flags", "occlusion_recall")  # a part's rows counted together
RULES = {  # rule -> the parameters that switch it off
    "border-cut boxes completed for the moving rule": {"unclip_max_frames": 0},
    "moving extent 2 m (3 m before the completed boxes)": {"moving_min_extent_m": 3.0},
    "stitching only forwards": {"stitch_max_turn_deg": 180.0},
    "a still car in a lane another drove through is in traffic": {"traffic_spot_m": -1.0},
    "moving when fast for 2 s in all": {"moving_min_time_s": float("inf")},
    "stitching allows the joined boxes' positions 1 m of error": {"stitch_position_error_m": 0.0},
    "a car standing in one place is stitched across any gap": {"stitch_standing_any_gap": False},
    "the path (and the occlusion cuboid) from the completed border-cut boxes": {"path_whole_boxes": False},
    "stitching allows a cut end box its centre's error": {"stitch_cut_error": False},
    "a track cut by the border in every box completed from its class's box": {"unclip_class_size": False},
}
ALTERNATIVES = {  # settings tried in place of a default and not kept
    "occluded from 8 % hidden (default 10 %, the truth's line)": {"depth_min_fraction": 0.08},
    "occluded from 6 % hidden": {"depth_min_fraction": 0.06},
    "stitched across gaps up to 15 s (default 6 s)": {"stitch_max_s": 15.0},
    "moving when fast for 1 s in all (default 2 s)": {"moving_min_time_s": 1.0},
    "moving when fast for 3 s in all": {"moving_min_time_s": 3.0},
    "stitching allows the joined boxes' positions 2.5 m of error (default 1 m)": {"stitch_position_error_m": 2.5},
    "no running median of the hidden fraction (default 3 frames)": {"depth_smooth_frames": 1},
    "the hidden fraction's running median over 5 frames": {"depth_smooth_frames": 5},
    "tracks of 3 detections kept (default 5)": {"min_detections": 3},
    "tracks of 4 detections kept": {"min_detections": 4},
    "tracks of 8 detections or more kept": {"min_detections": 8},
}


def part(seed: int) -> str:
    return "tune" if seed % 2 == 0 else "held-out"


def score(cfg: tracks.Config, variants: list[tuple[Path, Path]], tmp: Path) -> dict[str, dict]:
    out = {}
    for root, man in variants:
        m = mf.load(str(man))
        scratch = tmp / f"{root.name}_{man.stem}"
        scratch.mkdir(parents=True, exist_ok=True)
        lay = _Scratch(root, man.stem, scratch, Layout(root, man.stem).depth)
        with contextlib.redirect_stderr(io.StringIO()):
            tracks.run(cfg, lay, m)
        q = quality.tracks(lay)
        out[man.stem] = {k: q[k] for k in (*KEYS, *POOLED)}
    return out


DRIFT = {"cut boxes as they are": 0, "completed from a whole box within 10 frames": 10,
         "completed from the nearest whole box": tracks.Config().unclip_max_frames}


def parked_drift(root: Path, man: Path) -> dict[str, list[float]]:
    """The moving rule's extent (m) of every pure parked track (all its detections from one parked object, at least
    ``min_detections``), with the border-cut boxes as they are and completed (``DRIFT``): what the rule's 2 m must
    stay above."""
    cfg = tracks.Config()
    m, lay = mf.load(str(man)), Layout(root, man.stem)
    frames = schema.read_parquet(lay.frames, "frames").to_pydict()
    det = schema.read_parquet(lay.detections, "detections").to_pydict()
    cams = tracks.Cameras(schema.read_parquet(lay.poses, "poses").to_pydict())
    with contextlib.redirect_stderr(io.StringIO()):
        groups, _ = tracks.tracklets(cfg, lay, m, frames, det, cams, DepthMaps(lay.depth, cache_frames=4))
    objs = schema.read_parquet(lay.truth / "objects.parquet", "truth_objects").to_pydict()
    parked = {o for o, mv in zip(objs["oid"], objs["moving"]) if not mv}
    oid = quality.detection_objects(schema.read_parquet(lay.truth / "object_frames.parquet",
                                                        "truth_object_frames").to_pydict(), det)
    pure = [g for g in groups if len(g) >= cfg.min_detections and len({oid[i] for i in g}) == 1 and oid[g[0]] in parked]
    W, H = frames["width"][0], frames["height"][0]
    fr = np.asarray(det["frame"])
    out = {}
    for name, frames_ in DRIFT.items():
        xy = tracks.unclipped_positions(pure, det, cams, dataclasses.replace(cfg, unclip_max_frames=frames_), W, H)
        out[name] = [tracks.ground_motion(fr[g], xy[g], m.sample_rate_hz, cfg)[0] for g in pure]
    return out


def summary(per: dict[str, dict], parts: dict[str, str]) -> dict:
    res = {}
    for p in ("tune", "held-out"):
        for k, bar in KEYS.items():
            v = [r[k] for s, r in per.items() if parts[s] == p and r[k] is not None]
            if v:
                res.setdefault(p, {})[k] = {"median": float(np.median(v)), "worst": float(min(v)),
                                             "misses": int(sum(x < bar for x in v)), "n": len(v)}
        rows = [r for s, r in per.items() if parts[s] == p]
        tp = sum(round(r["occlusion_recall"] * r["occlusion_true_rows"]) for r in rows)
        fn = sum(r["occlusion_true_rows"] for r in rows) - tp
        fp = sum(r["occlusion_false_flags"] for r in rows)
        if rows:
            res.setdefault(p, {})["pooled_occlusion_f1"] = 2 * tp / max(2 * tp + fp + fn, 1)
    return res


def main(roots: list[str]) -> None:
    roots = roots or [r for r in ROOTS if (Path(r) / "sweep" / "manifests").exists()]
    variants, parts = [], {}
    for r in roots:
        for man in sorted((Path(r) / "sweep" / "manifests").glob("*.toml")):
            if (Path(r) / man.stem / "tracks.parquet").exists():
                variants.append((Path(r), man))
                parts[man.stem] = part(int(man.stem.split("_")[-1]))
    if not variants:
        sys.exit("no built sweep variant: run `aatrack sweep 8` first")
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, off in {"defaults": {}, **RULES, **ALTERNATIVES}.items():
            cfg = dataclasses.replace(tracks.Config(), **off)
            per = score(cfg, variants, Path(tmp))
            rows[name] = {"switched": off, "per_variant": per, "summary": summary(per, parts)}
            print(f"{name}: done", flush=True)
    drift = {p: {name: [] for name in DRIFT} for p in ("tune", "held-out")}
    for root, man in variants:
        for name, ext in parked_drift(root, man).items():
            drift[parts[man.stem]][name] += ext
    OUT.mkdir(parents=True, exist_ok=True)
    atomic_write_text(OUT / "tracks_rules.json", json.dumps({"runs": rows, "parked_drift_m": drift}, indent=1))
    lines = ["Median / worst (misses of the bar) per part: tune = the even seeds of every sweep given, held-out = the "
             "odd seeds; pooled occlusion F1 counts a part's rows together.", "",
             "| run | part | " + " | ".join(KEYS) + " | pooled occlusion F1 |", "|---|---|" + "---|" * (len(KEYS) + 1)]
    for name, row in rows.items():
        label = name if name == "defaults" else (f"instead: {name}" if name in ALTERNATIVES else f"without: {name}")
        for p, fig in row["summary"].items():
            lines.append(f"| {label} | {p} | " + " | ".join(
                f"{fig[k]['median']:.3f} / {fig[k]['worst']:.3f} ({fig[k]['misses']} of {fig[k]['n']})"
                if k in fig else "—" for k in KEYS) + f" | {fig['pooled_occlusion_f1']:.3f} |")
    lines += ["", "The moving rule's extent (m) of the pure parked tracks (one parked object each, at least 5 detections): "
              "median / 99th percentile / largest.", "", "| boxes cut by the border | part | tracks | extent m |",
              "|---|---|---|---|"]
    for p, per in drift.items():
        for name, v in per.items():
            if v:
                lines.append(f"| {name} | {p} | {len(v)} | {np.median(v):.2f} / {np.percentile(v, 99):.2f} / "
                             f"{max(v):.2f} |")
    atomic_write_text(OUT / "tracks_rules.md", "\n".join(lines) + "\n")
    print(f"wrote {OUT / 'tracks_rules.md'}")


if __name__ == "__main__":
    main(sys.argv[1:])
