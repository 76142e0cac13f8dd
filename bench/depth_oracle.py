"""How much of the tracks stage's occlusion-flag error is the depth maps'? ``python -m bench.depth_oracle [NAME ...]``

For every built sweep variant (``aatrack sweep``; or the named ones) the tracks stage runs twice into a scratch
folder, both scored against the generator's truth (``quality.tracks``): once on the built depth maps, once on the
generator's true depth resampled onto the same grid (structure: a first hit at least 0.5 m above the ground, no
vehicle). The gap between the two is what better depth maps could buy the stage's rules. Writes
``bench/out/depth_oracle.{json,md}``; ``AATRACK_BUILD`` picks the build folder.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from aatrack_build import quality, tracks
from aatrack_core import manifest as mf
from aatrack_core import schema
from aatrack_core.fsutil import atomic_write_text
from aatrack_core.geometry import qvec_to_rotmat
from aatrack_core.layout import Layout

OUT = Path(__file__).resolve().parent / "out"
ROOT = Path(os.environ.get("AATRACK_BUILD", "build"))
KEYS = ("occlusion_f1", "occlusion_precision", "occlusion_recall", "idf1", "moving_recall")


class _Scratch(Layout):
    """A built sequence whose depth maps and tracks are read and written elsewhere."""

    def __init__(self, root: Path, seq: str, scratch: Path, depth: Path):
        super().__init__(root, seq)
        object.__setattr__(self, "_scratch", scratch)
        object.__setattr__(self, "_depth", depth)

    @property
    def depth(self) -> Path:
        return self._depth

    @property
    def tracks(self) -> Path:
        return self._scratch / "tracks.parquet"

    @property
    def tracks_report(self) -> Path:
        return self._scratch / "tracks_report.json"


def true_depth_maps(lay: Layout, out: Path) -> Path:
    """The generator's depth, in the depth stage's format and on its grid."""
    cam = json.loads((lay.truth / "camera.json").read_text())
    tp = schema.read_parquet(lay.truth / "poses.parquet", "truth_poses").to_pydict()
    idx = schema.read_parquet(lay.depth_index, "depth_index").to_pydict()
    out.mkdir(parents=True, exist_ok=True)
    shutil.copy(lay.depth_index, out / "depth_index.parquet")
    st = cam["depth_stride"]
    for f, ok, name, gh, gw in zip(idx["frame"], idx["has_depth"], idx["file"], idx["grid_height"], idx["grid_width"]):
        if not ok:
            continue
        with np.load(lay.truth / "depth" / f"{f:06d}.npz") as z:
            dt = z["depth"].astype(np.float64)
            veh = np.unpackbits(z["vehicle"])[: dt.size].reshape(dt.shape).astype(bool)
        v, u = np.mgrid[0:dt.shape[0], 0:dt.shape[1]]
        ray = np.stack([(u * st + st // 2 + 0.5 - cam["cx"]) / cam["fx"],
                        (v * st + st // 2 + 0.5 - cam["cy"]) / cam["fy"], np.ones(dt.shape)], -1)
        height = tp["centre"][f][2] + dt * (ray @ qvec_to_rotmat(tp["qvec"][f]))[..., 2]
        struct = (height >= 0.5) & ~veh & (dt > 0)
        rows = np.minimum((np.arange(gh) * dt.shape[0]) // gh, dt.shape[0] - 1)  # nearest cell of the truth grid
        cols = np.minimum((np.arange(gw) * dt.shape[1]) // gw, dt.shape[1] - 1)
        d, s = dt[np.ix_(rows, cols)], struct[np.ix_(rows, cols)]
        np.savez_compressed(out / name, depth=d.astype(np.float16), structure=np.packbits(s),
                            valid=np.packbits(d > 0))
    return out


def main(only: list[str]) -> None:
    names = [p for p in sorted((ROOT / "sweep" / "manifests").glob("*.toml"))
             if (ROOT / p.stem / "tracks.parquet").exists() and (not only or p.stem in only)]
    if not names:
        sys.exit(f"no built sweep variant under {ROOT}: run `aatrack sweep 8` first")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for p in names:
            m = mf.load(str(p))
            built = Layout(ROOT, p.stem)
            row = {"sequence": p.stem}
            for kind, depth in (("built", built.depth), ("true", None)):
                scratch = Path(tmp) / p.stem / kind
                scratch.mkdir(parents=True)
                if depth is None:
                    depth = true_depth_maps(built, scratch / "depth")
                lay = _Scratch(ROOT, p.stem, scratch, depth)
                with contextlib.redirect_stderr(io.StringIO()):
                    tracks.run(tracks.Config(), lay, m)
                q = quality.tracks(lay)
                row[kind] = {k: q[k] for k in KEYS}
            rows.append(row)
            print(f"{p.stem}: occlusion F1 built {row['built']['occlusion_f1']}, true depth {row['true']['occlusion_f1']}",
                  flush=True)
    OUT.mkdir(parents=True, exist_ok=True)
    atomic_write_text(OUT / "depth_oracle.json", json.dumps(rows, indent=1))

    def cell(x):
        return "—" if x is None else f"{x:.3f}"

    lines = ["| variant | occlusion F1 built / true depth | precision | recall | IDF1 |", "|---|---|---|---|---|"]
    for r in rows:
        b, t = r["built"], r["true"]
        lines.append(f"| {r['sequence']} | {cell(b['occlusion_f1'])} / {cell(t['occlusion_f1'])} | "
                     f"{cell(b['occlusion_precision'])} / {cell(t['occlusion_precision'])} | "
                     f"{cell(b['occlusion_recall'])} / {cell(t['occlusion_recall'])} | "
                     f"{cell(b['idf1'])} / {cell(t['idf1'])} |")
    atomic_write_text(OUT / "depth_oracle.md", "\n".join(lines) + "\n")
    print(f"wrote {OUT / 'depth_oracle.md'}")


if __name__ == "__main__":
    main(sys.argv[1:])
