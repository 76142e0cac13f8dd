"""``make bench``: measure speed and size figures and write them to bench/out/results.{json,md}.

Each benchmark is a function returning a dict of figures; medians over repeats,
ratios measured side by side in the same run. Run one with
``python -m bench.run NAME``.
"""

from __future__ import annotations

import json
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

OUT = Path(__file__).resolve().parent / "out"
BENCH_SEQ = __import__("os").environ.get("BENCH_SEQ", "seq0")  # a built generated sequence
BENCHES = {}


def bench(fn):
    BENCHES[fn.__name__] = fn
    return fn


def median_time(fn, repeats: int = 5) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


@bench
def ingest_auair_sample() -> dict:
    """Ingest of the real 80-record AU-AIR sample (parse, validate, check every JPEG, write Parquet)."""
    from aatrack_build import ingest
    from aatrack_core import manifest as mf
    from aatrack_core.layout import Layout

    m = mf.load("auair_sample")
    with tempfile.TemporaryDirectory() as d:
        lay = Layout(Path(d), m.name)
        lay.dir.mkdir(parents=True)
        t = median_time(lambda: ingest.run(ingest.Config(), lay, m))
    return {"records": 80, "median_s": round(t, 4), "records_per_s": round(80 / t, 1)}


RENDER_BASELINE = "d73ed94"
"""The commit whose renderer ``synth_render`` times beside today's: the one before the renderer's rework."""


def _baseline_renderer():
    """The Renderer class of ``RENDER_BASELINE`` (its render.py from git, in this package's context), or None
    outside a git checkout that has that commit."""
    import subprocess
    import types

    root = Path(__file__).resolve().parent.parent
    try:
        src = subprocess.run(["git", "-C", str(root), "show", f"{RENDER_BASELINE}:aatrack_build/synth/render.py"],
                             capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    mod = types.ModuleType("aatrack_build.synth._render_baseline")
    mod.__package__ = "aatrack_build.synth"
    exec(compile(src, f"{RENDER_BASELINE}:render.py", "exec"), mod.__dict__)

    class Baseline(mod.Renderer):
        """The baseline on flat ground: today's vehicles carry the ground's height under them as a seventh
        element, which it predates (0 on flat ground)."""

        def vehicles_scene(self, cars):
            assert all(len(c) < 7 or c[6] == 0 for c in cars), "the baseline renderer knows flat ground only"
            return super().vehicles_scene([c[:6] for c in cars])

    return Baseline


def _render_worker(kind: str, width: int, height: int, frames: int, conn) -> None:
    """One renderer (``kind``: today's or the baseline) in its own process: renders the frames it is sent and
    answers each with its seconds and the digests of the frame's files."""
    import dataclasses
    import hashlib

    from aatrack_build import synth
    from aatrack_build.synth import render

    R = render.Renderer if kind == "today" else _baseline_renderer()
    cfg = dataclasses.replace(synth.Config(), frames=frames, width=width, height=height)
    world = synth.World(cfg)
    r = R(world.K, width, height, world.texture(), cfg.scene_extent_m, cfg.texture_res_m, world.trees,
          world.buildings, 4 * cfg.scene_extent_m, world.detail)
    with tempfile.TemporaryDirectory() as d:
        conn.send("ready")
        while (i := conn.recv()) is not None:
            t0 = time.perf_counter()
            synth.render_frame(world, r, i, Path(d))
            dt = time.perf_counter() - t0
            conn.send((dt, [hashlib.sha1((Path(d) / f"{i:06d}.{e}").read_bytes()).hexdigest()
                            for e in ("jpg", "json", "npz")]))


@bench
def synth_render() -> dict:
    """Rendering one generated frame (ray casting, shading, masks, truth rows, JPEG) at the default size and at
    1920x1080: today's renderer and the one of ``RENDER_BASELINE``, each in its own process (today's sets the
    process's allocator, see ``render.keep_freed_memory``), on the same frames in blocks of four, one renderer's
    block after the other's; a block's first frame is left out of the median (the process wakes from waiting),
    so the figure is the per-frame time of a sequence being rendered. Every written file is compared byte for
    byte."""
    import multiprocessing as mp

    kinds = ["today"] + (["baseline"] if _baseline_renderer() else [])
    out = {"baseline_commit": RENDER_BASELINE if len(kinds) > 1 else None}
    ctx = mp.get_context("spawn")
    block = 4
    for (w, h), frames in (((960, 540), 24), ((1920, 1080), 16)):
        procs = {}
        for k in kinds:
            mine, theirs = ctx.Pipe()
            p = ctx.Process(target=_render_worker, args=(k, w, h, frames, theirs), daemon=True)
            p.start()
            procs[k] = (p, mine)
        ts = {k: [] for k in kinds}
        digests = {k: {} for k in kinds}
        try:
            for _, conn in procs.values():
                conn.recv()
            for first in range(0, frames, block):
                for k, (_, conn) in procs.items():
                    for i in range(first, first + block):
                        conn.send(i)
                        dt, digests[k][i] = conn.recv()
                        if i > first:
                            ts[k].append(dt)
        finally:
            for p, conn in procs.values():
                conn.send(None)
                p.join(60)
        med = {k: statistics.median(v) for k, v in ts.items()}
        out[f"{w}x{h}_s_per_frame"] = round(med["today"], 3)
        out[f"{w}x{h}_frames_per_s"] = round(1 / med["today"], 2)
        if len(kinds) > 1:
            out[f"{w}x{h}_baseline_s_per_frame"] = round(med["baseline"], 3)
            out[f"{w}x{h}_speedup"] = round(med["baseline"] / med["today"], 2)
            out[f"{w}x{h}_byte_identical"] = digests["today"] == digests["baseline"]
    out["note"] = ("Open3D's ray caster on every core, the sensor noise on a second thread, NumPy's BLAS on one; "
                   "`synth` renders with one process per core (2 here) for long sequences")
    return out


def _stage_masks(layout, names, width: int, height: int, folder: Path) -> Path | None:
    """The vehicle masks the sfm stage extracts with (its detection boxes, dilated), for these frames; None when the
    stage masks nothing."""
    from aatrack_build import sfm

    if not sfm.Config().mask_vehicles:
        return None
    sfm.write_masks(layout, names, width, height, folder)
    return folder


def _phase_done(who: str, phase: str, seconds: float, frames: int) -> None:
    """A line on stderr as each SfM phase ends: the exhaustive comparison runs for an hour on 300 frames."""
    print(f"  {who}: {phase} {seconds:.1f} s ({seconds / frames:.3f} s per frame)", file=sys.stderr, flush=True)


def _sfm_once(names, image_dir, work: Path, cfg, params, truth_centres, masks: Path | None = None,
              size: tuple[int, int] = (0, 0), phases: Path | None = None) -> dict:
    """Extraction, matching and mapping of these frames from nothing: with ``cfg`` (the sfm stage's configuration)
    and ``params`` (its camera prior) as the stage runs them, or with COLMAP's defaults when ``cfg`` is None.
    ``size`` is the frames' (width, height); ``phases``, where given, gets the seconds of each phase as it ends
    (JSON), for a run stopped before the end."""
    import numpy as np

    from aatrack_build import colmap, sfm

    ours = cfg is not None
    who = "ours" if ours else "COLMAP defaults"
    db = work / "database.db"
    t = {}
    w, h = size

    def phase_done(phase: str, seconds: float) -> None:
        t[phase] = seconds
        _phase_done(who, phase, seconds, len(names))
        if phases is not None:
            phases.write_text(json.dumps(t))

    with colmap.log_to(work / "log"):
        t0 = time.perf_counter()
        step = sfm.keyframe_step_for(cfg, len(names)) if ours else 1
        if ours:
            sfm.extract_frames(cfg, db, image_dir, names, params, masks, sfm.scaled_frames(cfg, names, step, w, h))
        else:  # COLMAP's defaults: SIMPLE_RADIAL, focal guessed from the image size, first octave -1
            colmap.import_images(db, image_dir, names, "SIMPLE_RADIAL", [1.2 * max(w, h), w / 2, h / 2, 0.0])
            colmap.extract(db, image_dir, names, "SIMPLE_RADIAL", [1.2 * max(w, h), w / 2, h / 2, 0.0], 8192, 2, -1)
        phase_done("extract", time.perf_counter() - t0)
        t0 = time.perf_counter()
        if ours:  # the stage's pairs and threads
            colmap.match_pairs(db, sorted(sfm.match_plan(cfg, names, step)), cfg.match_threads)
        else:
            colmap.match_exhaustive(db, 2)
        phase_done("match", time.perf_counter() - t0)
        t0 = time.perf_counter()
        if ours:  # keyframes mapped, the other frames registered to the model (every frame below 400)
            _, centres = _map_and_register(cfg, db, image_dir, work / "maps", names, step)
        else:
            rec, _ = colmap.largest(colmap.incremental_map(db, image_dir, work / "maps",
                                                           colmap.MapOptions(threads=2, defaults=True)))
            centres = {n: v["centre"] for n, v in (colmap.poses(rec) if rec else {}).items()}
        phase_done("map", time.perf_counter() - t0)
    out = {f"{k}_s_per_frame": round(v / len(names), 4) for k, v in t.items()}
    out["total_s"] = round(sum(t.values()), 2)
    out["registered_fraction"] = round(float(np.mean([n in centres for n in names])), 4)
    if len(centres) >= 3:
        out["camera_error_sim3_pct_of_path"] = round(_sim3_error_pct(names, centres, truth_centres)[1], 4)
    return out


def _map_and_register(cfg, db: Path, image_dir: Path, work: Path, names: list[str], step: int):
    """The stage's mapping on a matched database: the keyframes ``step`` apart mapped, the other frames registered
    to the model by absolute pose and adjusted with it (``sfm.Config.final_ba_iterations``); (the model, camera
    centres by image name)."""
    from aatrack_build import colmap, sfm

    keys = sfm.keyframes(names, step)
    rec, _ = colmap.largest(sfm._map(cfg, db, image_dir, work, keys, len(names), cfg.refine_focal))
    ps = colmap.poses(rec) if rec else {}
    if rec and len(keys) < len(names):
        extra = colmap.register_to_model(db, rec, [n for n in names if n not in ps], cfg.seed)
        if extra and cfg.final_ba_iterations > 0:
            sfm.adjust_registered(cfg, db, rec, extra, cfg.refine_focal)
        ps = {**extra, **colmap.poses(rec)}
    return rec, {k: v["centre"] for k, v in ps.items()}


def _bench_sequences() -> list:
    """(name, Pipeline) of the two sequences the SfM benches compare on, ingested: seq0 (887 frames, 960 x 540) and
    the sweep's first variant generated as long as seq0 (sweep_5000 at 887 frames, 640 x 360, under build/bench/:
    ``aatrack sweep``'s scene, flight and camera draw for seed 5000; its own 200 frames are too few for keyframes).
    BENCH_SFM_SEQS (comma-separated names) keeps some of them."""
    from aatrack_build import sweep
    from aatrack_build.pipeline import Pipeline
    from aatrack_core import manifest as mf

    root = Path(__file__).resolve().parent.parent / "build"
    variant = root / "bench" / "manifests" / "sweep_5000.toml"
    if not variant.exists():
        sweep.write_manifests(variant.parent, [5000], mf.load("seq0").synth["frames"], 640, 360)
    out = [("seq0", Pipeline(mf.load("seq0"), root)), ("sweep_5000", Pipeline(mf.load(str(variant)), root / "bench"))]
    only = __import__("os").environ.get("BENCH_SFM_SEQS")  # e.g. "sweep_5000": one of the two
    out = [(n, p) for n, p in out if not only or n in only.split(",")]
    for _, p in out:
        p.run(until="ingest")
    return out


@bench
def sfm_vs_exhaustive() -> dict:
    """The whole SfM (extraction, matching, mapping) from nothing: ours (the stage's configuration and camera prior,
    its pairs and keyframes) against COLMAP's defaults with exhaustive matching, side by side on the first
    BENCH_SFM_FRAMES frames (default 300) of seq0 and of sweep_5000 at seq0's length (``_bench_sequences``).
    Exhaustive matching is quadratic in the frames (on 300 frames, 44,850 pairs), and COLMAP's mapper then searches
    for an initial pair again and again on a drone's small baselines: on 300 frames of sweep_5000 it had registered
    73 frames after 57 minutes here. So the defaults run in a child process that is stopped once they have taken
    BENCH_EXHAUSTIVE_MAX_RATIO (default 30, the goal) times ours: ``time_ratio`` is then at least that
    (``time_ratio_is_lower_bound``), with the phases they finished. A line is printed as each phase ends.
    ``time_ratio`` is the defaults' seconds over ours, the worse of the two sequences; a sequence where ours
    registers fewer frames than the stage accepts (``sfm.Config.min_registered_fraction``) has none, and says so."""
    import os

    import numpy as np

    from aatrack_build import sfm
    from aatrack_core import schema

    n = int(os.environ.get("BENCH_SFM_FRAMES", "300"))
    max_ratio = float(os.environ.get("BENCH_EXHAUSTIVE_MAX_RATIO", "30"))
    out = {"frames": n, "max_ratio": max_ratio}
    rows = {}
    for seq, p in _bench_sequences():
        frames = schema.read_parquet(p.layout.frames, "frames").to_pydict()
        names = frames["image_name"][:n]
        size = (frames["width"][0], frames["height"][0])
        truth = np.array(schema.read_parquet(p.layout.truth / "poses.parquet", "truth_poses").to_pydict()["centre"])[:n]
        cfg = p.config("sfm")
        with tempfile.TemporaryDirectory() as d:
            (Path(d) / "a").mkdir()
            (Path(d) / "b").mkdir()
            params = sfm.camera_params(cfg, *size, sfm.focal_prior(cfg, p.layout, *size)[0])
            row = {"ours": _sfm_once(names, p.layout.images, Path(d) / "a", cfg, params, truth,
                                     _stage_masks(p.layout, names, *size, Path(d) / "masks"), size)}
            budget = max_ratio * row["ours"]["total_s"]
            row["colmap_defaults_exhaustive"] = _sfm_bounded(names, p.layout.images, Path(d) / "b", truth, size,
                                                              budget)
        theirs = row["colmap_defaults_exhaustive"]
        if row["ours"]["registered_fraction"] < cfg.min_registered_fraction:  # the stage would fail: no ratio
            row["time_ratio"] = None
            row["no_ratio_because"] = (f"ours registered {row['ours']['registered_fraction']:.0%}, under the stage's "
                                       f"{cfg.min_registered_fraction:.0%}")
        else:
            row["time_ratio"] = round(theirs["total_s"] / row["ours"]["total_s"], 2)
        row["time_ratio_is_lower_bound"] = "stopped_after_s" in theirs
        print(f"  {seq}: {row}", file=sys.stderr, flush=True)
        rows[seq] = row
    out.update(rows)
    rated = [r for r in rows.values() if r["time_ratio"] is not None]
    worst = (min(rated, key=lambda r: r["time_ratio"]) if rated
             else {"time_ratio": None, "time_ratio_is_lower_bound": False})
    out["time_ratio"] = worst["time_ratio"]
    out["time_ratio_is_lower_bound"] = worst["time_ratio_is_lower_bound"]
    return out


def _sfm_defaults_child(names, image_dir: Path, work: Path, truth, size, result: Path) -> None:
    from aatrack_build.cluster import die_with_parent

    die_with_parent()  # a stopped bench leaves no COLMAP running
    result.write_text(json.dumps(_sfm_once(names, image_dir, work, None, None, truth, size=size,
                                           phases=result.with_suffix(".phases.json"))))


def _sfm_bounded(names, image_dir: Path, work: Path, truth, size, budget_s: float) -> dict:
    """``_sfm_once`` with COLMAP's defaults in a spawned process, stopped after ``budget_s`` seconds: its result, or
    the phases it finished with ``stopped_after_s`` (``total_s`` is then the budget, a lower bound)."""
    import multiprocessing as mp

    result = work / "result.json"
    proc = mp.get_context("spawn").Process(target=_sfm_defaults_child,
                                           args=(names, image_dir, work, truth, size, result))
    t0 = time.perf_counter()
    proc.start()
    proc.join(budget_s)
    if proc.is_alive():
        proc.kill()
        proc.join()
        spent = time.perf_counter() - t0
        print(f"  COLMAP defaults: stopped after {spent:.0f} s ({budget_s:.0f} s allowed)", file=sys.stderr,
              flush=True)
        phases = result.with_suffix(".phases.json")
        done = json.loads(phases.read_text()) if phases.exists() else {}
        return {**{f"{k}_s_per_frame": round(v / len(names), 4) for k, v in done.items()},
                "stopped_after_s": round(spent, 1), "total_s": round(spent, 2)}
    if proc.exitcode != 0 or not result.exists():
        raise RuntimeError(f"COLMAP's defaults failed (exit code {proc.exitcode}); see {work / 'log'}")
    return json.loads(result.read_text())


def _sim3_error_pct(names, centres: dict, truth) -> tuple[float, float]:
    """Registered fraction and the camera centres' RMS error after a Sim(3) alignment, % of the true path."""
    import numpy as np

    from aatrack_build import quality

    reg = np.array([n in centres for n in names])
    S, T = np.array([centres[n] for n in names if n in centres]), truth[reg]
    s, R, t = quality.align(S, T, True)
    path = float(np.sum(np.linalg.norm(np.diff(truth, axis=0), axis=1)))
    return float(reg.mean()), 100 * float(np.sqrt(np.mean(np.sum((s * S @ R.T + t - T) ** 2, 1)))) / path


@bench
def sfm_mapping() -> dict:
    """Matching and mapping every frame (``keyframe_step = 1``: every sequential pair matched, every frame mapped,
    the configuration before keyframes) against the stage's default (``keyframe_step = 0``: keyframes as far apart
    as leaves ``min_keyframes`` of them, only the pairs ``sfm.match_plan`` gives them matched, the rest registered
    by absolute pose, those frames extracted from the scaled-down image, ``sfm.Config.register_max_image_size``),
    side by side on the first BENCH_MAP_FRAMES frames (default: all) of seq0 and of sweep_5000 at seq0's length
    (``_bench_sequences``); ``default_full_size`` is the default mapped on every frame's full-size features, the
    scaled extraction's share of the difference. Seconds per frame by phase, pairs matched,
    registered fraction, camera error against the truth, the focal length's error. ``map_speedup`` is the ratio of
    the mapping's seconds per frame and ``sfm_speedup`` that of extraction, matching and mapping together, each the
    worse of the two sequences; a sequence short enough to map every frame by default has 1.0. COLMAP's defaults
    with exhaustive matching are timed by ``sfm_vs_exhaustive`` (on 300 frames: exhaustive matching of 887 would
    take most of a day here)."""
    import dataclasses
    import os

    import numpy as np

    from aatrack_build import colmap, sfm
    from aatrack_core import schema

    n_max = int(os.environ.get("BENCH_MAP_FRAMES", "0")) or None
    out = {}
    for seq, p in _bench_sequences():
        frames = schema.read_parquet(p.layout.frames, "frames").to_pydict()
        names = frames["image_name"][:n_max]
        truth = np.array(schema.read_parquet(p.layout.truth / "poses.parquet", "truth_poses").to_pydict()["centre"])[:len(names)]
        fx = json.loads((p.layout.truth / "camera.json").read_text())["fx"]
        cfg = p.config("sfm")
        W, H = frames["width"][0], frames["height"][0]
        hfov, _ = sfm.focal_prior(cfg, p.layout, W, H)
        params = sfm.camera_params(cfg, W, H, hfov)
        row = {"frames": len(names)}
        step = sfm.keyframe_step_for(cfg, len(names))
        scaled = sfm.scaled_frames(cfg, names, step, W, H)
        with tempfile.TemporaryDirectory() as d, colmap.log_to(Path(d) / "log"):
            masks = _stage_masks(p.layout, names, W, H, Path(d) / "masks")

            def extracted(label: str, small: list[str]) -> tuple[Path, float]:
                db = Path(d) / f"features-{label}.db"
                t0 = time.perf_counter()
                sfm.extract_frames(cfg, db, p.layout.images, names, params, masks, small)
                dt = time.perf_counter() - t0
                _phase_done(seq, f"extract ({label}, {len(small)} frames scaled)", dt, len(names))
                return db, dt

            full, extract = extracted("full_size", [])
            row["extract_s_per_frame"] = round(extract / len(names), 4)

            def mapped(label: str, step: int, features: Path, extract: float) -> dict:
                c = dataclasses.replace(cfg, keyframe_step=step)
                db = Path(d) / f"{label}.db"
                shutil.copyfile(features, db)
                plan = sorted(sfm.match_plan(c, names, step))
                t0 = time.perf_counter()
                colmap.match_pairs(db, plan, c.match_threads)
                match = time.perf_counter() - t0
                _phase_done(seq, f"match ({label}, {len(plan)} pairs)", match, len(names))
                t0 = time.perf_counter()
                rec, centres = _map_and_register(c, db, p.layout.images, Path(d) / label, names, step)
                dt = time.perf_counter() - t0
                _phase_done(seq, f"map ({label})", dt, len(names))
                row = {"keyframe_step": step, "pairs": len(plan), "extract_s_per_frame": round(extract / len(names), 4),
                       "match_s_per_frame": round(match / len(names), 4),
                       "map_s_per_frame": round(dt / len(names), 4),
                       "sfm_s_per_frame": round((extract + match + dt) / len(names), 4),
                       "registered_fraction": round(len(centres) / len(names), 4)}
                if len(centres) >= 3:  # no model: the fraction says so
                    row["camera_error_sim3_pct_of_path"] = round(_sim3_error_pct(names, centres, truth)[1], 4)
                    row["focal_error_pct"] = round(100 * (next(iter(rec.cameras.values())).params[0] / fx - 1), 3)
                return row

            row["every_frame"] = mapped("every_frame", 1, full, extract)
            if scaled:  # the default's own features, and its keyframes on the full-size ones beside it
                small, extract_small = extracted("default", scaled)
                row["default_full_size"] = mapped("default_full_size", step, full, extract)
                row["default"] = mapped("default", step, small, extract_small)
            else:
                row["default"] = mapped("default", step, full, extract) if step > 1 else row["every_frame"]
            row["default"]["frames_extracted_scaled"] = len(scaled)
        for k in ("map", "sfm"):
            row[f"{k}_speedup"] = round(row["every_frame"][f"{k}_s_per_frame"] / row["default"][f"{k}_s_per_frame"], 2)
        out[seq] = row
    for k in ("map", "sfm"):
        out[f"{k}_speedup"] = min(r[f"{k}_speedup"] for r in out.values() if isinstance(r, dict))
    out["note"] = ("the default maps keyframes where a sequence has at least twice min_keyframes frames "
                   f"({sfm.Config().min_keyframes}); shorter ones map every frame, as before, at 1.0x")
    return out


@bench
def depth_bake() -> dict:
    """Depth baking frames/s at the default profile's size and at 1920x1080, bytes per frame on disk, and
    DepthMaps.at() for 1,000 pixels (median of 200 calls, frame cached), on the structure of the built BENCH_SEQ (default seq0)."""
    import numpy as np

    from aatrack_build import depth
    from aatrack_build.pipeline import Pipeline
    from aatrack_core import manifest as mf
    from aatrack_core import schema
    from aatrack_core.depth import DepthMaps
    from aatrack_core.geometry import intrinsics_matrix, qvec_to_rotmat

    p = Pipeline(mf.load(BENCH_SEQ))
    p.run(until="depth")
    lay = p.layout
    poses = schema.read_parquet(lay.poses, "poses").to_pydict()
    cfg = depth.Config()
    xyz, height = depth.structure_points(lay, cfg)
    V, F, _ = depth.structure_mesh(xyz, cfg, height)
    reg = [i for i, r in enumerate(poses["registered"]) if r][:60]
    out = {}
    for w, h in ((960, 540), (1920, 1080)):
        s = w / 960
        K = intrinsics_matrix(poses["fx"][reg[0]] * s, poses["fy"][reg[0]] * s, poses["cx"][reg[0]] * s, poses["cy"][reg[0]] * s)
        b = depth.Baker(V, F, cfg, K, w, h)
        ts, sizes = [], []
        with tempfile.TemporaryDirectory() as d:
            for i in reg:
                t0 = time.perf_counter()
                o = b.bake(qvec_to_rotmat(poses["qvec"][i]), np.array(poses["tvec"][i]))
                f = Path(d) / f"{i}.npz"
                np.savez_compressed(f, depth=o["depth"], structure=o["structure"], valid=o["valid"])
                ts.append(time.perf_counter() - t0)
                sizes.append(f.stat().st_size)
        out[f"{w}x{h}_frames_per_s"] = round(1 / statistics.median(ts), 1)
        out[f"{w}x{h}_bytes_per_frame"] = int(statistics.median(sizes))
        out[f"{w}x{h}_grid"] = f"{b.gw}x{b.gh} (stride {b.stride})"
    dm = DepthMaps(lay.depth)
    uv = np.random.default_rng(0).uniform([0, 0], [960, 540], (1000, 2))
    f0 = dm.frames()[0]
    dm.at(f0, uv)
    ts = []
    for _ in range(200):
        t0 = time.perf_counter()
        dm.at(f0, uv)
        ts.append(time.perf_counter() - t0)
    out["lookup_1000px_ms"] = round(1000 * statistics.median(ts), 4)
    return out


@bench
def tracker_speed() -> dict:
    """Tracker steps per second per variant and appearance model over every object of BENCH_SEQ (frames and
    depth grids decoded beforehand, so decode excluded; 'decode included' adds the measured JPEG and depth decode
    time per frame), one process, every variant on an object before the next object, median of three rounds."""
    import cv2
    import numpy as np

    from aatrack_core import manifest as mf
    from aatrack_track.run import track_object
    from aatrack_track.sequence import Sequence

    seq = Sequence(mf.load(BENCH_SEQ), Path(__file__).resolve().parent.parent / "build")
    objs = seq.objects()  # every object: the rate depends on how often the target is hidden (re-detection)
    frames = sorted({int(f) for o in objs for f in seq.object(o)["frames"]})
    t0 = time.perf_counter()
    for f in frames:
        cv2.imread(str(seq.image_dir / seq.frames["image_name"][f]))
    decode = (time.perf_counter() - t0) / len(frames)
    t0 = time.perf_counter()
    for f in frames:
        seq.depth.grid(f)
    depth_decode = (time.perf_counter() - t0) / len(frames)
    for f in frames:
        seq.image(f)
    decode += depth_decode
    out = {"objects": len(objs), "decode_ms_per_frame": round(1000 * decode, 2),
           "of_which_depth_ms": round(1000 * depth_decode, 2)}
    # side by side: the 3d filter as it was before it scored at the unit scale only (the appearance model's scale
    # search at the prediction and in every search window), and every variant with the model extracting a patch for
    # each update instead of learning from the search area's features (``reuse_search``)
    extract = (("reuse_search", False),)
    runs_of = {"original": ("original", (), ()), "2d": ("2d", (), ()), "3d": ("3d", (), ()),
               "3d_model_scales": ("3d", (("model_scales", None), ("redetect_scales", None)), ()),
               "original_extracting_updates": ("original", (), extract), "2d_extracting_updates": ("2d", (), extract),
               "3d_extracting_updates": ("3d", (), extract)}
    rates: dict[tuple[str, str], list[tuple[int, float]]] = {}
    for _ in range(3):  # rounds; the median round is reported (the machine is shared)
        steps: dict[tuple[str, str], list[float]] = {}
        for o in objs:  # every variant on one object before the next: the machine's drift reaches them alike
            for app in ("dcf", "deep"):
                for v, (variant, params, model_params) in runs_of.items():
                    t0 = time.perf_counter()
                    r = track_object(seq, o, variant, app, 0, params=params, model_params=model_params)
                    nt = steps.setdefault((app, v), [0, 0.0])
                    nt[0] += len(r["frames"])
                    nt[1] += time.perf_counter() - t0
        for k, (n, t) in steps.items():
            rates.setdefault(k, []).append((n, t))
    for (app, v), runs in rates.items():
        n, t = sorted(runs, key=lambda r: r[1])[len(runs) // 2]
        out[f"{app}_{v}_steps_per_s"] = round(n / t, 1)
        out[f"{app}_{v}_steps_per_s_decode_included"] = round(n / (t + n * decode), 1)
    return out


@bench
def noop_rebuild() -> dict:
    """Wall seconds of `aatrack build seq0 seq1 --until tracks` when nothing changed (every stage skipped), as a user
    runs it from the shell: interpreter start, imports, checksums from the cache. Median of 5."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    cmd = [str(root / ".venv" / "bin" / "aatrack"), "build", "seq0", "seq1", "--until", "tracks"]
    subprocess.run(cmd, capture_output=True, check=False)  # warm the checksum cache
    ts, skipped = [], None
    for _ in range(5):
        t0 = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True, env={**__import__("os").environ, "AATRACK_QUIET": "0"})
        ts.append(time.perf_counter() - t0)
        skipped = r.stderr.count("fresh, skipped")
    return {"median_s": round(statistics.median(ts), 3), "stages_skipped": skipped, "exit_code": r.returncode}


def _stages_built(root: Path, mans: list[str]) -> str:
    """How many of the sequences' stages have a stamp (finished), as 'done of all'."""
    from aatrack_build.pipeline import Pipeline
    from aatrack_core import manifest as mf

    done = total = 0
    for man in mans:
        p = Pipeline(mf.load(man), root)
        for s in p.stages():
            total += 1
            done += p.layout.stamp(s.name).exists()
    return f"{done} of {total}"


@bench
def cluster() -> dict:
    """Wall seconds of building the same N small random variants (BENCH_CLUSTER_N, default 4; 40 frames at
    320x180) from nothing, side by side in one run: locally with --jobs 2, and on a local Ray cluster of a head
    with no CPU and two one-CPU workers (the same two cores). Beside it, the cluster's scheduling overhead per
    task: the median round trip of an empty task, one at a time and 200 at once. A variant whose own checks fail
    (a build exits 1) has still run every stage: the stages with a stamp are counted."""
    import os
    import subprocess

    from aatrack_build import cluster as cl

    n = int(os.environ.get("BENCH_CLUSTER_N", "4"))
    root = Path(__file__).resolve().parent.parent
    aatrack = str(root / ".venv" / "bin" / "aatrack")
    out = {"sequences": n}
    with tempfile.TemporaryDirectory() as d:
        mans = []
        for k in range(n):
            p = Path(d) / f"bench_rv{k}.toml"
            p.write_text(f'name = "bench_rv{k}"\n[source]\nkind = "synth"\n[synth]\nvariant = "random"\n'
                         f'seed = {7100 + k}\nframes = 40\nwidth = 320\nheight = 180\n'
                         '[stages.check]\nenforce_truth = false\n')
            mans.append(str(p))
        env = {**os.environ, "AATRACK_QUIET": "1"}
        t0 = time.perf_counter()
        r = subprocess.run([aatrack, "build", *mans, "--jobs", "2", "--root", f"{d}/local"], capture_output=True,
                           text=True, env=env)
        out["local_jobs2_s"] = round(time.perf_counter() - t0, 1)
        out["local_built"] = _stages_built(Path(d) / "local", mans)
        address = cl.start_local_cluster(workers=2, cpus=1, head_cpus=0)
        try:
            t0 = time.perf_counter()
            r = subprocess.run([aatrack, "build", *mans, "--root", f"{d}/ray", "--ray", address], capture_output=True,
                               text=True, env={**os.environ, "AATRACK_QUIET": "1"})  # with the cluster's auth mode
            out["cluster_2_workers_s"] = round(time.perf_counter() - t0, 1)
            out["cluster_built"] = _stages_built(Path(d) / "ray", mans)
            out["cluster_errors"] = [ln for ln in r.stderr.splitlines() if ln.startswith("Error:")][:4] or \
                r.stderr.strip().splitlines()[-1:]
            import ray

            ray.init(address=address)
            noop = ray.remote(lambda: None).options(num_cpus=1)
            ray.get(noop.remote())  # warm the workers
            one = []
            for _ in range(20):
                t0 = time.perf_counter()
                ray.get(noop.remote())
                one.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            ray.get([noop.remote() for _ in range(200)])
            out["task_round_trip_ms_one_at_a_time"] = round(1000 * statistics.median(one), 2)
            out["task_ms_each_200_at_once"] = round(1000 * (time.perf_counter() - t0) / 200, 2)
            ray.shutdown()
        finally:
            cl.stop_local_cluster()
    out["cluster_over_local"] = round(out["cluster_2_workers_s"] / out["local_jobs2_s"], 3)
    return out


@bench
def peers() -> dict:
    """OpenCV CSRT and KCF (opencv-contrib, in .venv-peers) on the same objects and protocol as `aatrack track`."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    py = root / ".venv-peers" / "bin" / "python"
    if not py.exists():
        return {"skipped": "no .venv-peers (make bench creates it)"}
    r = subprocess.run([str(py), str(root / "bench" / "peers.py"), "seq0", "seq1"], capture_output=True, text=True)
    if r.returncode:
        return {"error": r.stderr.strip().splitlines()[-1] if r.stderr else "failed"}
    return json.loads(r.stdout.strip().splitlines()[-1])


def main(argv: list[str]) -> None:
    names = argv or list(BENCHES)
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / "results.json"
    results = json.loads(path.read_text()) if path.exists() else {}
    results["_machine"] = {"python": sys.version.split()[0], "platform": platform.platform(),
                           "when": time.strftime("%Y-%m-%d %H:%M:%S")}
    for n in names:
        print(f"bench {n} ...", flush=True)
        results[n] = {"doc": (BENCHES[n].__doc__ or "").strip(), **BENCHES[n]()}
        print(f"  {results[n]}", flush=True)
        path.write_text(json.dumps(results, indent=2))
    lines = ["# Benchmark results", "", f"Machine: {results['_machine']}", ""]
    for n, r in results.items():
        if n.startswith("_"):
            continue
        lines.append(f"## {n}\n\n{r.get('doc', '')}\n")
        lines += [f"- {k}: {v}" for k, v in r.items() if k != "doc"]
        lines.append("")
    (OUT / "results.md").write_text("\n".join(lines))
    print(f"wrote {path} and {OUT / 'results.md'}")


if __name__ == "__main__":
    main(sys.argv[1:])
