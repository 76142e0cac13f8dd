"""The Python API as the README shows it, and `aatrack viz` on the built tiny sequence."""

import json

import cv2
import numpy as np
import pytest

from aatrack_core.dataset import open_sequence


def test_notebook_api_in_a_few_lines(tiny_build):
    s = open_sequence("tiny", root=tiny_build.layout.root)
    assert len(s) == 40
    img = s.frame(20)
    assert img.shape == (270, 480, 3)
    pose = s.pose(20)
    assert pose.registered and np.allclose(pose.R @ pose.R.T, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(-pose.R.T @ pose.t, pose.centre, atol=1e-6)
    rows = s.tracks(frame=20)
    assert rows["frame"] and set(rows["frame"]) == {20}
    # depth at the bottom-centre of a box = distance along the optical axis to the ground under the object
    x, y, w, h = (rows[k][0] for k in ("x", "y", "w", "h"))
    z = s.depth(20, [[x + w / 2, y + h]])
    X = s.ground_point(20, [[x + w / 2, y + h]])
    assert np.isfinite(z[0]) and abs(s.ground.above(X)[0]) < 1e-3  # on the local ground
    zc = (pose.R @ X[0] + pose.t)[2]
    assert z[0] == pytest.approx(zc, rel=1e-6) or z[0] < zc  # ground, or structure in front of it
    one = s.track(rows["track_id"][0])
    assert one["frame"] == sorted(one["frame"]) and set(one["track_id"]) == {rows["track_id"][0]}
    assert s.track_ids() == sorted(set(s.tracks()["track_id"]))
    with pytest.raises(IndexError, match="frames 0..39"):
        s.frame(40)


def test_viz_writes_every_picture_and_says_where(tiny_build, cli):
    code, err, out = cli("viz", "tiny", "--root", tiny_build.layout.root)
    assert code == 0, err
    v = tiny_build.layout.viz
    names = ("detections.jpg", "tracks_preview.jpg", "depth_preview.jpg", "scene.png", "scene.ply",
             "tracks_ground.png", "tracker_3d.mp4")
    for n in names:
        assert f"wrote {v / n}" in out.replace("\n", " ") or str(v / n) in out, n
        assert (v / n).stat().st_size > 1000, n
    for n in ("scene.png", "tracks_ground.png"):
        img = cv2.imread(str(v / n))
        assert img is not None and img.std() > 5  # not blank
    import trimesh

    ply = trimesh.load(str(v / "scene.ply"), process=False)
    assert len(ply.vertices) > 1000
    cap = cv2.VideoCapture(str(v / "tracker_3d.mp4"))
    assert cap.get(cv2.CAP_PROP_FRAME_COUNT) > 3
