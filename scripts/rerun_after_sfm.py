"""Re-run the cloud, depth and tracks stages of built generated sequences on copies, keeping their SfM models, and
print the figures against their truth as JSON lines: how a change to those stages is measured on the sweeps
without mapping again (the SfM stage's outputs do not depend on the later stages' code).

    python scripts/rerun_after_sfm.py OUT BUILD_DIR MANIFEST [BUILD_DIR MANIFEST ...]

e.g. ``python scripts/rerun_after_sfm.py build/rerun build/sweep_5003 build/sweep/manifests/sweep_5003.toml``.
A build made before detections carried ``hint_id`` gets the column (-1) in its copy.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from aatrack_build import quality  # noqa: E402
from aatrack_build.pipeline import Pipeline  # noqa: E402
from aatrack_core import manifest as mf  # noqa: E402
from aatrack_core import schema  # noqa: E402


def rerun(src: Path, manifest: str, out: Path) -> dict:
    dst = out / src.name
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, ignore=lambda d, names: [n for n in names if Path(d) == src and n in ("depth", "viz")])
    t = pq.read_table(dst / "detections.parquet")
    if "hint_id" not in t.column_names:
        d = t.to_pydict()
        d["hint_id"] = np.full(t.num_rows, -1, np.int32)
        schema.write_parquet(d, "detections", dst / "detections.parquet")
    m = mf.load(manifest)
    p = Pipeline(m, out)
    t0 = time.time()
    for st in ("cloud", "depth", "tracks"):
        p.module(st).run(p.config(st), p.layout, m)
    n = len(schema.read_parquet(p.layout.frames, "frames").to_pydict()["frame"])
    q = {**quality.reconstruction(p.layout), **quality.depth(p.layout, every=max(1, n // 100)), **quality.tracks(p.layout)}
    return {"seq": src.name, "s": round(time.time() - t0), **{k: v for k, v in q.items() if isinstance(v, (int, float)) or v is None}}


def main(argv: list[str]) -> None:
    if len(argv) < 3 or len(argv) % 2 == 0:
        sys.exit(__doc__)
    out = Path(argv[0])
    for src, man in zip(argv[1::2], argv[2::2]):
        print(json.dumps(rerun(Path(src), man, out)), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
