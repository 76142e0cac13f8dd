"""Hand-made AU-AIR-Track style annotations enter through the manifest and land in the same tracks schema."""

import dataclasses
import json
import shutil

import numpy as np
import pytest

from aatrack_build.pipeline import Pipeline
from aatrack_core import schema
from aatrack_core.errors import InputError


def _truth_csv(layout, path, rows=None):
    """Write the tiny sequence's true boxes as an annotator would: one row per (object, frame), occluded 0/1."""
    of = schema.read_parquet(layout.truth / "object_frames.parquet", "truth_object_frames").to_pydict()
    names = schema.read_parquet(layout.frames, "frames").to_pydict()["image_name"]
    lines = ["track_id,image_name,x,y,w,h,occluded"]
    for o, f, b, v, inside in zip(of["oid"], of["frame"], of["box"], of["visible_fraction"], of["in_image"]):
        if inside >= 0.99 and b[2] >= 4 and b[3] >= 4:
            lines.append(f"{o},{names[f]},{b[0]:.1f},{b[1]:.1f},{b[2]:.1f},{b[3]:.1f},{int(v < 0.9)}")
    lines += rows or []
    path.write_text("\n".join(lines) + "\n")
    return len(lines) - 1


def _pipeline(tiny_build, tmp_path, csv):
    shutil.copytree(tiny_build.layout.dir, tmp_path / "tiny")
    m = tiny_build.manifest
    return Pipeline(dataclasses.replace(m, source=dataclasses.replace(m.source, tracks=csv)), tmp_path)


def test_import_maps_annotations_onto_the_tracks_schema(tiny_build, tmp_path):
    csv = tmp_path / "hand_made.csv"
    n = _truth_csv(tiny_build.layout, csv)
    p = _pipeline(tiny_build, tmp_path, csv)
    res = {s.stage: s.status for s in p.run(until="tracks")}
    assert res["tracks"] == "built" and res["sfm"] == "skipped"  # the annotation file is the tracks stage's input
    tr = schema.read_parquet(p.layout.tracks, "tracks").to_pydict()
    assert len(tr["frame"]) == n and set(tr["source"]) == {"manual"}
    assert any(tr["occluded"]) and all(e == ("manual" if o else "") for o, e in zip(tr["occluded"], tr["evidence"]))
    xy = np.array(tr["ground_xy"])
    assert np.isfinite(xy).all()
    # the tracker reads it like built tracks
    from aatrack_track.sequence import Sequence

    seq = Sequence(p.manifest, tmp_path)
    assert seq.objects() == sorted(set(tr["track_id"]))
    # and the data-quality check accepts it (occlusion flags inside each track's hand-made span)
    p.run_only("check")
    q = {c["check"]: c for c in json.loads(p.layout.quality.read_text())["checks"]}
    assert q["occlusion flags only inside tracks"]["ok"] and q["one row per (track, frame)"]["ok"]
    # and a change in the file reruns the tracks stage only
    csv.write_text(csv.read_text().replace(",0\n", ",1\n", 1))
    res = {s.stage: s.status for s in p.run(until="tracks")}
    assert [k for k, v in res.items() if v == "built"] == ["tracks"]


@pytest.mark.parametrize("row,words", [
    ("3,frame_x.jpg,1,1,10,10,0", ["line", "field 'image_name'", "not a frame of this sequence"]),
    ("3,{name},1,1,10,10,maybe", ["field 'occluded'", "0/1 or true/false"]),
    ("3,{name},470,1,40,10,0", ["field 'x'", "not inside the 480x270 image"]),
    ("3,{name},abc,1,10,10,0", ["field 'x'", "must be a number"]),
])
def test_bad_annotation_rows_are_named(tiny_build, tmp_path, row, words):
    name = schema.read_parquet(tiny_build.layout.frames, "frames").to_pydict()["image_name"][5]
    csv = tmp_path / "bad.csv"
    n = _truth_csv(tiny_build.layout, csv, rows=[row.format(name=name)])
    p = _pipeline(tiny_build, tmp_path, csv)
    with pytest.raises(InputError) as e:
        p.run(until="tracks")
    msg = str(e.value)
    assert "bad.csv" in msg and f"line {n + 1}" in msg
    for w in words:
        assert w in msg, (w, msg)
