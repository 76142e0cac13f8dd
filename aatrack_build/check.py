"""Stage ``check``: data-quality checks of a built sequence -> quality.json and a short summary.

Every artifact is validated against schemas/ and for consistency; stage
figures are held against thresholds; where truth/ exists the errors of the
reconstruction, depth and tracks against it are added. A failed check writes
quality.json and stops with its name and numbers (the stage stays unfinished).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from aatrack_core import manifest as mf
from aatrack_core import schema
from aatrack_core.errors import AatrackError, StageError
from aatrack_core.fsutil import atomic_write_text
from aatrack_core.layout import Layout
from aatrack_core.ui import info

CODE = ("aatrack_build.quality", "aatrack_build.pictures")


@dataclass(frozen=True)
class Config:
    min_registered_fraction: float = 0.98
    max_reproj_error_px: float = 1.5
    min_plane_inlier_ratio: float = 0.05
    """As the cloud stage's bar (``cloud.Config.min_inlier_ratio``): a wooded scene's ground has few points."""
    max_plane_rms_frac: float = 0.02
    """The ground plane's inliers lie within this fraction of the median range to the ground along the cameras'
    optical axes (RMS): 0.5 m at 25 m. How well the ground is measured follows the triangulation geometry (a
    hover's short baselines give noisier points than an orbit), so the bar is relative to the range, not a fixed
    distance. (It was the camera height, which is the range only looking straight down: a hover at 50 m pitched
    53 degrees down, sweep_5805, sees the ground at 61 m, and its inliers' 1.13 m RMS failed a 0.98 m limit while its
    depth maps' ground AbsRel read 1.4 %. On the sixth and first sweeps' builds and seq0/seq1 no other outcome
    changes: the range is 1.0-1.5 times the height.)"""
    min_depth_coverage: float = 0.95
    """Fraction of the cells of a depth map that must be valid, among those whose ray meets the ground plane nearer
    than the depth stage's ``max_ground_range_m`` (``ground_cells``): a view that takes in the horizon has sky and
    far land in it that no ground can cover (UAV123 truck4, looking 10-16 degrees down: 52 % of its worst frame's
    cells are valid, 98.6 % of those whose plane depth is under 400 m). Looking down, every cell is such a cell
    (seq0, seq1, the sweep: 100 % either way)."""
    min_tracks: int = 1
    # against truth (generated sequences)
    max_camera_error_sim3_pct_of_path: float = 0.5
    max_camera_error_metric_pct_of_altitude: float = 2.0
    max_scale_error_pct: float = 2.0
    max_ground_normal_error_deg: float = 1.0
    max_depth_ground_abs_rel_pct: float = 2.0
    min_depth_structure_nearer_pct: float = 80.0
    max_depth_ground_as_structure_pct: float = 3.0
    min_idf1: float = 0.95
    min_moving_precision: float = 0.95
    min_moving_recall: float = 0.95
    min_occlusion_f1: float = 0.90
    enforce_truth: bool = True
    """Fail on truth thresholds too (set false for exploratory profiles such as tiny)."""


FIGURES = {"registered fraction", "mean reprojection error px", "plane inlier ratio", "plane inlier rms m",
           "local ground off its plane m", "depth coverage (worst frame)", "moving tracks"}
"""Checks of a figure against a limit, not of an artifact's integrity."""


def ground_range(po: dict) -> float:
    """Median distance (m) from the registered cameras to the ground plane along their optical axes (ground
    frame, z up); an axis less than 3 degrees below the horizon counts as looking down from its height."""
    from aatrack_core.geometry import qvec_to_rotmat

    reg = np.asarray(po["registered"], bool)
    if not reg.any():
        return float("nan")
    h = np.array(po["centre"], float)[reg, 2]
    down = np.array([-qvec_to_rotmat(q)[2, 2] for q in np.asarray(po["qvec"], float)[reg]])
    return float(np.median(np.where(down > np.sin(np.radians(3.0)), h / np.maximum(down, 1e-6), h)))


def ground_cells(po: dict, i: int, grid: tuple[int, int], stride: int, max_range_m: float) -> np.ndarray:
    """The cells of row ``i``'s depth grid (``grid``: height, width; cell centres ``stride`` pixels apart, as the
    depth stage bakes them) whose ground-plane depth (``aatrack_core.depth.ground_depth``, z = 0 of the ground frame)
    is nearer than ``max_range_m``: the cells the depth stage can make valid from the plane alone."""
    from aatrack_core.depth import ground_depth
    from aatrack_core.geometry import qvec_to_rotmat

    fx, fy, cx, cy = (float(po[k][i]) for k in ("fx", "fy", "cx", "cy"))
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    R, t = qvec_to_rotmat(po["qvec"][i]), np.asarray(po["tvec"][i], float)
    z = ground_depth(K, R, t, _cell_centres(tuple(grid), stride))
    return (np.isfinite(z) & (z < max_range_m)).reshape(grid)


@lru_cache(maxsize=4)
def _cell_centres(grid: tuple[int, int], stride: int) -> np.ndarray:
    """The pixel centres of a depth grid's cells, row by row, as the depth stage bakes them (read-only)."""
    gh, gw = grid
    uv = np.stack(np.meshgrid(np.arange(gw) * stride + stride / 2.0, np.arange(gh) * stride + stride / 2.0), -1)
    uv = uv.reshape(-1, 2)
    uv.flags.writeable = False
    return uv


def outputs(layout: Layout) -> list[Path]:
    return [layout.quality]


class Checks:
    def __init__(self):
        self.items: list[dict] = []

    def add(self, name: str, ok: bool, value, limit=None, detail: str = "", enforce: bool = True):
        self.items.append({"check": name, "ok": bool(ok), "value": value, "limit": limit, "detail": detail,
                           "enforced": enforce})

    def failed(self):
        return [c for c in self.items if not c["ok"] and c["enforced"]]


def run(cfg: Config, layout: Layout, m: mf.Manifest) -> Path:
    c = Checks()
    arts = {}
    for name, path in (("frames", layout.frames), ("detections", layout.detections), ("poses", layout.poses),
                       ("poses", layout.poses_sfm), ("points", layout.points), ("tracks", layout.tracks),
                       ("depth_index", layout.depth_index)):
        try:
            arts[path.name] = schema.read_parquet(path, name).to_pydict()
            c.add(f"schema:{path.relative_to(layout.dir)}", True, "ok")
        except AatrackError as e:
            c.add(f"schema:{path.relative_to(layout.dir)}", False, str(e))
    try:
        plane = schema.read_json(layout.ground_plane, "ground_plane")
        c.add("schema:ground_plane.json", True, "ok")
    except AatrackError as e:
        plane = None
        c.add("schema:ground_plane.json", False, str(e))
    fr, po, dt, tr, di = (arts.get(k) for k in ("frames.parquet", "poses.parquet", "detections.parquet",
                                                  "tracks.parquet", "depth_index.parquet"))
    if fr is not None:
        n = len(fr["frame"])
        if "frames" in m.expected:
            c.add("frames match manifest", n == m.expected["frames"], n, m.expected["frames"])
        W, H = fr["width"][0], fr["height"][0]
    if fr is not None and po is not None:
        c.add("a pose row per frame", po["frame"] == fr["frame"], len(po["frame"]), n)
        reg = float(np.mean(po["registered"]))
        c.add("registered fraction", reg >= cfg.min_registered_fraction, reg, cfg.min_registered_fraction)
        err = np.nanmean(np.array(po["reproj_error"], float))
        c.add("mean reprojection error px", err <= cfg.max_reproj_error_px, float(err), cfg.max_reproj_error_px)
    if dt is not None and fr is not None:
        x, y, w, h = (np.array(dt[k]) for k in ("x", "y", "w", "h"))
        bad = int(((x + w > W + 1e-3) | (y + h > H + 1e-3)).sum())
        c.add("detection boxes inside the image", bad == 0, bad, 0)
    if plane is not None:
        c.add("plane inlier ratio", plane["inlier_ratio"] >= cfg.min_plane_inlier_ratio, plane["inlier_ratio"],
              cfg.min_plane_inlier_ratio)
        r = ground_range(po) if po is not None else float("nan")
        lim = cfg.max_plane_rms_frac * r
        c.add("plane inlier rms m", plane["inlier_rms_m"] <= lim, plane["inlier_rms_m"], round(lim, 3),
              f"{100 * cfg.max_plane_rms_frac:g} % of the median range to the ground along the view, {r:.1f} m")
        if "ground_relief_m" in plane and "ransac_threshold_m" in plane:
            lo, hi = plane["ground_relief_m"]
            off = max(lo, -hi, 0.0)
            c.add("local ground off its plane m", off <= plane["ransac_threshold_m"], off,
                  round(plane["ransac_threshold_m"], 3),
                  f"the height field's 5th-95th percentile heights {lo:+.2f} to {hi:+.2f} m should straddle the plane "
                  f"(its mean) within the inlier distance; wholly off it, the plane and the field disagree: a bent "
                  f"model (sfm/report.json: the focal length) or a plane that is not the ground")
    if di is not None and po is not None:
        c.add("depth for every registered frame", di["has_depth"] == po["registered"], int(sum(di["has_depth"])),
              int(sum(po["registered"])))
        from .depth import Config as DepthConfig

        cov, wrong = [], []
        built = json.loads(layout.effective_config.read_text()) if layout.effective_config.exists() else {}
        far = float(built.get("stages", {}).get("depth", {}).get("max_ground_range_m", DepthConfig().max_ground_range_m))
        row = {f: i for i, f in enumerate(po["frame"])}
        for f, ok, name, gw, gh in zip(di["frame"], di["has_depth"], di["file"], di["grid_width"], di["grid_height"]):
            if not ok:
                continue
            try:
                with np.load(layout.depth / name) as z:
                    d = z["depth"]
                    v = np.unpackbits(z["valid"])[: gw * gh].astype(bool)
                if d.shape != (gh, gw):
                    wrong.append(f"{name}: {d.shape} != {(gh, gw)}")
                if v.all() or fr is None:  # every cell valid: nothing to leave out
                    cov.append(float(v.mean()))
                    continue
                seen = ground_cells(po, row[f], (gh, gw), int(np.ceil(W / gw)), far).ravel()
                cov.append(float(v[seen].mean()) if seen.any() else 1.0)
            except (OSError, ValueError, KeyError) as e:
                wrong.append(f"{name}: {e}")
        c.add("depth maps readable and of the indexed size", not wrong, len(wrong), 0, "; ".join(wrong[:3]))
        mc = float(np.min(cov)) if cov else 0.0
        c.add("depth coverage (worst frame)", mc >= cfg.min_depth_coverage, mc, cfg.min_depth_coverage)
    if tr is not None and fr is not None:
        keys = list(zip(tr["track_id"], tr["frame"]))
        c.add("one row per (track, frame)", len(keys) == len(set(keys)), len(keys) - len(set(keys)), 0)
        x, y, w, h = (np.array(tr[k]) for k in ("x", "y", "w", "h"))
        bad = int(((x < 0) | (y < 0) | (x + w > W + 1e-3) | (y + h > H + 1e-3)).sum())
        c.add("track boxes inside the image", bad == 0, bad, 0)
        # occlusion flags only inside tracks: a flagged row lies within the span of its track's observed boxes
        # (detected or hand-made; interpolated rows only bridge gaps)
        span: dict[int, list[int]] = {}
        for t, f, src in zip(tr["track_id"], tr["frame"], tr["source"]):
            if src != "interpolated":
                s = span.setdefault(t, [f, f])
                s[0], s[1] = min(s[0], f), max(s[1], f)
        outside = sum(1 for t, f, o in zip(tr["track_id"], tr["frame"], tr["occluded"])
                      if o and (t not in span or not span[t][0] <= f <= span[t][1]))
        c.add("occlusion flags only inside tracks", outside == 0, outside, 0)
        ntr = len(set(tr["track_id"]))
        c.add("moving tracks", ntr >= cfg.min_tracks, ntr, cfg.min_tracks)
    # stamps match files
    for st in sorted(layout.stamps.glob("*.json")) if layout.stamps.exists() else []:
        if st.name == "hashcache.json":
            continue
        from aatrack_core.fsutil import sha256_file

        stamp = json.loads(st.read_text())
        bad = []
        for rel, digest in stamp.get("outputs", {}).items():
            p = layout.dir / rel
            if p.is_file() and sha256_file(p) != digest:
                bad.append(rel)
        c.add(f"stamp {st.stem} matches its files", not bad, len(bad), 0, ", ".join(bad))
    truth = {}
    # the errors against truth are measured whenever the artifacts are whole: a figure beyond its limit (a noisy
    # ground, a weak model) still leaves every artifact readable
    whole = not [x for x in c.failed() if x["check"] not in FIGURES]
    if layout.truth.exists() and whole:
        from . import quality

        e = quality.reconstruction(layout)
        truth["reconstruction"] = e
        t = cfg.enforce_truth
        c.add("truth: registered fraction", e["registered_fraction"] >= 0.98, e["registered_fraction"], 0.98, enforce=t)
        c.add("truth: camera error after Sim(3), % of path", e["camera_error_sim3_pct_of_path"] <= cfg.max_camera_error_sim3_pct_of_path,
              e["camera_error_sim3_pct_of_path"], cfg.max_camera_error_sim3_pct_of_path, enforce=t)
        c.add("truth: metric camera error, % of altitude", e["camera_error_metric_pct_of_altitude"] <= cfg.max_camera_error_metric_pct_of_altitude,
              e["camera_error_metric_pct_of_altitude"], cfg.max_camera_error_metric_pct_of_altitude, enforce=t)
        c.add("truth: scale error %", abs(e["scale_error_pct"]) <= cfg.max_scale_error_pct, e["scale_error_pct"],
              cfg.max_scale_error_pct, enforce=t)
        c.add("truth: ground normal error deg", e["ground_normal_error_deg"] <= cfg.max_ground_normal_error_deg,
              e["ground_normal_error_deg"], cfg.max_ground_normal_error_deg, enforce=t)
        d = quality.depth(layout, every=max(1, len(fr["frame"]) // 100))
        truth["depth"] = d
        c.add("truth: depth ground AbsRel %", d["ground_median_abs_rel_pct"] <= cfg.max_depth_ground_abs_rel_pct,
              d["ground_median_abs_rel_pct"], cfg.max_depth_ground_abs_rel_pct, enforce=t)
        c.add("truth: structure marked nearer %", d["structure_marked_nearer_pct"] >= cfg.min_depth_structure_nearer_pct,
              d["structure_marked_nearer_pct"], cfg.min_depth_structure_nearer_pct, enforce=t)
        c.add("truth: ground marked structure %", d["ground_marked_structure_pct"] <= cfg.max_depth_ground_as_structure_pct,
              d["ground_marked_structure_pct"], cfg.max_depth_ground_as_structure_pct, enforce=t)
        k = quality.tracks(layout)
        truth["tracks"] = k
        linked = not (m.source.tracks or m.source.target)  # imported tracks were not stitched here
        if linked and k["idf1"] < cfg.min_idf1:
            from .tracks import Config as TracksConfig

            tc = mf.build_config(TracksConfig, dict(m.stages.get("tracks", {})), f"{m.path}: [stages.tracks]")
            k["why"]["splits"] = quality.identity_splits(layout, m, tc)
        for key, lim, ge in (("idf1", cfg.min_idf1, True), ("moving_precision", cfg.min_moving_precision, True),
                             ("moving_recall", cfg.min_moving_recall, True), ("occlusion_f1", cfg.min_occlusion_f1, True)):
            if k[key] is None:  # undefined: nothing occluded in the truth
                c.add(f"truth: {key}", True, None, lim, f"no occluded row in the truth; {k['occlusion_false_flags']} "
                      "rows flagged", enforce=t)
                continue
            why = ""
            if key == "idf1" and "splits" in k["why"]:  # IDF1 missed: where it was lost
                why = f"{quality.splits_text(k['why']['splits'])}; {quality.merges_text(k['why']['merges'])}"
            c.add(f"truth: {key}", k[key] >= lim, k[key], lim, why, enforce=t)
    pics = {}
    if di is not None and tr is not None and not c.failed():
        from . import pictures

        pics["depth"] = str(pictures.depth_preview(layout, m, layout.viz / "depth_preview.jpg").relative_to(layout.dir))
        pics["tracks"] = str(pictures.tracks_preview(layout, m, layout.viz / "tracks_preview.jpg").relative_to(layout.dir))
    report = {"sequence": m.name, "passed": not c.failed(), "pictures": pics, "checks": c.items, "truth": truth,
              "paper_counts": {"seq0": [63, 45], "seq1": [27, 25]}}
    atomic_write_text(layout.quality, json.dumps(report, indent=2, default=float))
    summary = layout.dir / "quality.txt"
    lines = [f"{m.name}: {'PASSED' if report['passed'] else 'FAILED'} ({len(c.items)} checks)"]
    for it in c.items:
        if it["check"].startswith("schema:") and it["ok"]:
            continue
        mark = "ok  " if it["ok"] else ("FAIL" if it["enforced"] else "warn")
        v = it["value"]
        v = f"{v:.4g}" if isinstance(v, float) else v
        lines.append(f"  {mark} {it['check']}: {v}" + (f" (limit {it['limit']})" if it["limit"] is not None else ""))
    atomic_write_text(summary, "\n".join(lines) + "\n")
    info("\n".join(lines))
    if c.failed():
        f = c.failed()
        raise StageError(f"{m.name}: {len(f)} check(s) failed: " + "; ".join(
            f"{x['check']} = {x['value']} (limit {x['limit']})" for x in f[:4]) + f" — see {layout.quality}")
    return layout.quality
