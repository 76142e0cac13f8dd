"""Ingest of AU-AIR-format input, and the corpus of bad inputs.

Every bad input must give one line naming the file (and the record and field
where there is one), exit 1, and leave the artifacts of the last good build
untouched.
"""

import json

import pytest

from aatrack_build import ingest
from aatrack_build.pipeline import Pipeline
from aatrack_core import manifest as mf
from aatrack_core import schema
from aatrack_core.fsutil import sha256_file

from ..conftest import SAMPLE


def test_every_record_and_box_of_the_real_sample(tmp_path):
    """The real 80-record AU-AIR sample: every record becomes a frame and every box a detection."""
    data = json.loads((SAMPLE / "annotations.json").read_text())
    man = tmp_path / "sample.toml"
    man.write_text(f'name = "sample"\n[source]\nkind = "auair"\nannotations = "{SAMPLE / "annotations.json"}"\n'
                   f'images = "{SAMPLE / "images"}"\n')
    p = Pipeline(mf.load(str(man)), tmp_path / "build")
    p.run(until="ingest")
    frames = schema.read_parquet(p.layout.frames, "frames").to_pydict()
    dets = schema.read_parquet(p.layout.detections, "detections").to_pydict()
    assert len(frames["frame"]) == len(data["annotations"]) == 80
    assert len(dets["frame"]) == sum(len(r["bbox"]) for r in data["annotations"]) == 335
    # AU-AIR's quirks: altitude in millimetres, 'longtitude', class = index into categories
    rec = {r["image_name"]: r for r in data["annotations"]}
    for i, name in enumerate(frames["image_name"]):
        r = rec[name]
        assert frames["altitude_m"][i] == pytest.approx(r["altitude"] / 1000.0)
        assert frames["longitude"][i] == pytest.approx(r["longtitude"])
    cats = data["categories"]
    names = frames["image_name"]
    got = sorted(zip([names[f] for f in dets["frame"]], dets["x"], dets["y"], dets["w"], dets["h"], dets["class_name"]))
    want = sorted((r["image_name"], b["left"], b["top"], b["width"], b["height"], cats[b["class"]])
                  for r in data["annotations"] for b in r["bbox"])
    assert [(g[0], *map(float, g[1:5]), g[5]) for g in got] == [(w[0], *map(float, w[1:5]), w[5]) for w in want]
    # frames within a video are in time order
    for a, b in zip(range(len(frames["frame"]) - 1), range(1, len(frames["frame"]))):
        if frames["video"][a] == frames["video"][b]:
            assert frames["timestamp_ms"][b] > frames["timestamp_ms"][a]


def _rec(d, i=3):
    return d["annotations"][i]


def _write(s, d):
    s["ann"].write_text(json.dumps(d))


def _bad_json(s):
    s["ann"].write_text(s["ann"].read_text()[:-40])


def _no_annotations(s):
    d = dict(s["data"])
    del d["annotations"]
    _write(s, d)


def _missing_field(s):
    d = s["data"]
    del _rec(d)["altitude"]
    _write(s, d)


def _mistyped_field(s):
    d = s["data"]
    _rec(d)["latitude"] = "56.2"
    _write(s, d)


def _box_outside(s):
    d = s["data"]
    _rec(d)["bbox"][0]["left"] = 1900
    _write(s, d)


def _box_missing_key(s):
    d = s["data"]
    del _rec(d)["bbox"][0]["height"]
    _write(s, d)


def _bad_class(s):
    d = s["data"]
    _rec(d)["bbox"][0]["class"] = 8
    _write(s, d)


def _duplicate_frame(s):
    d = s["data"]
    d["annotations"].append(json.loads(json.dumps(_rec(d, 5))))
    _write(s, d)


def _time_backwards(s):
    d = s["data"]
    _rec(d, 4)["time"]["ms"] = _rec(d, 2)["time"]["ms"] - 1
    _write(s, d)


def _bad_date(s):
    d = s["data"]
    _rec(d)["time"]["month"] = 13
    _write(s, d)


def _bad_name(s):
    d = s["data"]
    _rec(d)["image_name"] = "IMG_0001.jpg"
    _write(s, d)


def _missing_image(s):
    (s["images"] / _rec(s["data"])["image_name"]).unlink()


def _truncated_image(s):
    p = s["images"] / _rec(s["data"])["image_name"]
    p.write_bytes(p.read_bytes()[:5000])


def _not_a_jpeg(s):
    p = s["images"] / _rec(s["data"])["image_name"]
    p.write_bytes(b"this is not an image")


def _size_mismatch(s):
    d = s["data"]
    _rec(d)["image_width"] = 1280.0
    _write(s, d)


def _latitude_range(s):
    d = s["data"]
    _rec(d)["latitude"] = 123.0
    _write(s, d)


def _nan_altitude(s):
    s["ann"].write_text(s["ann"].read_text().replace(f'"altitude": {_rec(s["data"])["altitude"]}', '"altitude": NaN', 1))


def _empty_selection(s):
    d = s["data"]
    d["annotations"] = []
    _write(s, d)


CORPUS = {
    # name: (break it, words the one-line error must contain)
    "malformed JSON": (_bad_json, ["annotations.json", "not valid JSON", "line"]),
    "no annotations key": (_no_annotations, ["annotations.json", "field 'annotations'", "missing"]),
    "missing field": (_missing_field, ["record 3", "field 'altitude'", "missing"]),
    "mistyped field": (_mistyped_field, ["record 3", "field 'latitude'", "must be a number"]),
    "box outside the image": (_box_outside, ["record 3", "bbox", "outside the 1920x1080 image"]),
    "box without height": (_box_missing_key, ["record 3", "height", "missing"]),
    "class not in categories": (_bad_class, ["record 3", "class 8"]),
    "duplicate frame": (_duplicate_frame, ["duplicate frame", "field 'image_name'"]),
    "time going backwards": (_time_backwards, ["time going backwards", "field 'time'"]),
    "impossible date": (_bad_date, ["record 3", "field 'time'", "date"]),
    "not an AU-AIR frame name": (_bad_name, ["record 3", "IMG_0001.jpg", "not an AU-AIR frame name"]),
    "missing image": (_missing_image, ["images/frame_", "image file missing", "record"]),
    "truncated image": (_truncated_image, ["images/frame_", "truncated JPEG"]),
    "not a JPEG": (_not_a_jpeg, ["images/frame_", "not a JPEG"]),
    "image size differs from annotation": (_size_mismatch, ["image is 1920x1080 but the annotation says 1280x1080"]),
    "latitude out of range": (_latitude_range, ["record 3", "field 'latitude'", "outside [-90, 90]"]),
    "altitude not finite": (_nan_altitude, ["record 3", "field 'altitude'", "finite"]),
    "nothing selected": (_empty_selection, ["no record matches"]),
}


@pytest.mark.parametrize("case", list(CORPUS))
def test_bad_input_gets_one_clear_line_and_leaves_earlier_artifacts(case, sample_copy, cli):
    s = sample_copy
    code, _, _ = cli("build", s["manifest"], "--until", "ingest", "--root", s["root"])
    assert code == 0
    layout = Pipeline(mf.load(str(s["manifest"])), s["root"]).layout
    before = {p: sha256_file(p) for p in (layout.frames, layout.detections, layout.ingest_report)}
    s["data"] = json.loads(s["ann"].read_text())
    breaker, words = CORPUS[case]
    breaker(s)
    code, err, _ = cli("build", s["manifest"], "--until", "ingest", "--root", s["root"])
    assert code == 1
    assert err.startswith("Error: ") and len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)
    assert {p: sha256_file(p) for p in before} == before
    assert not layout.stamp("ingest").exists()  # the broken build is not passed off as done
    assert not list(layout.dir.glob(".*.tmp*"))


def test_manifest_pointing_nowhere(tmp_path, cli):
    man = tmp_path / "nowhere.toml"
    man.write_text(f'name = "nowhere"\n[source]\nkind = "auair"\nannotations = "{tmp_path / "missing.json"}"\n'
                   f'images = "{tmp_path}"\n')
    code, err, _ = cli("build", man, "--until", "ingest", "--root", tmp_path / "b")
    assert code == 1 and len(err.splitlines()) == 1
    assert "missing.json" in err and "not found" in err
    man.write_text(f'name = "nowhere"\n[source]\nkind = "auair"\nannotations = "{SAMPLE / "annotations.json"}"\n'
                   f'images = "{tmp_path / "no_images"}"\n')
    code, err, _ = cli("build", man, "--until", "ingest", "--root", tmp_path / "b")
    assert code == 1 and "no_images" in err and "image folder not found" in err


def test_manifest_with_a_typo(tmp_path, cli):
    man = tmp_path / "typo.toml"
    man.write_text('name = "typo"\n[source]\nkind = "synth"\n[stages.sfm]\nmax_featurs = 10\n')
    code, err, _ = cli("build", man, "--until", "sfm", "--root", tmp_path / "b")
    assert code == 1 and len(err.splitlines()) == 1
    assert "typo.toml" in err and "max_featurs" in err


def test_sequence_too_short_to_reconstruct(sample_copy, cli):
    s = sample_copy
    d = json.loads(s["ann"].read_text())
    d["annotations"] = sorted(d["annotations"], key=lambda r: r["image_name"])[:2]
    s["ann"].write_text(json.dumps(d))
    code, err, _ = cli("build", s["manifest"], "--until", "sfm", "--root", s["root"])
    assert code == 1 and len(err.splitlines()) == 1
    assert "frames.parquet" in err and "2 frame(s) is too short to reconstruct" in err
    layout = Pipeline(mf.load(str(s["manifest"])), s["root"]).layout
    assert layout.stamp("ingest").exists() and not layout.stamp("sfm").exists()


def test_selection_by_video_and_frame_range(sample_copy):
    s = sample_copy
    m = mf.load(str(s["manifest"]))
    recs, cats, report = ingest.read(s["ann"], s["images"], m, ingest.Config())
    assert report["frames"] == len(recs) == len(s["data"]["annotations"]) == 10
    assert len(report["videos"]) == 1


def test_a_failing_sequence_does_not_stop_the_next_one(tmp_path, cli):
    man = tmp_path / "nowhere.toml"
    man.write_text(f'name = "nowhere"\n[source]\nkind = "auair"\nannotations = "{tmp_path / "missing.json"}"\n'
                   f'images = "{tmp_path}"\n')
    code, err, _ = cli("build", man, "auair_sample", "--until", "ingest", "--root", tmp_path / "b")
    assert code == 1
    assert "missing.json" in err and "build failed for nowhere" in err
    layout = Pipeline(mf.load("auair_sample"), tmp_path / "b").layout
    assert layout.stamp("ingest").exists()  # built although the sequence before it failed
