"""`aatrack check` on the freshly built tiny sequence, and on deliberately damaged copies of it."""

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from aatrack_core import schema


@pytest.fixture
def damaged(tiny_build, tmp_path):
    """A copy of the built tiny sequence under tmp_path (the root to pass to --root)."""
    shutil.copytree(tiny_build.layout.dir, tmp_path / "tiny")
    return tmp_path


def test_fresh_build_passes_and_says_what_it_checked(tiny_build, cli):
    q = json.loads(tiny_build.layout.quality.read_text())
    assert q["passed"]
    names = {c["check"] for c in q["checks"]}
    for need in ("a pose row per frame", "registered fraction", "mean reprojection error px", "plane inlier ratio",
                 "depth for every registered frame", "depth maps readable and of the indexed size",
                 "depth coverage (worst frame)", "one row per (track, frame)", "track boxes inside the image",
                 "detection boxes inside the image", "occlusion flags only inside tracks", "frames match manifest",
                 "stamp sfm matches its files", "truth: camera error after Sim(3), % of path", "truth: idf1"):
        assert need in names, need
    for art in ("frames.parquet", "detections.parquet", "poses.parquet", "sfm/poses_sfm.parquet", "points.parquet",
                "tracks.parquet", "depth/depth_index.parquet", "ground_plane.json"):
        assert f"schema:{art}" in names, art
    text = (tiny_build.layout.dir / "quality.txt").read_text()
    assert text.startswith("tiny: PASSED")
    code, err, out = cli("check", "tiny", "--root", tiny_build.layout.root)
    assert code == 0 and "quality.json" in out


def _fails(cli, root, *words):
    code, err, _ = cli("check", "tiny", "--root", root)
    assert code == 1, err
    assert err.startswith("Error: tiny: ") and len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)
    q = json.loads((root / "tiny" / "quality.json").read_text())
    assert not q["passed"]
    return q


def test_truncated_parquet_fails_the_check(damaged, cli):
    p = damaged / "tiny" / "tracks.parquet"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    q = _fails(cli, damaged, "schema:tracks.parquet", "stamp tracks matches its files")
    bad = [c for c in q["checks"] if c["check"] == "schema:tracks.parquet"][0]
    assert "tracks.parquet" in bad["value"]


def test_depth_map_of_the_wrong_size_fails_the_check(damaged, cli):
    d = damaged / "tiny" / "depth"
    f = sorted(d.glob("*.npz"))[3]
    with np.load(f) as z:
        arrays = dict(z)
    arrays["depth"] = arrays["depth"][:-2]
    np.savez_compressed(f, **arrays)
    q = _fails(cli, damaged, "depth maps readable and of the indexed size = 1")
    bad = [c for c in q["checks"] if c["check"] == "depth maps readable and of the indexed size"][0]
    assert f.name in bad["detail"]


def test_a_local_ground_wholly_off_its_plane_fails_the_check(damaged, cli):
    """A hover's bent model (sweep_5522: its focal length fixed at the nominal, 1.5 % off) had its height field
    2.15-2.30 m under the plane it was levelled on, with the plane's inliers within 1 m: the two fits disagree."""
    p = damaged / "tiny" / "ground_plane.json"
    g = json.loads(p.read_text())
    assert g["ground_relief_m"][0] <= 0 <= g["ground_relief_m"][1]  # as built: the field straddles its plane
    g.update(ground_relief_m=[-2.30, -2.15], ransac_threshold_m=1.0)
    p.write_text(json.dumps(g))
    q = _fails(cli, damaged, "local ground off its plane m = 2.15")
    bad = [c for c in q["checks"] if c["check"] == "local ground off its plane m"][0]
    assert bad["limit"] == 1.0 and "-2.30 to -2.15" in bad["detail"]


def test_track_row_outside_the_image_fails_the_check(damaged, cli):
    p = damaged / "tiny" / "tracks.parquet"
    t = pq.read_table(p).to_pydict()
    t["x"][5] = 10_000.0
    schema.write_parquet(t, "tracks", p)
    _fails(cli, damaged, "track boxes inside the image = 1 (limit 0)")


def test_check_of_nothing_built(tmp_path, cli):
    code, err, _ = cli("check", "tiny", "--root", tmp_path)
    assert code == 1 and "nothing is built for tiny" in err and "aatrack build tiny" in err


def test_the_truth_breakdown_says_where_a_dropped_track_went(damaged):
    """quality.tracks's "why": a moving track removed from tracks.parquet shows up as a missed object whose
    detections are in no kept track, and its boxes are counted as boxes in no track."""
    from aatrack_build import quality
    from aatrack_core.layout import Layout

    lay = Layout(damaged, "tiny")
    before = quality.tracks(lay)
    tr = pq.read_table(lay.tracks)
    tid = tr.column("track_id").to_pylist()
    gone = max(set(tid), key=tid.count)
    keep = [t != gone for t in tid]
    pq.write_table(tr.filter(keep), lay.tracks)
    after = quality.tracks(lay)
    w0, w1 = before["why"], after["why"]
    assert before["moving_recall"] == 1.0 and not w0["missed_moving"]
    (miss,) = w1["missed_moving"]
    assert miss["reason"].startswith("its detections are in no kept track") and miss["detections"] >= 5
    assert miss["moved_m"] > 2.0  # a moving object of the truth: it drove while detected
    dropped = sum(1 for t, s in zip(tid, tr.column("source").to_pylist()) if t == gone and s == "detected")
    assert w1["moving_boxes_in_no_track"] - w0["moving_boxes_in_no_track"] == dropped
    assert w1["moving_boxes"] == w0["moving_boxes"]


def test_a_track_holding_two_objects_is_named_in_the_truth_breakdown(damaged):
    """quality.tracks's "why" lists each track that holds another object's boxes: two tracks of tiny of different
    objects, seen in disjoint frames, relabelled as one, show up as the first's track holding the second object's
    detected boxes, between that object's first and last frames there."""
    from collections import Counter

    from aatrack_build import quality
    from aatrack_core.layout import Layout

    lay = Layout(damaged, "tiny")
    tr = pq.read_table(lay.tracks).to_pydict()
    det = pq.read_table(lay.detections).to_pydict()
    of = pq.read_table(lay.truth / "object_frames.parquet").to_pydict()
    det_oid = quality.detection_objects(of, det)
    rows = {}
    for t, f, src, d in zip(tr["track_id"], tr["frame"], tr["source"], tr["det_id"]):
        rows.setdefault(t, []).append((f, det_oid[d] if src == "detected" else "-"))
    own = {t: Counter(o for _, o in r if o != "-").most_common(1)[0][0] for t, r in rows.items()}
    a, b = next((a, b) for a in sorted(rows) for b in sorted(rows) if own[a] != own[b]  # a keeps its majority
                and sum(o == own[a] for _, o in rows[a]) > len(rows[b])
                and not {f for f, _ in rows[a]} & {f for f, _ in rows[b]})
    tr["track_id"] = [a if t == b else t for t in tr["track_id"]]
    schema.write_parquet(tr, "tracks", lay.tracks)
    merges = quality.tracks(lay)["why"]["merges"]
    (m,) = [x for x in merges if x["track"] == a and x["other"] == own[b]]
    got = [f for f, o in rows[b] if o == own[b]]
    assert m["boxes"] == len(got) >= 5 and m["frames"] == [min(got), max(got)] and m["object"] == own[a], m
    assert f"track {a} (object {own[a]}" in quality.merges_text(merges)


def test_a_split_identity_names_the_stitching_rule_that_refused_the_join(damaged, cli):
    """The check's "why" for a missed IDF1 (quality.identity_splits): built with stitching allowed no gap, the tiny
    object hidden for 3.4 s comes apart into two tracks, IDF1 falls, and the split between its tracklets names the
    rule "gap" in quality.json and in the IDF1 check's line; with the stage's config it is one track, no split."""
    from pathlib import Path

    from aatrack_build import quality, tracks
    from aatrack_core import manifest as mf
    from aatrack_core.layout import Layout

    lay, m = Layout(damaged, "tiny"), mf.load("tiny")
    whole = {(w["oid"], tuple(w["frames"])) for w in quality.identity_splits(lay, m, tracks.Config())}
    idf1 = json.loads(lay.quality.read_text())["truth"]["tracks"]["idf1"]
    man = damaged / "tiny.toml"
    man.write_text(Path(m.path).read_text() + "\n[stages.tracks]\nstitch_max_s = 0.0\nstitch_standing_any_gap = false\n"
                   "stitch_hidden_any_gap = false\n")
    code, err, _ = cli("build", man, "--root", damaged)
    assert code == 0, err
    q = json.loads(lay.quality.read_text())
    k = q["truth"]["tracks"]
    assert k["idf1"] < idf1
    new = [x for x in k["why"]["splits"] if (x["oid"], tuple(x["frames"])) not in whole]
    assert new and all(x["rule"] == "gap" for x in new), k["why"]["splits"]
    long = max(new, key=lambda x: x["hidden_s"])
    assert long["hidden_s"] > 1.0 and min(long["boxes"]) >= 5 and long["tracks"][0] != long["tracks"][1]
    line = [c for c in q["checks"] if c["check"] == "truth: idf1"][0]["detail"]
    assert f"object {long['oid']} frames {long['frames'][0]}-{long['frames'][1]}" in line and "gap" in line


def test_identity_metrics_are_trackeval_s_on_a_split_track():
    """One object seen in ten frames, its track split in two halves: IDF1 = 2 * 5 / (10 + 10) = 0.5; every box
    detected and every association right half the time: HOTA = sqrt(DetA 1 * AssA 0.5)."""
    from aatrack_build.quality import identity_metrics

    det = {"frame": list(range(10)), "x": [10.0 * f for f in range(10)], "y": [5.0] * 10, "w": [20.0] * 10,
           "h": [10.0] * 10}
    tr = {"track_id": [0] * 5 + [1] * 5, "frame": list(range(10)), "source": ["detected"] * 10,
          "x": det["x"], "y": det["y"], "w": det["w"], "h": det["h"]}
    m = identity_metrics(tr, det, [7] * 10, {7: 0})
    assert m["idf1"] == pytest.approx(0.5)
    assert m["hota"] == pytest.approx(0.5 ** 0.5)
    whole = dict(tr, track_id=[0] * 10)
    assert identity_metrics(whole, det, [7] * 10, {7: 0}) == pytest.approx({"idf1": 1.0, "hota": 1.0})


def test_the_plane_check_is_relative_to_the_range_along_the_view():
    """The ground seen 53 degrees below the horizon from 50 m lies 50 / sin 53 = 62.6 m along the optical axis; a
    camera at the horizon counts as looking down from its height."""
    from aatrack_build.check import ground_range
    from aatrack_core.geometry import rotmat_to_qvec

    def q(pitch_deg):  # world -> camera, looking north and pitch_deg below the horizon (ground frame, z up)
        t = np.radians(pitch_deg)
        z = np.array([0.0, np.cos(t), -np.sin(t)])
        x = np.array([1.0, 0.0, 0.0])
        return rotmat_to_qvec(np.array([x, np.cross(z, x), z]))

    po = {"registered": [True, True, True], "centre": [[0, 0, 50.0]] * 3, "qvec": [q(53), q(53), q(90)]}
    assert ground_range(po) == pytest.approx(50 / np.sin(np.radians(53)))
    assert ground_range({**po, "qvec": [q(0)] * 3}) == pytest.approx(50.0)


def test_depth_coverage_counts_the_cells_that_see_the_ground_within_range():
    """A camera 50 m up looking 20 degrees below the horizon sees the sky above it and ground out to the horizon:
    the cells the coverage counts are those whose ground lies nearer than the range along the optical axis (the
    depth stage's z-depth), so a row's cells are in where 50 / sin(depression) * cos(off-axis angle) is under it,
    all across the row for a level camera (the grid's rows are 4 px apart here)."""
    from aatrack_build.check import ground_cells
    from aatrack_core.geometry import rotmat_to_qvec

    def pose(R, C):
        return {"qvec": [rotmat_to_qvec(R)], "tvec": [-R @ np.asarray(C)], "centre": [C],
                "fx": [500.0], "fy": [500.0], "cx": [320.0], "cy": [180.0]}

    t = np.radians(20.0)
    z = np.array([0.0, np.cos(t), -np.sin(t)])
    x = np.array([1.0, 0.0, 0.0])
    cells = ground_cells(pose(np.array([x, np.cross(z, x), z]), [0.0, 0.0, 50.0]), 0, (90, 160), 4, 400.0)
    v = np.arange(90) * 4 + 2.0
    off = np.arctan((v - 180.0) / 500.0)  # each row's ray below the optical axis
    depression = t + off
    want = (depression > 0) & (50.0 / np.sin(np.clip(depression, 1e-9, None)) * np.cos(off) < 400.0)
    assert 0 < want.sum() < 90 and (cells == want[:, None]).all()
    down = np.array([x, [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    assert ground_cells(pose(down, [5.0, -3.0, 50.0]), 0, (90, 160), 4, 400.0).all()
    assert not ground_cells(pose(down, [5.0, -3.0, 500.0]), 0, (90, 160), 4, 400.0).any()  # all beyond the range


def test_the_why_of_a_fragmented_object_counts_its_pieces_and_the_time_between():
    """An object seen in two runs of boxes 4.6 s apart: linking bridges 1 s, stitching 6 s, a track keeps 5 boxes."""
    from aatrack_build.quality import _pieces

    t = np.array([0.0, 0.2, 0.4, 5.0, 5.2])
    assert _pieces(t, 1.0, 6.0, 5) == ("2 pieces, the longest 3 boxes (tracks keep 5 or more), unseen for up to "
                                       "4.6 s between them (stitching bridges 6 s)")
    assert _pieces(t[:3], 1.0, 6.0, 5).startswith("one piece of 3 boxes")
    assert _pieces(np.array([0.0, 1.0, 2.0]), 1.0, 6.0, 5).startswith("one piece of 3 boxes")  # 1 s is bridged
