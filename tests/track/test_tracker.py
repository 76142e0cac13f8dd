"""Tracker variants and the results table on the tiny built sequence (artifacts only)."""

import json

import numpy as np
import pytest

from aatrack_track.appearance import DCF, DCFParams
from aatrack_track.filters import stratified_resample
from aatrack_track.run import RunConfig, run_all, track_object
from aatrack_track.sequence import Sequence


def _blocky(seed: int) -> np.ndarray:
    """A 300x200 image of random 4-pixel blocks: texture a correlation filter can follow."""
    img = (np.random.default_rng(seed).random((200, 300, 3)) * 255).astype(np.uint8)
    return np.ascontiguousarray(np.repeat(np.repeat(img[::4, ::4], 4, 0), 4, 1)[:200, :300])


def test_dcf_follows_a_shifted_patch():
    img = _blocky(0)
    m = DCF(DCFParams())
    m.init(img, (100, 80, 30, 20))
    shifted = np.roll(img, (6, -9), axis=(0, 1))
    sm = m.score(shifted)
    c = sm.box[:2] + sm.box[2:] / 2
    assert np.allclose(c, [115 - 9, 90 + 6], atol=1.5) and sm.confidence > 0.5
    # the score map's cell -> pixel mapping points at the same place as the box
    i, j = np.unravel_index(np.argmax(sm.scores), sm.scores.shape)
    assert np.allclose(sm.to_pixels(np.array([i, j]))[0], c, atol=sm.cell_px / 2 + 1e-6)


def test_stratified_resampling_keeps_proportions():
    w = np.array([0.5, 0.25, 0.25, 0.0])
    idx = stratified_resample(w, np.random.default_rng(0))
    assert np.bincount(idx, minlength=4).tolist() == [2, 1, 1, 0]


@pytest.mark.parametrize("variant", ["original", "2d", "3d"])
def test_variants_run_on_built_artifacts(tiny_build, variant):
    seq = Sequence(tiny_build.manifest, tiny_build.layout.root)
    tid = seq.objects()[0]
    r = track_object(seq, tid, variant, "dcf", 0)
    obj = seq.object(tid)
    assert len(r["pred"]) == len(obj["frames"]) - 1 and np.isfinite(r["pred"]).all()
    assert (r["conf"] >= 0).all()


def test_results_table_written(tiny_build, tmp_path):
    table = run_all(["tiny"], tiny_build.layout.root, RunConfig(runs=1, workers=1, variants=("original", "3d")),
                    out_dir=tmp_path)
    assert {"original", "3d"} <= set(table["results"]["tiny"])
    for f in ("results.md", "results.csv", "results.json", "f_curves.png", "f_final.png"):
        assert (tmp_path / f).exists()
    j = json.loads((tmp_path / "results.json").read_text())
    r = j["results"]["tiny"]["3d"]["dcf"]
    assert 0 <= r["f_final"] <= 1 and r["objects"] >= 1


def test_a_deterministic_variant_is_tracked_once_and_its_runs_copied(tiny_build):
    seq = Sequence(tiny_build.manifest, tiny_build.layout.root)
    tid = seq.objects()[0]
    a, b = (track_object(seq, tid, "original", "dcf", s) for s in (0, 1))
    assert np.array_equal(a["pred"], b["pred"]) and np.array_equal(a["conf"], b["conf"])  # the seed changes nothing
    table = run_all(["tiny"], tiny_build.layout.root, RunConfig(runs=3, workers=1, variants=("original",)))
    objs = {r["object"] for r in table["per_object"]}
    assert objs
    for o in objs:
        rows = [r for r in table["per_object"] if r["object"] == o]
        assert len(rows) == 3 and len({r["seed"] for r in rows}) == 3 and len({r["f_max"] for r in rows}) == 1
    assert table["results"]["tiny"]["original"]["dcf"]["runs"] == 3


def test_tracker_starts_where_the_whole_object_is_in_view():
    import numpy as np

    from aatrack_track.evaluate import start_index

    boxes = np.array([[0, 50, 30, 20], [5, 50, 30, 20], [10, 50, 30, 20], [20, 50, 30, 20], [30, 50, 30, 20]], float)
    occluded = np.array([False, True, True, False, False])
    # frame 0 touches the border, 1-2 are occluded: start at 3
    assert start_index({"boxes": boxes, "occluded": occluded}, (640, 480)) == 3
    # nothing clear of the border: the first visible frame
    assert start_index({"boxes": boxes * [0, 1, 1, 1], "occluded": occluded}, (640, 480)) == 0
    # never visible: the first frame
    assert start_index({"boxes": boxes, "occluded": np.ones(5, bool)}, (640, 480)) == 0


def test_generated_sequences_are_scored_against_their_truth(tiny_build):
    """G_t of a generated sequence is the generator's truth: every moving vehicle's in-image box, absent below
    90 % visible; the built tracks stay available, and a sequence without truth cannot be asked for it."""
    import pyarrow.parquet as pq

    from aatrack_core.errors import AatrackError

    root = tiny_build.layout.root
    truth = Sequence(tiny_build.manifest, root)
    tracks = Sequence(tiny_build.manifest, root, "tracks")
    assert truth.ground_truth == "truth" and tracks.ground_truth == "tracks"
    of = pq.read_table(tiny_build.layout.truth / "object_frames.parquet").to_pydict()
    objs = pq.read_table(tiny_build.layout.truth / "objects.parquet").to_pydict()
    moving = {o for o, mv in zip(objs["oid"], objs["moving"]) if mv}
    assert truth.objects() == sorted(moving & set(of["oid"]))
    o = truth.objects()[0]
    rows = sorted((f, b, v) for oo, f, b, v in zip(of["oid"], of["frame"], of["box"], of["visible_fraction"]) if oo == o)
    obj = truth.object(o)
    assert obj["frames"].tolist() == [r[0] for r in rows]
    assert np.allclose(obj["boxes"], [r[1] for r in rows])
    assert obj["occluded"].tolist() == [r[2] < 0.9 for r in rows]
    assert tracks.objects() == sorted(set(pq.read_table(tiny_build.layout.tracks).column("track_id").to_pylist()))
    (tiny_build.layout.truth / "object_frames.parquet").rename(tiny_build.layout.truth / "hidden.parquet")
    try:
        assert Sequence(tiny_build.manifest, root).ground_truth == "tracks"
        with pytest.raises(AatrackError, match="only generated sequences have a truth"):
            Sequence(tiny_build.manifest, root, "truth")
    finally:
        (tiny_build.layout.truth / "hidden.parquet").rename(tiny_build.layout.truth / "object_frames.parquet")


def test_score_maps_of_several_areas_at_once_are_each_areas_own():
    rng = np.random.default_rng(2)
    img = (rng.random((200, 300, 3)) * 255).astype(np.uint8)
    m = DCF(DCFParams())
    m.init(img, (100, 80, 30, 20))
    centres, sizes = [np.array([115.0, 90.0]), np.array([60.0, 150.0])], [np.array([30.0, 20.0]), np.array([24.0, 16.0])]
    mask = np.ones((100, 150), np.float32)
    mask[40:60, 20:40] = 0
    for scales in (None, (1.0,)):
        many = m.score_many(img, centres, sizes, [None, mask], scales)
        one = [m.score(img, c, s, mask=k, scales=scales) for c, s, k in zip(centres, sizes, [None, mask])]
        for a, b in zip(many, one):
            assert np.array_equal(a.scores, b.scores) and np.array_equal(a.box, b.box)
    assert m.score(img, centres[0], sizes[0], scales=(1.0,)).box[2:] == pytest.approx(sizes[0])  # no scale step


def test_the_depth_mask_reads_as_the_thresholded_grid():
    from aatrack_track.filters import DepthMask

    rng = np.random.default_rng(3)
    sd = np.where(rng.random((100, 150)) < 0.1, rng.uniform(5, 30, (100, 150)), np.inf).astype(np.float32)
    lazy, dense = DepthMask(sd, 18.0), (sd >= 18.0).astype(np.float32)
    assert np.array_equal(np.asarray(lazy), dense) and np.array_equal(lazy[10:20, 30:50], dense[10:20, 30:50])
    img = (rng.random((200, 300, 3)) * 255).astype(np.uint8)
    m = DCF(DCFParams())
    for c, side in (((150.0, 100.0), 60.0), ((20.0, 30.0), 90.0)):
        assert np.array_equal(m._usable(lazy, img, np.array(c), side), m._usable(dense, img, np.array(c), side))
    # the mask's search area resampled from its crop: the whole mask resampled there
    for c, side in (((150.0, 100.0), 60.0), ((20.0, 30.0), 90.0), ((290.0, 190.0), 50.0), ((-40.0, 100.0), 40.0)):
        whole = m._patch(dense, np.array(c), side, dense.shape[1] / img.shape[1])
        np.testing.assert_allclose(m._mask_patch(lazy, img, np.array(c), side), whole, atol=1e-4)


def test_the_search_sample_shifted_is_the_search_features_moved_to_the_estimate():
    img = _blocky(4)
    m = DCF(DCFParams())
    m.init(img, (100, 80, 30, 20))
    sm = m.score(img, np.array([115.0, 90.0]), np.array([30.0, 20.0]), scales=(1.0,))
    spatial = np.fft.irfft2(sm.sample, s=(m.n, m.n))
    d = np.array([3, -2])  # cells (x, y): the estimate 3 cells right of and 2 above the map's centre
    moved = m._shifted(sm, sm.centre + d * sm.cell_px, sm.cell_px * m.n)
    assert np.allclose(np.fft.irfft2(moved, s=(m.n, m.n)), np.roll(spatial, (-d[1], -d[0]), axis=(1, 2)), atol=1e-4)
    # out of reach (a quarter of the side away, or another scale): the model extracts a patch instead
    assert m._shifted(sm, sm.centre + np.array([0.3 * m.n * sm.cell_px, 0]), sm.cell_px * m.n) is None
    assert m._shifted(sm, sm.centre, 1.1 * sm.cell_px * m.n) is None
    # learning from the shifted sample keeps the filter on the target
    m.update(img, np.array([115.0, 90.0]), np.array([30.0, 20.0]), 1.0, search=sm)
    b = m.score(img).box
    c = b[:2] + b[2:] / 2
    assert np.allclose(c, [115, 90], atol=1.5)
