"""`aatrack export`: each format read back by its toolkit's own loader (got10k, vot-toolkit, TrackEval's
MOTChallenge reader, run in the toolkits' environment) agrees with tracks.parquet box for box and flag for flag."""

import json
import subprocess

import numpy as np
import pytest

from aatrack_build.export import cover_level
from aatrack_core import schema
from tests.conftest import ROOT

TOOLKITS_PY = ROOT / ".venv-toolkits" / "bin" / "python"


def _load(fmt: str, path) -> dict:
    assert TOOLKITS_PY.exists(), "the toolkits' environment is missing: `make test` installs it (.venv-toolkits)"
    r = subprocess.run([str(TOOLKITS_PY), str(ROOT / "tests" / "toolkits" / "load_exports.py"), fmt, str(path)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout)


@pytest.fixture(scope="module")
def exported(tiny_build, tmp_path_factory):
    from aatrack_build.export import export

    out = tmp_path_factory.mktemp("export")
    for fmt in ("got10k", "lasot", "mot", "vot"):
        export(tiny_build.manifest, tiny_build.layout, fmt, out / fmt)
    t = schema.read_parquet(tiny_build.layout.tracks, "tracks").to_pydict()
    objs = {}
    for k in sorted(set(t["track_id"])):
        idx = sorted((i for i, x in enumerate(t["track_id"]) if x == k), key=lambda i: t["frame"][i])
        objs[k] = {c: np.asarray(t[c])[idx] for c in ("frame", "x", "y", "w", "h", "occluded", "visible_fraction",
                                                       "class_id")}
    assert objs, "tiny has no tracks to export"
    return out, objs, tiny_build.manifest.name


def _span(o):
    """Per frame of the object's span: its row's box (NaN without a row) and whether G_t is empty."""
    span = np.arange(o["frame"][0], o["frame"][-1] + 1)
    box = np.full((len(span), 4), np.nan)
    pos = o["frame"] - span[0]
    box[pos] = np.column_stack([o[c] for c in "xywh"])
    absent = np.ones(len(span), bool)
    absent[pos] = o["occluded"]
    return span, box, absent


def _boxes(rows):
    return np.array([[np.nan] * 4 if b is None else b for b in rows], float)


def test_got10k_and_lasot_loaders_read_every_box_and_flag(exported):
    out, objs, seq = exported
    got, las = _load("got10k", out / "got10k"), _load("lasot", out / "lasot")
    assert len(got) == len(objs) == len(las)
    for k, o in objs.items():
        span, box, absent = _span(o)
        g = got[f"{seq}_{k:03d}"]
        assert g["images"] == len(span)
        np.testing.assert_allclose(_boxes(g["boxes"]), box, atol=0.006)
        assert g["absence"] == absent.astype(int).tolist()
        vis = np.ones(len(span))
        vis[o["frame"] - span[0]] = o["visible_fraction"]
        assert g["cover"] == cover_level(np.where(absent & np.isnan(box[:, 0]), 0.0, vis), absent).tolist()
        (name,) = [n for n in las if n.endswith(f"-{seq}_{k:03d}")]
        assert las[name]["images"] == len(span)
        np.testing.assert_allclose(_boxes(las[name]["boxes"]), box, atol=0.006)
        assert las[name]["full_occlusion"] == absent.astype(int).tolist()


def test_vot_loader_reads_the_evaluated_boxes_and_tags(exported):
    out, objs, seq = exported
    vot = _load("vot", out / "vot")
    assert sorted(vot) == [f"{seq}_{k:03d}" for k in objs]
    for k, o in objs.items():
        span, box, absent = _span(o)
        v = vot[f"{seq}_{k:03d}"]
        assert v["images"] == len(span)
        np.testing.assert_allclose(_boxes(v["boxes"]), np.where(absent[:, None], np.nan, box), atol=0.006)
        assert v["absence"] == absent.astype(int).tolist()
        occ = np.zeros(len(span), int)
        occ[o["frame"] - span[0]] = o["occluded"]
        assert v["occlusion"] == occ.tolist()


def test_trackeval_reads_the_mot_ground_truth_with_visibility(exported):
    out, objs, seq = exported
    mot = _load("mot", out / "mot")[seq]
    want = sorted((int(f), k + 1, *np.round([x, y, w, h], 2)) for k, o in objs.items()
                  for f, x, y, w, h in zip(o["frame"], o["x"], o["y"], o["w"], o["h"]))
    got = sorted((r[0], r[1], *r[2:6]) for r in mot["rows"])
    assert len(got) == len(want)
    np.testing.assert_allclose(np.array(got, float), np.array(want, float), atol=0.006)
    assert all(r[7] == 1 for r in mot["rows"])  # every row counts
    gt = np.loadtxt(out / "mot" / seq / "gt" / "gt.txt", delimiter=",", ndmin=2)
    vis = {(int(f), k + 1): v for k, o in objs.items() for f, v in zip(o["frame"], o["visible_fraction"])}
    np.testing.assert_allclose(gt[:, 8], [vis[(int(f) - 1, int(i))] for f, i in gt[:, :2]], atol=6e-4)


def test_sidecars_give_every_frame_its_pose_and_intrinsics(exported, tiny_build):
    out, _, seq = exported
    side = out / "vot" / "aatrack" / seq
    P = schema.read_parquet(tiny_build.layout.poses, "poses").to_pydict()
    poses = np.loadtxt(side / "poses.txt", ndmin=2)
    assert len(poses) == len(P["frame"])
    reg = np.asarray(P["registered"])
    np.testing.assert_allclose(poses[reg, 2:6], np.asarray(P["qvec"])[reg], atol=1e-8)
    np.testing.assert_allclose(np.loadtxt(side / "intrinsics.txt", ndmin=2)[:, 1], P["fx"], rtol=1e-6)
    assert (side / "ground_plane.json").exists() and (side / "depth" / "depth_index.parquet").exists()


def test_export_errors_and_reexport(cli, tiny_build, tmp_path):
    root = tiny_build.layout.root
    code, err, _ = cli("export", "tiny", "--format", "coco", "--root", root, "--out", tmp_path)
    assert code == 1 and "--format must be one of got10k, lasot, mot, vot" in err
    code, err, _ = cli("export", "tiny", "--format", "vot", "--root", tmp_path / "nothing", "--out", tmp_path)
    assert code == 1 and "frames.parquet is missing" in err and len(err.splitlines()) == 1
    for _ in range(2):  # exporting again replaces the sequence's folders and keeps the list free of repeats
        assert cli("export", "tiny", "--format", "vot", "--root", root, "--out", tmp_path / "v")[0] == 0
    names = (tmp_path / "v" / "list.txt").read_text().split()
    assert len(names) == len(set(names)) and not list((tmp_path / "v").glob(".export-*"))
