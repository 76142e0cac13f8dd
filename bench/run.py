"""``make bench``: measure speed and size figures and write them to bench/out/results.{json,md}.

Each benchmark is a function returning a dict of figures; medians over repeats,
ratios measured side by side in the same run. Run one with
``python -m bench.run NAME``.
"""

from __future__ import annotations

import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

OUT = Path(__file__).resolve().parent / "out"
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


@bench
def synth_render() -> dict:
    """Rendering one generated frame (ray casting, shading, masks, truth rows, JPEG) at the default size and at 1920x1080."""
    import dataclasses

    import numpy as np

    from aatrack_build import synth
    from aatrack_build.synth import render

    out = {}
    for w, h in ((960, 540), (1920, 1080)):
        cfg = dataclasses.replace(synth.Config(), frames=12, width=w, height=h)
        world = synth.World(cfg)
        r = render.Renderer(world.K, w, h, world.texture(), cfg.scene_extent_m, cfg.texture_res_m, world.trees,
                            world.buildings, 4 * cfg.scene_extent_m, world.detail)
        with tempfile.TemporaryDirectory() as d:
            ts = []
            for i in range(8):
                t0 = time.perf_counter()
                synth.render_frame(world, r, i, Path(d))
                ts.append(time.perf_counter() - t0)
        med = statistics.median(ts[1:])
        out[f"{w}x{h}_s_per_frame"] = round(med, 3)
        out[f"{w}x{h}_frames_per_s"] = round(1 / med, 2)
    out["note"] = "one process; `synth` renders with one process per core (2 here) for long sequences"
    return out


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
