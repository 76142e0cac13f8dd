"""`aatrack track FOLDER` on public single-object layouts (OTB / UAV123, GOT-10k, LaSOT, VOT): the original and 2d
variants run without 3D context and are scored against the folder's own boxes."""

import json
import os

import numpy as np
import pytest

from aatrack_core import schema
from aatrack_track.sot import SotSequence, layout_of


@pytest.fixture(scope="module")
def otb(tiny_build, tmp_path_factory):
    """tiny's longest track as an OTB folder: its frames in img/, its boxes in groundtruth_rect.txt (tab-separated,
    NaN where it is occluded)."""
    lay = tiny_build.layout
    t = schema.read_parquet(lay.tracks, "tracks").to_pydict()
    fr = schema.read_parquet(lay.frames, "frames").to_pydict()
    tid = max(set(t["track_id"]), key=t["track_id"].count)
    idx = sorted((i for i, x in enumerate(t["track_id"]) if x == tid), key=lambda i: t["frame"][i])
    d = tmp_path_factory.mktemp("otb") / "tiny_car"
    (d / "img").mkdir(parents=True)
    lines = []
    for k, i in enumerate(idx):
        os.link(lay.source / "images" / fr["image_name"][t["frame"][i]], d / "img" / f"{k + 1:04d}.jpg")
        b = [t[c][i] for c in "xywh"]
        lines.append("NaN\tNaN\tNaN\tNaN" if t["occluded"][i] else "\t".join(f"{v:.1f}" for v in b))
    (d / "groundtruth_rect.txt").write_text("\n".join(lines) + "\n")
    return d, idx, t


def test_otb_folder_reads_boxes_and_absence(otb):
    d, idx, t = otb
    assert layout_of(d) == "otb"
    s = SotSequence(d)
    o = s.object(0)
    assert len(o["frames"]) == len(idx) and s.size == (480, 270)
    np.testing.assert_array_equal(o["occluded"], [t["occluded"][i] for i in idx])
    vis = ~o["occluded"]
    np.testing.assert_allclose(o["boxes"][vis], np.array([[t[c][i] for c in "xywh"] for i in idx])[vis], atol=0.051)


def test_track_runs_original_and_2d_on_an_otb_and_an_exported_got10k_folder(otb, tiny_build, cli, tmp_path):
    from aatrack_build.export import export

    d, _, _ = otb
    export(tiny_build.manifest, tiny_build.layout, "got10k", tmp_path / "got")
    got = sorted((tmp_path / "got" / "val").glob("tiny_*"))[0]
    assert layout_of(got) == "got10k"
    code, err, _ = cli("track", d, got, "--runs", "1", "--appearance", "dcf", "--out", tmp_path / "res")
    assert code == 0, err
    res = json.loads((tmp_path / "res" / "results.json").read_text())
    assert set(res["results"]) == {"tiny_car", got.name, "pooled"}
    assert set(res["results"]["tiny_car"]) == {"original", "2d"}  # no 3D context: the 3d variant is left out
    f = res["results"]["tiny_car"]["original"]["dcf"]["f_final"]
    assert 0.0 <= f <= 1.0 and res["scored_against"]["tiny_car"] == "annotation (otb)"


def test_single_object_folders_give_one_line_errors(otb, cli, tmp_path):
    d, _, _ = otb
    code, err, _ = cli("track", d, "--variant", "3d", "--runs", "1", "--out", tmp_path / "r")
    assert code == 1 and "no 3D context" in err
    bad = tmp_path / "bad"
    (bad / "img").mkdir(parents=True)
    for p in sorted((d / "img").iterdir())[:3]:
        os.link(p, bad / "img" / p.name)
    (bad / "groundtruth_rect.txt").write_text("10,10,20,20\n10,10,20\n11,10,20,20\n")
    code, err, _ = cli("track", bad, "--variant", "original", "--runs", "1", "--out", tmp_path / "r")
    assert code == 1 and len(err.splitlines()) == 1
    assert "groundtruth_rect.txt: record 2: field 'box': expected 4 numbers" in err
    (bad / "groundtruth_rect.txt").write_text("10,10,20,20\n" * 5)
    code, err, _ = cli("track", bad, "--variant", "original", "--runs", "1", "--out", tmp_path / "r")
    assert code == 1 and "5 boxes but 3 frames" in err
