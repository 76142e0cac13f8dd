"""Inputs in the field's formats: a folder of frames or a video, MOTChallenge / VisDrone detections, a single-object
target, DJI SRT and EXIF flight data, and none; each with its bad-input cases."""

import json
import math
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from aatrack_build import sources
from aatrack_build.pipeline import Pipeline
from aatrack_core import manifest as mf
from aatrack_core import schema
from aatrack_core.errors import ConfigError, InputError
from aatrack_core.formats import read_detection_text

ROOT = Path(__file__).resolve().parents[2]


def _srt_time(t: float) -> str:
    ms = int(round(t * 1000))
    return f"{ms // 3600000:02d}:{ms // 60000 % 60:02d}:{ms // 1000 % 60:02d},{ms % 1000:03d}"


def _write_srt(path: Path, frames: dict, fps: float, old_layout: bool = False) -> None:
    with open(path, "w") as f:
        for k in range(len(frames["frame"])):
            lat, lon, alt = frames["latitude"][k], frames["longitude"][k], frames["altitude_m"][k]
            body = (f"GPS({lon:.7f},{lat:.7f},19) BAROMETER:{alt:.3f}" if old_layout else
                    f'<font size="28">FrameCnt: {k + 1}\n[iso : 100] [focal_len : 24.00] [latitude: {lat:.7f}] '
                    f"[longitude: {lon:.7f}] [rel_alt: {alt:.3f} abs_alt: 112.0] </font>")
            f.write(f"{k + 1}\n{_srt_time(k / fps)} --> {_srt_time((k + 1) / fps)}\n{body}\n\n")


@pytest.fixture(scope="module")
def folder(tiny_build, tmp_path_factory) -> Path:
    """tiny's frames as a MOTChallenge-style folder (img1/000001.jpg ...) with det.txt, gt-style VisDrone text, a
    DJI SRT log and the first object's boxes as a target."""
    d = tmp_path_factory.mktemp("inputs")
    lay = tiny_build.layout
    fr = schema.read_parquet(lay.frames, "frames").to_pydict()
    det = schema.read_parquet(lay.detections, "detections").to_pydict()
    (d / "img1").mkdir()
    for k, n in enumerate(fr["image_name"], start=1):
        shutil.copyfile(lay.images / n, d / "img1" / f"{k:06d}.jpg")
    with open(d / "det.txt", "w") as f:
        for i in range(len(det["frame"])):
            f.write(f"{det['frame'][i] + 1},-1,{det['x'][i]:.2f},{det['y'][i]:.2f},{det['w'][i]:.2f},{det['h'][i]:.2f},"
                    f"0.9,-1,-1,-1\n")
    with open(d / "visdrone.txt", "w") as f:  # the same boxes, as vans, with ids; a region to ignore left out
        for i in range(len(det["frame"])):
            f.write(f"{det['frame'][i] + 1},{i % 7},{det['x'][i]:.0f},{det['y'][i]:.0f},{det['w'][i]:.0f},"
                    f"{det['h'][i]:.0f},1,5,0,0\n")
        f.write("1,-1,0,0,10,10,0,0,0,0\n")
    _write_srt(d / "flight.SRT", fr, 5.0)
    _write_srt(d / "old.SRT", fr, 5.0, old_layout=True)
    first = [i for i in range(len(det["frame"])) if det["frame"][i] < 10][:1]
    lines = ["NaN,NaN,NaN,NaN"] * len(fr["frame"])
    for f_ in range(3, 12):
        lines[f_] = f"{100 + f_},{50 + f_},30,18"
    (d / "groundtruth_rect.txt").write_text("\n".join(lines) + "\n")
    assert first
    return d


def _manifest(tmp: Path, name: str, source: str, extra: str = "") -> mf.Manifest:
    p = tmp / f"{name}.toml"
    p.write_text(f'name = "{name}"\nsample_rate_hz = 5.0\n\n[source]\n{source}\n{extra}')
    return mf.load(str(p))


def test_a_folder_with_mot_detections_and_an_srt_log_reads_as_the_au_air_input(tiny_build, folder, tmp_path):
    m = _manifest(tmp_path, "f", f'kind = "frames"\nimages = "{folder}/img1"\ndetections = "{folder}/det.txt"\n'
                                 f'flight_log = "{folder}/flight.SRT"')
    p = Pipeline(m, tmp_path)
    p.run(until="ingest")
    a = schema.read_parquet(tiny_build.layout.frames, "frames").to_pydict()
    b = schema.read_parquet(p.layout.frames, "frames").to_pydict()
    for k in ("latitude", "longitude"):
        assert np.abs(np.array(a[k]) - np.array(b[k])).max() < 1e-6
    assert np.abs(np.array(a["altitude_m"]) - np.array(b["altitude_m"])).max() < 1e-3
    assert np.allclose(a["time_s"], b["time_s"]) and b["video_frame"] == list(range(1, 41))
    da = schema.read_parquet(tiny_build.layout.detections, "detections").to_pydict()
    db = schema.read_parquet(p.layout.detections, "detections").to_pydict()
    assert db["frame"] == da["frame"] and np.abs(np.array(da["x"]) - np.array(db["x"])).max() < 0.01
    assert set(db["hint_id"]) == {-1}
    rep = json.loads(p.layout.ingest_report.read_text())
    assert rep["camera"] == {"focal_35mm_mm": 24.0, "source": "srt"} and rep["flight"]["frames_with_gps"] == 40


def test_the_older_dji_srt_layout_and_visdrone_ids(folder, tmp_path):
    m = _manifest(tmp_path, "v", f'kind = "frames"\nimages = "{folder}/img1"\ndetections = "{folder}/visdrone.txt"\n'
                                 f'detections_format = "visdrone"\nflight_log = "{folder}/old.SRT"\nfirst_frame = 3\n'
                                 f'stride = 2')
    frames, _ = sources.folder_frames(m)
    assert [f.number for f in frames[:3]] == [3, 5, 7] and frames[1].name == "000005.jpg"
    fl, cam = sources.flight_data(m, frames)
    assert np.isfinite(fl["latitude"]).all() and np.isfinite(fl["altitude_m"]).all() and cam == {}
    d = sources.detections(m, frames, 40)
    assert set(d["class_name"]) == {"Van"} and d["hint_id"].min() >= 0  # the ignored region is left out
    assert all(frames[f].number % 2 == 1 for f in d["frame"])


def test_a_video_is_decoded_once_at_the_target_rate(tiny_build, folder, tmp_path):
    import av
    import cv2

    lay = tiny_build.layout
    names = schema.read_parquet(lay.frames, "frames").to_pydict()["image_name"]
    c = av.open(str(tmp_path / "clip.mp4"), "w")
    s = c.add_stream("mpeg4", rate=10)
    img0 = cv2.imread(str(lay.images / names[0]))
    s.width, s.height, s.pix_fmt, s.bit_rate = img0.shape[1], img0.shape[0], "yuv420p", 8_000_000
    for n in names[:10]:
        img = cv2.imread(str(lay.images / n))
        for _ in range(2):  # 10 fps: every image twice
            for pkt in s.encode(av.VideoFrame.from_ndarray(img, format="bgr24")):
                c.mux(pkt)
    for pkt in s.encode():
        c.mux(pkt)
    c.close()
    (tmp_path / "det.txt").write_text("1,-1,10,10,20,10,1,-1,-1,-1\n2,-1,10,10,20,10,1,-1,-1,-1\n")
    m = _manifest(tmp_path, "vid", f'kind = "video"\nvideo_file = "{tmp_path}/clip.mp4"\ntarget_rate_hz = 5\n'
                                   f'detections = "{tmp_path}/det.txt"')
    p = Pipeline(m, tmp_path)
    p.run(until="ingest")
    fr = schema.read_parquet(p.layout.frames, "frames").to_pydict()
    assert fr["video_frame"] == list(range(1, 21, 2)) and np.allclose(np.diff(fr["time_s"]), 0.2, atol=1e-3)
    assert np.isnan(fr["latitude"]).all()
    got = cv2.imread(str(p.layout.images / fr["image_name"][3]))
    assert np.abs(got.astype(int) - cv2.imread(str(lay.images / names[3])).astype(int)).mean() < 6  # codec loss
    assert schema.read_parquet(p.layout.detections, "detections").to_pydict()["frame"] == [0]  # frame 2 not kept
    bad = _manifest(tmp_path, "vid10", f'kind = "video"\nvideo_file = "{tmp_path}/clip.mp4"')
    with pytest.raises(ConfigError, match=r"kept frames come at 10.00 Hz but sample_rate_hz is 5; set sample_rate_hz"):
        sources.decode_video(bad, tmp_path / "x")


def test_a_target_alone_is_the_detections_and_the_track(folder, tmp_path):
    from aatrack_build.tracks import Config, import_rows, target_rows

    m = _manifest(tmp_path, "t", f'kind = "frames"\nimages = "{folder}/img1"\ntarget = "{folder}/groundtruth_rect.txt"\n'
                                 f'target_class = "Van"')
    frames, total = sources.folder_frames(m)
    d = sources.detections(m, frames, total)
    assert list(d["frame"]) == list(range(3, 12)) and set(d["class_name"]) == {"Van"}
    fr = {"image_name": [f.name for f in frames], "video_frame": [f.number for f in frames],
          "width": [frames[0].width] * 40, "height": [frames[0].height] * 40, "frame": list(range(40))}
    cams = type("C", (), {"ok": np.zeros(40, bool)})()
    rows = import_rows(Path(m.source.target), target_rows(m, fr), fr, cams, Config())
    assert rows["frame"] == list(range(3, 12)) and set(rows["track_id"]) == {1} and set(rows["class_id"]) == {3}


def _jpeg_with_exif(src: Path, dst: Path, lat: float, lon: float, rel_alt: float, f35: int) -> None:
    """A copy of a JPEG with an EXIF block (GPS and 35 mm focal length) and DJI's XMP relative altitude."""
    def rat(v):
        return struct.pack(">II", int(round(v * 10000)), 10000)

    def dms(v):
        d = int(v)
        mnt = int((v - d) * 60)
        return rat(d) + rat(mnt) + rat(((v - d) * 60 - mnt) * 60)

    def ifd(entries, base, nxt=0):
        """entries: (tag, type, count, payload bytes); payload over 4 bytes goes after the table."""
        head = struct.pack(">H", len(entries))
        data = b""
        off = base + 2 + 12 * len(entries) + 4
        for tag, typ, cnt, pay in entries:
            if len(pay) <= 4:
                head += struct.pack(">HHI", tag, typ, cnt) + pay.ljust(4, b"\0")
            else:
                head += struct.pack(">HHII", tag, typ, cnt, off + len(data))
                data += pay
        return head + struct.pack(">I", nxt) + data

    exif_off = 8 + 2 + 12 * 2 + 4
    exif = ifd([(0xA405, 3, 1, struct.pack(">H", f35))], exif_off)
    gps_off = exif_off + len(exif)
    gps = ifd([(1, 2, 2, b"N\0"), (2, 5, 3, dms(lat)), (3, 2, 2, b"E\0"), (4, 5, 3, dms(lon))], gps_off)
    ifd0 = ifd([(0x8769, 4, 1, struct.pack(">I", exif_off)), (0x8825, 4, 1, struct.pack(">I", gps_off))], 8)
    tiff = b"MM\0*" + struct.pack(">I", 8) + ifd0 + exif + gps
    app1 = b"Exif\0\0" + tiff
    xmp = (b"http://ns.adobe.com/xap/1.0/\0<x:xmpmeta><rdf:Description drone-dji:RelativeAltitude=\"+%.2f\"/>"
           b"</x:xmpmeta>" % rel_alt)
    data = src.read_bytes()
    seg = lambda body: b"\xff\xe1" + struct.pack(">H", len(body) + 2) + body
    dst.write_bytes(data[:2] + seg(app1) + seg(xmp) + data[2:])


def test_exif_gps_relative_altitude_and_focal_length(folder, tmp_path):
    (tmp_path / "img").mkdir()
    for k in range(1, 4):
        _jpeg_with_exif(folder / "img1" / f"{k:06d}.jpg", tmp_path / "img" / f"DJI_{k:04d}.JPG",
                        56.2 + k * 1e-4, 10.1 + k * 1e-4, 30.0 + k, 24)
    m = _manifest(tmp_path, "e", f'kind = "frames"\nimages = "{tmp_path}/img"\nflight_log = "exif"')
    frames, _ = sources.folder_frames(m)
    fl, cam = sources.flight_data(m, frames)
    assert np.allclose(fl["latitude"], 56.2 + np.arange(1, 4) * 1e-4, atol=1e-6)
    assert np.allclose(fl["longitude"], 10.1 + np.arange(1, 4) * 1e-4, atol=1e-6)
    assert np.allclose(fl["altitude_m"], [31, 32, 33]) and cam == {"focal_35mm_mm": 24.0, "source": "exif"}
    # 24 mm equivalent on a 16:9 frame: the width takes 36 * 16 / hypot(16, 9) / ... of the 43.3 mm diagonal
    assert sources.hfov_from_35mm(24, 1920, 1080) == pytest.approx(
        math.degrees(2 * math.atan(math.hypot(36, 24) * 16 / math.hypot(16, 9) / 48)))


@pytest.mark.parametrize("text,fmt,msg", [
    ("1,-1,10,10,5,5,0.9,-1,-1,-1\n2,-1,abc,10,5,5,1,-1,-1,-1\n", "mot", "record line 2: field 'x': not a number: 'abc'"),
    ("0,-1,10,10,5,5,1,-1,-1,-1\n", "mot", "record line 1: field 'frame': frame must be a whole number >= 1"),
    ("3,-1,10,10,0,5,1,-1,-1,-1\n", "mot", "record line 1: field 'w': box width and height must be > 0"),
    ("3,1,10,10\n", "visdrone", "record line 1: field 'frame': expected at least 6"),
])
def test_bad_detection_lines_name_the_file_line_and_field(tmp_path, text, fmt, msg):
    (tmp_path / "d.txt").write_text(text)
    with pytest.raises(InputError) as e:
        read_detection_text(tmp_path / "d.txt", fmt)
    assert str(e.value).startswith(str(tmp_path / "d.txt")) and msg in str(e.value) and "\n" not in str(e.value)


def test_bad_inputs_end_the_build_with_one_line_and_publish_nothing(folder, tmp_path):
    (tmp_path / "late.txt").write_text("1,-1,10,10,5,5,1,-1,-1,-1\n41,-1,10,10,5,5,1,-1,-1,-1\n")
    (tmp_path / "bad.SRT").write_text("1\n00:00:00,000 --> 00:00:00,200\n[latitude: 123.4] [longitude: 10.0]\n\n")
    (tmp_path / "other.txt").write_text("1,-1,10,10,5,5,1,-1,-1,-1\n")
    cases = [
        (f'detections = "{tmp_path}/late.txt"\ndetections_format = "mot"', "late.txt: record line 2: field 'frame': "
                                                                          "frame 41 is past the input's last frame 40"),
        (f'flight_log = "{tmp_path}/bad.SRT"', "bad.SRT: record cue at 0.000 s: field 'latitude': latitude 123.4 outside"),
        (f'detections = "{tmp_path}/other.txt"', "other.txt: field 'detections_format': cannot tell the format"),
        (f'flight_log = "{tmp_path}/missing.SRT"', "missing.SRT: flight log not found"),
    ]
    for k, (extra, msg) in enumerate(cases):
        m = _manifest(tmp_path, f"b{k}", f'kind = "frames"\nimages = "{folder}/img1"\n{extra}')
        r = subprocess.run([sys.executable, "-m", "aatrack_build.cli", "build", str(m.path), "--root", str(tmp_path),
                            "--until", "ingest"], cwd=ROOT, capture_output=True, text=True)
        assert r.returncode != 0 and msg in r.stderr, r.stderr
        err = [ln for ln in r.stderr.splitlines() if ln.startswith("Error")]
        assert len(err) == 1 and not (tmp_path / f"b{k}" / "frames.parquet").exists()
    with pytest.raises(ConfigError, match="'video_file' is required for kind = 'video'"):
        _manifest(tmp_path, "nv", 'kind = "video"')
    with pytest.raises(ConfigError, match="flight_log = 'exif' needs kind = 'frames'"):
        _manifest(tmp_path, "ev", f'kind = "video"\nvideo_file = "{tmp_path}/x.mp4"\nflight_log = "exif"')
    with pytest.raises(ConfigError, match="'target' is for kind = 'frames' or 'video'"):
        _manifest(tmp_path, "ta", f'kind = "auair"\nannotations = "a.json"\nimages = "i"\ntarget = "t.txt"')


def test_without_flight_data_the_vehicles_give_the_scale(tiny_build, folder, tmp_path):
    """tiny's frames with its detections and no flight log build through the cloud stage, which sets the scale (the
    stages after it read the poses and the ground, never the flight data); the scale from the vehicles' sizes lands
    within 5 % of the altitude's (tiny's altitude scale errs by 0.04 % against its truth; measured: -2.3 %)."""
    m = _manifest(tmp_path, "nf", f'kind = "frames"\nimages = "{folder}/img1"\ndetections = "{folder}/det.txt"',
                  "\n[stages.sfm]\nfirst_octave = -1\nthreads = 1\n")
    p = Pipeline(m, tmp_path)
    p.run(until="cloud")
    g = json.loads(p.layout.ground_plane.read_text())
    ref = json.loads(tiny_build.layout.ground_plane.read_text())
    assert g["scale_source"] == "vehicles" and g["geo_reference"] is None and math.isnan(g["scale_altitude"])
    assert abs(g["scale"] / ref["scale"] - 1) < 0.05 and g["scale_vehicles"]["boxes"] >= 30
    assert json.loads(p.layout.sfm.joinpath("report.json").read_text())["focal_prior_source"] == "default"
