"""Run tracker variants over the objects of built sequences and write the results table (paper Table 1 shape)."""

from __future__ import annotations

import csv
import json
import multiprocessing as mp
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from aatrack_core import manifest as mf
from aatrack_core.errors import ConfigError
from aatrack_core.fsutil import atomic_write_text
from aatrack_core.ui import progress

from .appearance import APPEARANCE
from .evaluate import clip_box, curves, f_max, start_index, vot_lt
from .filters import VARIANTS, PF3DParams
from .sequence import Sequence
from .sot import SotSequence, layout_of

PAPER = {  # f_final (std), sequence 0 / sequence 1 (ATOM, DiMP)
    "original": {"ATOM": ((0.625, 0.233), (0.577, 0.232)), "DiMP": ((0.593, 0.239), (0.579, 0.239))},
    "2d": {"ATOM": ((0.641, 0.223), (0.605, 0.242)), "DiMP": ((0.663, 0.201), (0.625, 0.235))},
    "3d": {"ATOM": ((0.684, 0.193), (0.691, 0.179)), "DiMP": ((0.715, 0.161), (0.701, 0.143))},
}


@dataclass(frozen=True)
class RunConfig:
    runs: int = 5
    """Runs per tracker and object (the particle filters are random)."""
    variants: tuple[str, ...] = ("original", "2d", "3d")
    appearance: tuple[str, ...] = ("dcf",)
    min_frames: int = 10
    """Objects annotated in fewer frames are skipped."""
    seed: int = 0
    workers: int = 0
    """Processes; 0 = one per core."""
    ground_truth: str = "auto"
    """What the trackers are scored against: ``truth`` (the generator's), ``tracks`` (the built tracks) or
    ``auto`` (the truth where the sequence has one); see ``Sequence``."""
    params: tuple[tuple[str, object], ...] = ()
    """Overrides of the 3d filter's parameters (``PF3DParams`` field, value), e.g. to switch one rule off."""


_SEQ: dict = {}


def _sequence(name: str, root: str, ground_truth: str = "auto"):
    """A built sequence by manifest name or path, or a public single-object sequence's folder (``sot``)."""
    key = (name, root, ground_truth)
    if key not in _SEQ:
        if layout_of(Path(name)) is not None:
            _SEQ[key] = SotSequence(name)
        else:
            _SEQ[key] = Sequence(mf.load(name), Path(root), ground_truth)
    return _SEQ[key]


def filter_params(overrides) -> PF3DParams:
    """The 3d filter's parameters with ``overrides`` ((field, value) pairs or a dict) applied, checked by name and
    type."""
    return mf.build_config(PF3DParams, dict(overrides), "3d filter parameters")


def track_object(seq: Sequence, tid: int, variant: str, appearance: str, seed: int, keep_debug: bool = False,
                 params=(), model_params=()) -> dict:
    """One run of a variant on one object. ``params``: overrides of the 3d filter's parameters; ``model_params``:
    of the appearance model's ((field, value) pairs)."""
    obj = seq.object(tid)
    cls, app_params = APPEARANCE[appearance]
    if model_params:
        app_params = mf.build_config(type(app_params), {**asdict(app_params), **dict(model_params)},
                                     f"{appearance} parameters")
    rng = np.random.default_rng(seed)
    if variant == "3d":
        tr = VARIANTS[variant](cls(app_params), seq, rng, filter_params(params))
    else:
        tr = VARIANTS[variant](cls(app_params), seq, rng)
    k0 = start_index(obj, seq.size)
    fr, boxes, occluded = obj["frames"][k0:], obj["boxes"][k0:], obj["occluded"][k0:]
    if variant == "3d":
        tr.init(int(fr[0]), boxes[0], obj["class_id"])
    else:
        tr.init(int(fr[0]), boxes[0])
    pred, conf, dbg = [], [], []
    for f in fr[1:]:
        b, c, d = tr.step(int(f))
        pred.append(clip_box(b, seq.size))  # what can be seen of the box, as the ground truth's boxes
        conf.append(c)
        if keep_debug:
            dbg.append(d)
    gt = boxes[1:]
    present = ~occluded[1:]
    out = {"frames": fr[1:], "gt": gt, "present": present, "pred": np.array(pred).reshape(-1, 4),
           "conf": np.array(conf, float)}
    if keep_debug:
        out["debug"] = dbg
    return out


def _job(args):
    name, root, gt, tid, variant, appearance, seed, params = args
    seq = _sequence(name, root, gt)
    r = track_object(seq, tid, variant, appearance, seed, params=params)
    return (name, tid, variant, appearance, seed, f_max(r["gt"], r["present"], r["pred"], r["conf"]),
            r["gt"], r["present"], r["pred"], r["conf"], tuple(seq.size))


def _vot_sequences(rows: list) -> list[dict]:
    """Result rows as VOT sequences: one per (sequence, object), its runs beside each other, G_t empty where the
    object is occluded."""
    seqs: dict = {}
    for r in rows:
        o = seqs.setdefault((r[0], r[1]), {"gt": np.where(r[7][:, None], r[6], np.nan), "size": r[10], "runs": []})
        o["runs"].append((r[8], r[9]))
    return list(seqs.values())


def _summary(rows: list, runs: int) -> dict:
    """f_final (mean, std over objects and runs), VOT long-term F and the mean F(τ) of result rows."""
    fm = [r[5] for r in rows]
    objs = [(r[6], r[7], r[8], r[9]) for r in rows]
    vot = vot_lt(_vot_sequences(rows)) if objs else {}
    grid = np.linspace(0, 1.2, 61)
    fcurve = np.mean([curves(*o, grid)[2] for o in objs], axis=0).tolist() if objs else []
    return {"f_final": float(np.mean(fm)) if fm else float("nan"), "std": float(np.std(fm)) if fm else float("nan"),
            "objects": len({(r[0], r[1]) for r in rows}), "runs": runs, "vot_lt_F": vot.get("F", float("nan")),
            "F_tau": {"tau": grid.tolist(), "F": fcurve}}


POOLED = "pooled"


def run_all(names: list[str], root: Path, cfg: RunConfig = RunConfig(), out_dir: Path | None = None,
            ray: str | None = None) -> dict:
    """Every variant and appearance model on every object of the sequences ``names`` (manifest names or paths).
    The table names each sequence by its manifest's name; with more than one sequence a ``pooled`` entry holds
    every object of them all. With ``ray`` (a cluster address, or '' / 'local'), each job is a Ray task."""
    filter_params(cfg.params)  # a bad override fails here, not in a worker
    jobs = []
    copies: dict[tuple, list[int]] = {}  # a deterministic variant's job -> the seeds of its other runs
    label, scored = {}, {}
    for name in names:
        seq = _sequence(name, str(root), cfg.ground_truth)
        if isinstance(seq, SotSequence) and "3d" in cfg.variants:
            raise ConfigError(f"{name}: a single-object sequence has no 3D context: run --variant original or 2d")
        label[name] = seq.manifest.name
        scored[seq.manifest.name] = seq.ground_truth
        for tid in seq.objects():
            o = seq.object(tid)
            if len(o["frames"]) < cfg.min_frames:
                continue
            for v in cfg.variants:
                for a in cfg.appearance:
                    seeds = [cfg.seed + 1000 * r + tid for r in range(cfg.runs)]
                    if VARIANTS[v].deterministic:  # its runs are one run's copies: tracked once
                        copies[(name, tid, v, a, seeds[0])] = seeds[1:]
                        seeds = seeds[:1]
                    jobs += [(name, str(root), cfg.ground_truth, tid, v, a, s, cfg.params) for s in seeds]
    if len(set(label.values())) < len(label):
        raise ConfigError(f"two of the sequences share a manifest name: {', '.join(names)}")
    workers = cfg.workers or min(os.cpu_count() or 1, 2)
    results = []
    if ray is not None:
        from aatrack_build.cluster import map_jobs

        # workers run elsewhere: paths absolute (the sequences and the build folder on a file system they share)
        where = {n: str(Path(n).resolve()) if Path(n).exists() else n for n in names}
        label.update({where[n]: label[n] for n in names})
        jobs = [(where[j[0]], str(Path(j[1]).resolve()), *j[2:]) for j in jobs]
        for r in progress(map_jobs(_job, jobs, ray), "tracking", total=len(jobs)):
            results.append(r)
    elif workers > 1:
        with mp.get_context("fork").Pool(workers) as pool:
            for r in progress(pool.imap_unordered(_job, jobs, chunksize=2), "tracking", total=len(jobs)):
                results.append(r)
    else:
        for j in progress(jobs, "tracking"):
            results.append(_job(j))
    results += [r[:4] + (s,) + r[5:] for r in results for s in copies.get(tuple(r[:5]), ())]
    results = [(label[r[0]],) + tuple(r[1:]) for r in results]
    seqs = [label[n] for n in names]
    groups = {n: [r for r in results if r[0] == n] for n in seqs}
    if len(seqs) > 1:
        groups[POOLED] = results
    summary = {g: {v: {a: _summary([r for r in rows if r[2] == v and r[3] == a], cfg.runs) for a in cfg.appearance}
                   for v in cfg.variants} for g, rows in groups.items()}
    table = {"config": asdict(cfg), "sequences": seqs, "scored_against": scored, "results": summary,
             "per_object": [{"sequence": r[0], "object": int(r[1]), "variant": r[2], "appearance": r[3],
                             "seed": int(r[4]), "f_max": r[5]} for r in results]}
    if out_dir is not None:
        write_tables(table, out_dir)
    return table


def write_tables(table: dict, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "results.json", json.dumps(table, indent=1))
    names = table["sequences"]
    res = table["results"]
    apps = table["config"]["appearance"]
    variants = table["config"]["variants"]
    groups = names + ([POOLED] if POOLED in res else [])
    # one row per sequence (and the pooled objects), one column per appearance model and variant
    lines = ["| sequence | objects | " + " | ".join(f"{a} {v}" for a in apps for v in variants) + " |",
             "|---|---|" + "---|" * (len(apps) * len(variants))]
    for n in groups:
        cells = [f"{res[n][v][a]['f_final']:.3f} ({res[n][v][a]['std']:.3f})" for a in apps for v in variants]
        name = f"**{n}**" if n == POOLED else n
        lines.append(f"| {name} | {res[n][variants[0]][apps[0]]['objects']} | " + " | ".join(cells) + " |")
    against = sorted(set(table.get("scored_against", {}).values()))
    lines += ["", "f_final (std over objects and runs), paper protocol (SPEC §6); scored against "
              + (" and ".join({"tracks": "the built tracks", "truth": "the generator's truth"}.get(g, f"the {g}")
                              for g in against) or "the tracks")
              + "."]
    if "3d" in variants and "original" in variants:
        for a in apps:
            d = [res[n]["3d"][a]["f_final"] - res[n]["original"][a]["f_final"] for n in names]
            lines.append(f"- {a}: 3d above original on {sum(x > 0 for x in d)} of {len(names)} sequences"
                         + (f" (3d − original: median {np.median(d):+.3f}, worst {min(d):+.3f})" if d else "")
                         + (f", pooled {res[POOLED]['3d'][a]['f_final'] - res[POOLED]['original'][a]['f_final']:+.3f}"
                            if POOLED in res else ""))
    lines += ["", "Paper's Table 1 (ATOM / DiMP, seq 0 / seq 1):", ""]
    for v, d in PAPER.items():
        lines.append(f"- {v}: ATOM {d['ATOM'][0][0]} / {d['ATOM'][1][0]}, DiMP {d['DiMP'][0][0]} / {d['DiMP'][1][0]}")
    atomic_write_text(out / "results.md", "\n".join(lines) + "\n")
    with open(out / "results.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["sequence", "variant", "appearance", "f_final", "std", "objects", "runs", "vot_lt_F"])
        for n in groups:
            for v in variants:
                for a in apps:
                    r = res[n][v][a]
                    w.writerow([n, v, a, f"{r['f_final']:.4f}", f"{r['std']:.4f}", r["objects"], r["runs"], f"{r['vot_lt_F']:.4f}"])
    _plot(table, out / "f_final.png")
    _plot_curves(table, out / "f_curves.png")


def _plot_curves(table: dict, path: Path) -> None:
    """Mean F(τ) over objects and runs, one panel per sequence and appearance model, one curve per variant."""
    import cv2

    res, names, apps = table["results"], table["sequences"], table["config"]["appearance"]
    if len(names) > 3 and POOLED in res:  # many sequences: the pooled curves only
        names = [POOLED]
    cols = {"original": (90, 90, 200), "2d": (80, 170, 80), "3d": (200, 120, 40)}
    pw, ph = 360, 260
    panels = []
    for n in names:
        for a in apps:
            img = np.full((ph, pw, 3), 255, np.uint8)
            cv2.rectangle(img, (40, 20), (pw - 10, ph - 30), (0, 0, 0), 1)
            for k, v in enumerate(table["config"]["variants"]):
                c = res[n][v][a]["F_tau"]
                if not c["F"]:
                    continue
                t, F = np.array(c["tau"]), np.array(c["F"])
                x = 40 + (t / t.max()) * (pw - 50)
                y = (ph - 30) - F * (ph - 50)
                cv2.polylines(img, [np.column_stack([x, y]).astype(np.int32)], False, cols.get(v, (0, 0, 0)), 2, cv2.LINE_AA)
                cv2.putText(img, v, (pw - 90, 40 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, cols.get(v, (0, 0, 0)), 1)
            cv2.putText(img, f"{n} {a}: F(tau)", (45, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
            cv2.putText(img, "tau 0 .. 1.2", (45, ph - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
            panels.append(img)
    if panels:
        cv2.imwrite(str(path), np.hstack(panels))


def _plot(table: dict, path: Path) -> None:
    """Bar chart of f_final per variant and sequence (cv2; no plotting library needed)."""
    import cv2

    res, names, apps = table["results"], table["sequences"], table["config"]["appearance"]
    names = names + ([POOLED] if POOLED in res else [])
    variants = table["config"]["variants"]
    W, H = 200 + 180 * len(names) * len(apps), 420
    img = np.full((H, W, 3), 255, np.uint8)
    cols = {"original": (90, 90, 200), "2d": (80, 170, 80), "3d": (200, 120, 40)}
    x = 80
    for n in names:
        for a in apps:
            for k, v in enumerate(variants):
                f = res[n][v][a]["f_final"]
                if np.isfinite(f):
                    h = int(f * 300)
                    cv2.rectangle(img, (x + 45 * k, 360 - h), (x + 45 * k + 38, 360), cols.get(v, (0, 0, 0)), -1)
                    cv2.putText(img, f"{f:.2f}", (x + 45 * k, 352 - h), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
            cv2.putText(img, f"{n} {a}", (x, 390), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
            x += 180
    for k, v in enumerate(variants):
        cv2.putText(img, v, (W - 110, 40 + 22 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.55, cols.get(v, (0, 0, 0)), 2)
    cv2.putText(img, "f_final per variant (paper protocol)", (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1)
    cv2.imwrite(str(path), img)


__all__ = ["RunConfig", "run_all", "track_object", "curves"]
