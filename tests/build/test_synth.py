"""The generated AU-AIR-format sequence: format, truth, consistency of the flight log, and a resumable, reproducible render."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from aatrack_build.pipeline import Pipeline
from aatrack_core import schema
from aatrack_core.fsutil import sha256_file

ROOT = Path(__file__).resolve().parents[2]


def test_output_is_in_auair_format_with_its_quirks(tiny_build):
    lay = tiny_build.layout
    data = json.loads(lay.annotations.read_text())
    assert set(data) >= {"annotations", "categories"}
    r = data["annotations"][0]
    for k in ("image_name", "time", "longtitude", "latitude", "altitude", "linear_x", "angle_psi", "bbox"):
        assert k in r, k
    assert set(r["time"]) == {"year", "month", "day", "hour", "min", "sec", "ms"}
    assert len(data["annotations"]) == 40
    assert all(isinstance(b["class"], int) and 0 <= b["class"] < len(data["categories"]) for a in data["annotations"]
               for b in a["bbox"])


def test_flight_log_agrees_with_the_true_camera(tiny_build):
    lay = tiny_build.layout
    frames = schema.read_parquet(lay.frames, "frames").to_pydict()
    truth = schema.read_parquet(lay.truth / "poses.parquet", "truth_poses").to_pydict()
    C = np.array(truth["centre"])
    alt = np.array(frames["altitude_m"])
    # barometer noise 0.15 m around the true height above the ground (z = 0)
    assert np.abs(alt - C[:, 2]).max() < 1.0 and np.abs(np.median(alt - C[:, 2])) < 0.3
    # GPS: metres from the first fix (about 1 m correlated noise)
    lat, lon = np.array(frames["latitude"]), np.array(frames["longitude"])
    north = (lat - lat[0]) * 111_320.0
    east = (lon - lon[0]) * 111_320.0 * np.cos(np.deg2rad(lat[0]))
    d_gps = np.hypot(north, east)
    d_true = np.linalg.norm(C[:, :2] - C[0, :2], axis=1)
    assert np.abs(d_gps - d_true).max() < 4.0


def test_truth_has_a_fully_hidden_moving_object_detected_elsewhere(tiny_build):
    lay = tiny_build.layout
    of = schema.read_parquet(lay.truth / "object_frames.parquet", "truth_object_frames").to_pydict()
    ob = schema.read_parquet(lay.truth / "objects.parquet", "truth_objects").to_pydict()
    moving = {o for o, m in zip(ob["oid"], ob["moving"]) if m}
    hidden = {o for o, v, inside in zip(of["oid"], of["visible_fraction"], of["in_image"]) if v == 0 and inside >= 1}
    seen = {o for o, d in zip(of["oid"], of["detected"]) if d}
    assert moving & hidden & seen


def test_killed_render_resumes_to_the_same_bytes(tiny_build, tmp_path):
    """SIGKILL in the middle of rendering, run again: the output is byte-identical to the uninterrupted build."""
    env = {**os.environ, "AATRACK_QUIET": "1"}
    cmd = [sys.executable, "-m", "aatrack_build.cli", "build", "tiny", "--root", str(tmp_path), "--until", "synth"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    work = tmp_path / "tiny" / ".work" / "synth"
    t0 = time.time()
    while len(list(work.glob("0*.json"))) < 10:
        assert proc.poll() is None and time.time() - t0 < 300
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the renderer's worker processes too
    proc.wait(30)
    p = Pipeline(tiny_build.manifest, tmp_path)
    assert p.state("synth").status == "missing"
    done_before = len(list(work.glob("0*.json")))
    assert 10 <= done_before < 40
    p.run(until="synth")
    ref = tiny_build.layout
    for sub in ("source", "truth"):
        a = sorted(f.relative_to(ref.dir) for f in (ref.dir / sub).rglob("*") if f.is_file())
        b = sorted(f.relative_to(p.layout.dir) for f in (p.layout.dir / sub).rglob("*") if f.is_file())
        assert a == b
        diff = [f for f in a if sha256_file(ref.dir / f) != sha256_file(p.layout.dir / f)]
        assert diff == [], diff[:5]


def test_the_sensor_noise_is_numpy_s_normal_draw_for_draw():
    """The renderer draws its noise as standard normals scaled in its own buffers (on a second thread); the
    frames stay the same only while NumPy's normal(0, s) is 0 + s * standard_normal() draw for draw, and the
    generator goes on from the same state (the detections' jitter and misses are drawn next)."""
    from aatrack_build.synth import render

    shape = (37, 53, 3)
    for sigma in (2.0, 0.7, 0.0):
        a, b = np.random.default_rng([7, 2, 3]), np.random.default_rng([7, 2, 3])
        want = a.normal(0, sigma, shape).astype(np.float32)
        got = render.sensor_noise(b, sigma, np.empty(shape), np.empty(shape, np.float32))
        assert got.tobytes() == want.tobytes(), sigma
        assert a.random() == b.random(), sigma


def test_the_renderer_s_products_are_the_same_on_one_blas_thread():
    """The renderer holds NumPy's BLAS to one thread while it renders; its products (a frame's rays times the
    rotation, the normals times the sun) must not change for it, and the thread count comes back afterwards."""
    from threadpoolctl import threadpool_info

    from aatrack_core.threads import OneBlasThread

    def blas_threads():
        return sorted({lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"})

    rng = np.random.default_rng(5)
    rays = rng.normal(size=(1920 * 1080, 3)).astype(np.float32)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0].astype(np.float32)
    sun = np.array([0.45, -0.35, 0.82], np.float32)
    before = blas_threads()
    want = (rays @ R).tobytes(), (rays @ sun).tobytes()
    with OneBlasThread():
        assert blas_threads() == [1]
        got = (rays @ R).tobytes(), (rays @ sun).tobytes()
    assert blas_threads() == before
    assert got == want


def test_vehicles_are_cast_only_where_they_can_be_seen_and_the_image_is_the_same():
    """The renderer casts the vehicles' rays only inside their projected boxes; with cars in view, beside it,
    behind the camera and across its plane, the frame equals the one cast on every pixel, byte for byte."""
    import dataclasses

    from aatrack_build import synth
    from aatrack_build.synth import render

    cfg = dataclasses.replace(synth.Config(), frames=2, width=320, height=180)
    world = synth.World(cfg)
    r = render.Renderer(world.K, cfg.width, cfg.height, world.texture(), cfg.scene_extent_m, cfg.texture_res_m,
                        world.trees, world.buildings, 4 * cfg.scene_extent_m, world.detail)
    R, t = world.flight.R[0], world.flight.t[0]
    C = -R.T @ t
    ahead = R[2]  # the optical axis in the world
    ground_ahead = C - ahead * C[2] / ahead[2]  # where it meets the ground
    dims = (4.5, 1.8, 1.5)
    cars_in_view = [(1, dims, np.array([0.8, 0.1, 0.1]), *ground_ahead[:2], 0.3),
                    (2, dims, np.array([0.1, 0.1, 0.8]), ground_ahead[0] + 300, ground_ahead[1], 0.0)]
    behind = C - 40 * np.r_[ahead[:2], 0]
    scenes = {"in view and beside": cars_in_view, "one behind the camera": cars_in_view + [(3, dims, np.ones(3), *behind[:2], 0.0)]}
    for name, cars in scenes.items():
        fast = r.render(R, t, cars, np.random.default_rng(1), 2.0)
        sub = r._rays_near(R, t, r.vehicles_scene(cars)[2])
        assert 0 < len(sub) < cfg.width * cfg.height / 4, name  # the subset is what is cast
        full = render.Renderer._rays_near
        try:
            render.Renderer._rays_near = lambda self, R, t, V: np.arange(self.h * self.w)
            every = r.render(R, t, cars, np.random.default_rng(1), 2.0)
        finally:
            render.Renderer._rays_near = full
        assert (every[2] == 0).any(), name  # the car in view is seen
        for a, b in zip(fast, every):
            assert a.tobytes() == b.tobytes(), name
    # a vehicle across the camera's plane (which meets the ground s metres along the view's heading): every
    # pixel is cast
    h = ahead[:2] / np.linalg.norm(ahead[:2])
    s = C[2] * ahead[2] / np.linalg.norm(ahead[:2])
    across = (4, (40.0, 2.0, 2.0), np.ones(3), *(C[:2] + s * h), float(np.arctan2(h[1], h[0])))
    V = r.vehicles_scene([across])[2]
    assert len(r._rays_near(R, t, V)) == cfg.width * cfg.height
