"""A sweep of randomized generated variants: build each, check each against its truth, report every figure.

``aatrack sweep N`` writes one manifest per variant (``[synth] variant = "random"`` with its own seed, and only
what a user of a real camera knows: the nominal field of view and the frame size), builds them side by side
(a failing variant does not stop the others), and writes ``sweep/report.{md,json,png}``: every truth check's
figure per variant, the median and the worst, and both halves of the seeds apart: thresholds are chosen on the
``tune`` half (even seeds) and reported on the ``held-out`` half (odd seeds) too.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from aatrack_core import manifest as mf
from aatrack_core.errors import ConfigError
from aatrack_core.fsutil import atomic_write_text

RESERVED_SEEDS = {int(mf.load(n).synth.get("seed", -1)) for n in ("seq0", "seq1", "tiny")}

# (check name in quality.json, short name, True if the bar is a lower bound)
BARS = (
    ("truth: registered fraction", "registered", True),
    ("truth: camera error after Sim(3), % of path", "cam err % path", False),
    ("truth: metric camera error, % of altitude", "metric cam err % alt", False),
    ("truth: scale error %", "scale err %", False),
    ("truth: ground normal error deg", "normal deg", False),
    ("truth: depth ground AbsRel %", "ground AbsRel %", False),
    ("truth: structure marked nearer %", "structure marked %", True),
    ("truth: ground marked structure %", "ground as structure %", False),
    ("truth: idf1", "IDF1", True),
    ("truth: moving_precision", "moving P", True),
    ("truth: moving_recall", "moving R", True),
    ("truth: occlusion_f1", "occlusion F1", True),
)


SIGNED = {"scale err %"}
"""Figures with a sign: their worst is the largest magnitude."""


def seeds(n: int, first: int) -> list[int]:
    out, s = [], first
    while len(out) < n:
        if s not in RESERVED_SEEDS:
            out.append(s)
        s += 1
    return out


def half(seed: int) -> str:
    return "tune" if seed % 2 == 0 else "held-out"


def write_manifests(folder: Path, seed_list: list[int], frames: int, width: int, height: int,
                    relief_m: float = 0.0) -> list[Path]:
    """One manifest per variant. The nominal field of view is what the variant's lens is sold as; the rendered
    camera differs from it (``focal_error``), and nothing else of the draw reaches the builder. ``relief_m``: the
    variants' ground rises and falls by this much (``synth.Config.relief_m``; 0, flat, writes no key)."""
    from .synth import draw

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for s in seed_list:
        d = draw(s)
        text = (f'name = "sweep_{s}"\n'
                f'description = "Random variant {s}: {d["scene"]}, {d["flight"]} flight at {d["altitude_min_m"]:.0f}-'
                f'{d["altitude_max_m"]:.0f} m (sweep, {half(s)} half)"\n\n'
                f'[source]\nkind = "synth"\n\n'
                f'[synth]\nvariant = "random"\nseed = {s}\nframes = {frames}\nwidth = {width}\nheight = {height}\n'
                + (f'relief_m = {relief_m:g}\n' if relief_m else '') + '\n'
                f'[stages.sfm]\nhfov_deg = {d["hfov_deg"]:.2f}   # the nominal field of view, as a user knows it\n\n'
                f'[stages.check]\nenforce_truth = false   # the sweep reports every figure; it does not stop at one\n')
        p = folder / f"sweep_{s}.toml"
        atomic_write_text(p, text)
        paths.append(p)
    return paths


def _value(q: dict, name: str):
    for c in q.get("checks", []):
        if c["check"] == name:
            return c["value"], c["limit"], c["ok"]
    return None, None, None


def collect(root: Path, seed_list: list[int]) -> dict:
    from .synth import draw

    rows, limits = [], {}
    for s in seed_list:
        name = f"sweep_{s}"
        qp = root / name / "quality.json"
        d = draw(s)
        row = {"seed": s, "name": name, "half": half(s), "scene": d["scene"], "flight": d["flight"],
               "altitude_m": round(0.5 * (d["altitude_min_m"] + d["altitude_max_m"]), 1),
               "pitch_deg": round(d["pitch_deg"], 1), "hfov_deg": round(d["hfov_deg"], 1),
               "focal_error_pct": round(100 * d["focal_error"], 2), "built": qp.exists(), "figures": {}, "misses": []}
        sfm, cam = root / name / "sfm" / "report.json", root / name / "truth" / "camera.json"
        if sfm.exists() and cam.exists():
            sr = json.loads(sfm.read_text())
            row["focal_est_error_pct"] = round(100 * (sr["camera"]["params"][0] / json.loads(cam.read_text())["fx"] - 1), 2)
            if sr.get("focal_sigma_pct") is not None:
                row["focal_sigma_pct"] = round(sr["focal_sigma_pct"], 3)
        gp = root / name / "ground_plane.json"
        if gp.exists():
            row["ground_relief_m"] = json.loads(gp.read_text()).get("ground_relief_m")
        if qp.exists():
            q = json.loads(qp.read_text())
            row["failed_checks"] = [f"{c['check']} = {_fmt(c['value'])} (limit {c['limit']})" for c in q["checks"]
                                    if not c["ok"] and c["enforced"]]
            for check, short, _ in BARS:
                v, lim, ok = _value(q, check)
                row["figures"][short] = v
                if lim is not None:
                    limits[short] = lim
                if ok is False:
                    row["misses"].append(short)
                if v is None and ok is not True:
                    row["misses"].append(f"{short} (not measured)")
            row["why"] = why_tracks(q.get("truth", {}).get("tracks", {}), row["misses"])
        else:
            log = root / "sweep" / "logs" / f"{name}.log"
            errs = [x for x in log.read_text().splitlines() if "Error:" in x] if log.exists() else []
            row["error"] = errs[-1].strip() if errs else f"build failed (see {log})"
        rows.append(row)
    summary = {}
    for check, short, lower in BARS:
        for part in ("all", "tune", "held-out"):
            vals = [r["figures"].get(short) for r in rows if r["built"] and (part == "all" or r["half"] == part)]
            vals = [float(v) for v in vals if v is not None]
            if not vals:
                continue
            key = abs if short in SIGNED else (lambda x: x)
            worst = min(vals, key=key) if lower else max(vals, key=key)
            summary.setdefault(short, {})[part] = {"median": float(np.median(vals)), "worst": worst, "n": len(vals)}
    return {"variants": rows, "summary": summary, "limits": limits,
            "lower_bound": {short: lower for _, short, lower in BARS}}


def why_tracks(k: dict, misses: list[str]) -> dict[str, str]:
    """One line per missed tracks bar saying where the figure was lost (``quality.tracks``'s breakdown)."""
    w = k.get("why")
    if not w:
        return {}
    out = {}
    if "moving R" in misses and w["missed_moving"]:
        out["moving R"] = "; ".join(f"object {x['oid']} ({x['detections']} detections, moved {x['moved_m']:g} m): "
                                    f"{x['reason']}" for x in w["missed_moving"])
    if "IDF1" in misses:
        out["IDF1"] = (f"of {w['moving_boxes']} moving objects' boxes, {w['moving_boxes_in_no_track']} are in no kept "
                       f"track and {w['moving_boxes_in_other_identity']} in a track of another identity")
        from .quality import merges_text, splits_text

        if "splits" in w:
            out["IDF1"] += "; " + splits_text(w["splits"])
        if "merges" in w:
            out["IDF1"] += "; " + merges_text(w["merges"])
    if "occlusion F1" in misses:
        ev = ", ".join(f"{e or 'none'} {n}" for e, n in sorted(w.get("occlusion_false_flags_by_evidence", {}).items()))
        fn = round(k["occlusion_true_rows"] * (1 - k["occlusion_recall"]))
        out["occlusion F1"] = (f"{k['occlusion_false_flags']} rows flagged that are not occluded ({ev or 'none'}), "
                               f"{fn} of {k['occlusion_true_rows']} occluded rows not flagged")
    return out


def _relief(r) -> str:
    return "—" if not r else f"{r[0]:+.2f} / {r[1]:+.2f}"


def _pm(sigma) -> str:
    return "" if sigma is None else f" ± {sigma:.2g}"


def _fmt(v) -> str:
    if v is None:
        return "—"
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def write_report(rep: dict, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "report.json", json.dumps(rep, indent=2, default=float))
    shorts = [s for _, s, _ in BARS]
    lines = ["# Sweep of randomized variants", "",
             "Every truth check of `aatrack check` per variant (bar in the header, ≥ or ≤), the median and the worst; "
             "hfov is the nominal field of view the builder is given, err the rendered camera's focal error, focal est. "
             "err the error of the SfM's focal length against the rendered one (± the standard deviation the bundle "
             "adjustment's covariance gives it: how well the images hold it), relief the local ground's heights "
             "above its plane (5th and 95th percentile); "
             "thresholds are chosen on the tune half (even seeds) and reported on the held-out half (odd seeds) too.", ""]
    head = "| variant | half | scene | flight | alt m | pitch | hfov (err %) | focal est. err % | relief m | " + " | ".join(
        f"{s} ({'≥' if rep['lower_bound'][s] else '≤'} {_fmt(rep['limits'].get(s))})" for s in shorts) + " |"
    lines += [head, "|" + "---|" * (9 + len(shorts))]
    for r in rep["variants"]:
        cells = []
        for s in shorts:
            v = r["figures"].get(s)
            miss = s in r["misses"]
            cells.append(("**" + _fmt(v) + "**") if miss else _fmt(v))
        lines.append(f"| {r['name']} | {r['half']} | {r['scene']} | {r['flight']} | {r['altitude_m']} | {r['pitch_deg']} | "
                     f"{r['hfov_deg']} ({r['focal_error_pct']:+}) | {_fmt(r.get('focal_est_error_pct'))}{_pm(r.get('focal_sigma_pct'))} | "
                     f"{_relief(r.get('ground_relief_m'))} | " + (" | ".join(cells) if r["built"] else
                                                                        f"build failed: {r.get('error', '')}") + " |")
    for part in ("all", "tune", "held-out"):
        for stat in ("median", "worst"):
            lines.append(f"| {stat} ({part}) | | | | | | | | | " + " | ".join(
                _fmt(rep["summary"].get(s, {}).get(part, {}).get(stat)) for s in shorts) + " |")
    lines += ["", "Bold: the figure misses its bar. —: not defined (occlusion F1 with nothing occluded in the truth: "
              "its false flags are in report.json).", ""]
    missed = [(r["name"], r["misses"]) for r in rep["variants"] if r["built"] and r["misses"]]
    failed = [r["name"] for r in rep["variants"] if not r["built"]]
    lines.append(f"{sum(1 for r in rep['variants'] if r['built'] and not r['misses'])} of {len(rep['variants'])} "
                 "variants hold every bar." + (f" Failed to build: {', '.join(failed)}." if failed else ""))
    why = {r["name"]: r.get("why", {}) for r in rep["variants"]}
    for name, m in missed:
        lines.append(f"- {name} misses: {', '.join(m)}")
        lines += [f"  - {bar}: {text}" for bar, text in why.get(name, {}).items()]
    for r in rep["variants"]:
        if r.get("failed_checks"):
            lines.append(f"- {r['name']} fails the build's own check(s): {'; '.join(r['failed_checks'])}")
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
    _plot(rep, out / "report.png")
    return [out / "report.md", out / "report.json", out / "report.png"]


def _plot(rep: dict, path: Path) -> None:
    """One column per bar: each variant's figure relative to its bar (1 = on the bar, above 1 = misses it);
    circles for the tune half, squares for the held-out half, red where it misses."""
    import cv2

    shorts = [s for _, s, _ in BARS]
    cw, H, top, bottom = 110, 420, 30, 110
    img = np.full((H, 60 + cw * len(shorts), 3), 255, np.uint8)

    def y_of(r):  # 0 .. 2 (capped) to pixels
        return int(top + (H - top - bottom) * (1 - min(r, 2.0) / 2.0))

    cv2.line(img, (50, y_of(1.0)), (img.shape[1] - 10, y_of(1.0)), (0, 0, 200), 1)
    cv2.putText(img, "bar", (10, y_of(1.0) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 200), 1)
    cv2.putText(img, "figure relative to its bar (above the line: misses; capped at 2)", (60, 18),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    for k, s in enumerate(shorts):
        x0 = 60 + cw * k
        lim = rep["limits"].get(s)
        lower = rep["lower_bound"][s]
        for j, r in enumerate(rep["variants"]):
            v = r["figures"].get(s)
            if v is None or lim in (None, 0):
                continue
            v = abs(float(v)) if s in SIGNED else float(v)
            rel = (lim / max(v, 1e-9)) if lower else v / lim
            rel = min(rel, 2.0) if lower else rel
            x = x0 + 15 + (j * 80) // max(len(rep["variants"]), 1)
            col = (0, 0, 220) if s in r["misses"] else (60, 140, 60)
            if r["half"] == "tune":
                cv2.circle(img, (x, y_of(rel)), 4, col, -1)
            else:
                cv2.rectangle(img, (x - 4, y_of(rel) - 4), (x + 4, y_of(rel) + 4), col, -1)
        for i, word in enumerate(s.split(" ")):
            cv2.putText(img, word, (x0 + 5, H - bottom + 20 + 14 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1)
    cv2.imwrite(str(path), img)


def run(n: int, first_seed: int, frames: int, width: int, height: int, jobs: int, root: Path,
        ray: str | None = None, relief_m: float = 0.0) -> list[Path]:
    """Build, check and report ``n`` random variants under ``root`` (every variant in ``root/sweep_<seed>``; with
    ``ray``, every stage a task on that Ray cluster)."""
    from .cli import build_many

    if n < 1:
        raise ConfigError("sweep: the number of variants must be at least 1")
    seed_list = seeds(n, first_seed)
    paths = write_manifests(root / "sweep" / "manifests", seed_list, frames, width, height, relief_m)
    ms = [mf.load(str(p)) for p in paths]
    build_many(ms, None, None, jobs, root, keep_going=True, log_dir=None if ray is not None else root / "sweep" / "logs",
               ray=ray)
    return write_report(collect(root, seed_list), root / "sweep")
