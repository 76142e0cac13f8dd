"""Where the tracks stage's occlusion-flag error comes from. ``python -m bench.depth_oracle [NAME ...]``

For every built sweep variant (``aatrack sweep``; or the named ones, seq0 and seq1 among them) the tracks stage runs
three times into a scratch folder, each scored against the generator's truth (``quality.tracks``): on the built
depth maps; on the generator's true depth resampled onto the same grid (structure: a first hit at least 0.5 m above
the ground, no vehicle); and on the true depth with the truth's cameras over flat ground in place of the
reconstruction (not for a variant generated with relief). A fourth figure is the hidden-fraction estimate alone
(``tracks.occluded_fraction``) at the truth's cameras, positions and headings on the true depth, over the truth's
vehicles in view (F1 of "under 0.9 visible").
The gaps between them are what better depth maps, better poses, and better positions and headings (the paths the
stage takes from the boxes) could buy. Writes ``bench/out/depth_oracle.{json,md}``; ``AATRACK_BUILD`` picks the
build folder.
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
KINDS = ("built", "true", "true_cams")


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


class _TruthCams(_Scratch):
    """... whose poses are the truth's, over flat ground."""

    @property
    def poses(self) -> Path:
        return self._scratch / "poses.parquet"

    @property
    def ground_plane(self) -> Path:
        return self._scratch / "ground_plane.json"


def _truth_poses(lay: Layout) -> dict:
    """The truth's cameras as the ``poses`` table, every frame registered."""
    cam = json.loads((lay.truth / "camera.json").read_text())
    tp = schema.read_parquet(lay.truth / "poses.parquet", "truth_poses").to_pydict()
    n = len(tp["frame"])
    return {"frame": tp["frame"], "image_name": tp["image_name"], "registered": [True] * n, "qvec": tp["qvec"],
            "tvec": tp["tvec"], "centre": tp["centre"], **{k: [cam[k]] * n for k in ("fx", "fy", "cx", "cy")},
            "observations": [0] * n, "reproj_error": [0.0] * n}


def estimator_floor(lay: Layout, depth_dir: Path, min_pixels: int = 150) -> float | None:
    """F1 of the hidden-fraction estimate against "under 0.9 visible" at the truth's cameras, positions and
    headings on the true depth: the truth's vehicles wholly inside the image with at least ``min_pixels``."""
    from aatrack_core.depth import DepthMaps
    from aatrack_core.vehicles import CLASS_DIMS

    cams = tracks.Cameras(_truth_poses(lay))
    of = schema.read_parquet(lay.truth / "object_frames.parquet", "truth_object_frames").to_pydict()
    ob = schema.read_parquet(lay.truth / "objects.parquet", "truth_objects").to_pydict()
    cls = dict(zip(ob["oid"], ob["class_id"]))
    depth = DepthMaps(depth_dir, cache_frames=4)
    cfg = tracks.Config()
    tp = fp = fn = 0
    for o, f, xy, yaw, vf, inside, px in zip(of["oid"], of["frame"], of["ground_xy"], of["yaw"],
                                             of["visible_fraction"], of["in_image"], of["pixels"]):
        if inside < 0.99 or px < min_pixels:
            continue
        c = int(cls[o])
        est = tracks.occluded_fraction(depth, cams, f, np.array(xy), yaw, CLASS_DIMS.get(c, CLASS_DIMS[1]), cfg) \
            >= cfg.depth_min_fraction
        tp, fp, fn = tp + (est and vf < 0.9), fp + (est and vf >= 0.9), fn + (not est and vf < 0.9)
    return 2 * tp / (2 * tp + fp + fn) if tp + fn else None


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


def _manifests(only: list[str]) -> list[Path]:
    """The sweep's built variants, or the named built sequences (their manifest from the sweep or data_manifests)."""
    swept = sorted((ROOT / "sweep" / "manifests").glob("*.toml"))
    if not only:
        return [p for p in swept if (ROOT / p.stem / "tracks.parquet").exists()]
    here = Path(__file__).resolve().parent.parent / "data_manifests"
    out = []
    for name in only:
        found = (ROOT / "sweep" / "manifests" / f"{name}.toml", here / f"{name}.toml")
        p = next((q for q in found if q.exists()), None)
        if p is None or not (ROOT / name / "tracks.parquet").exists():
            sys.exit(f"{ROOT / name}: not a built sequence with a manifest in {ROOT / 'sweep' / 'manifests'} or {here}")
        out.append(p)
    return out


def main(only: list[str]) -> None:
    names = _manifests(only)
    if not names:
        sys.exit(f"no built sweep variant under {ROOT}: run `aatrack sweep 8` first")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for p in names:
            m = mf.load(str(p))
            built = Layout(ROOT, p.stem)
            row = {"sequence": p.stem}
            true_dir = Path(tmp) / p.stem / "true_depth"
            true_depth_maps(built, true_dir)
            relief = (built.truth / "ground.json").exists()  # the truth's ground is not z = 0: no flat-ground figures
            for kind in KINDS:
                if kind == "true_cams" and relief:
                    row[kind] = None
                    continue
                scratch = Path(tmp) / p.stem / kind
                scratch.mkdir(parents=True)
                depth = built.depth if kind == "built" else true_dir
                if kind == "true_cams":
                    schema.write_parquet(_truth_poses(built), "poses", scratch / "poses.parquet")
                    atomic_write_text(scratch / "ground_plane.json", "{}")  # no surface: flat, z = 0 is the ground
                    lay = _TruthCams(ROOT, p.stem, scratch, depth)
                else:
                    lay = _Scratch(ROOT, p.stem, scratch, depth)
                tracks._structure_depth.cache_clear()
                with contextlib.redirect_stderr(io.StringIO()):
                    tracks.run(tracks.Config(), lay, m)
                q = quality.tracks(lay)
                row[kind] = {k: q[k] for k in KEYS}
            tracks._structure_depth.cache_clear()
            row["estimator_floor_f1"] = None if relief else estimator_floor(built, true_dir)
            rows.append(row)
            cams_f1 = (row["true_cams"] or {}).get("occlusion_f1")
            print(f"{p.stem}: occlusion F1 built {row['built']['occlusion_f1']}, true depth "
                  f"{row['true']['occlusion_f1']}, true depth and cameras {cams_f1}, "
                  f"the estimate at the truth's positions {row['estimator_floor_f1']}", flush=True)
    OUT.mkdir(parents=True, exist_ok=True)
    atomic_write_text(OUT / "depth_oracle.json", json.dumps(rows, indent=1))

    def cell(x):
        return "—" if x is None else f"{x:.3f}"

    lines = ["| variant | occlusion F1 built / true depth / true depth and cameras | the estimate at the truth's "
             "positions and headings | precision | recall | IDF1 |", "|---|---|---|---|---|---|"]
    for r in rows:
        b, t, c = r["built"], r["true"], r["true_cams"]

        def three(k):
            return " / ".join(cell(x[k] if x else None) for x in (b, t, c))
        lines.append(f"| {r['sequence']} | {three('occlusion_f1')} | {cell(r['estimator_floor_f1'])} | "
                     f"{three('occlusion_precision')} | {three('occlusion_recall')} | {three('idf1')} |")
    atomic_write_text(OUT / "depth_oracle.md", "\n".join(lines) + "\n")
    print(f"wrote {OUT / 'depth_oracle.md'}")


if __name__ == "__main__":
    main(sys.argv[1:])
