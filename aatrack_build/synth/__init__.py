"""Stage ``synth``: render a deterministic AU-AIR-format sequence with full ground truth.

Writes ``source/`` (frames + annotations.json, exactly AU-AIR's format and
quirks) and ``truth/`` (intrinsics, poses, depth, object identities,
trajectories, true boxes and visible fractions). No build stage reads truth/.
Frames are rendered into the stage's work folder and reused if the build is
killed and rerun with the same config; source/ and truth/ are published only
when complete.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import multiprocessing as mp
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from aatrack_core import schema
from aatrack_core.fsutil import atomic_write_text, publish, remove
from aatrack_core.geometry import intrinsics_matrix, rotmat_to_qvec
from aatrack_core.layout import Layout
from aatrack_core.ui import info, progress

CODE = ("aatrack_build.synth.scene", "aatrack_build.synth.families", "aatrack_build.synth.traffic", "aatrack_build.synth.camera",
        "aatrack_build.synth.render", "aatrack_build.synth.pictures", "aatrack_core.geometry")

from aatrack_core.vehicles import CATEGORIES


@dataclass(frozen=True)
class Config:
    seed: int = 0
    """Everything random derives from this seed: same manifest, same bytes."""
    variant: str = "fixed"
    """'fixed': the scene, flight and camera as the fields below say; 'random': ``draw(seed)`` picks the scene
    family, the flight, altitude, pitch, field of view and its error, densities and traffic (those fields of
    the manifest are then ignored; frames, size and the rest are kept)."""
    scene: str = "roundabout"
    """Scene family: roundabout, crossroads, t_junction, straight (a road with tree rows and verges) or parking
    (a lot beside a road)."""
    flight: str = "orbit"
    """orbit (round the scene's centre, looking at it), forward (a straight pass), hover (with drift) or
    lawnmower (a survey)."""
    pitch_deg: float = 60.0
    """Camera pitch below the horizon for forward, hover and lawnmower flights (90: straight down)."""
    speed_mps: float = 3.0
    """Ground speed of forward and lawnmower flights."""
    heading_deg: float = 0.0
    """Heading of forward and lawnmower flights and the first heading of a hover, from east towards north ..."""
    follow_road: bool = False
    """... or, when true, from the direction of the scene's first road (a pass along the road)."""
    offset_m: float = 0.0
    """Forward: the pass's distance to one side of the scene's centre; hover: how far from it the view may
    centre."""
    spacing_m: float = 25.0
    """Lawnmower: distance between the legs."""
    focal_error: float = 0.0
    """The rendered camera's focal length differs from the nominal one (``hfov_deg``) by this fraction: the
    builder knows only the nominal field of view, as a user knows the lens's specification."""
    tree_density: float = 1.0
    """Trees per metre of verge and per field area, relative to the default (a roundabout can only be thinned)."""
    building_density: float = 1.0
    stop_go_fraction: float = 0.15
    """Fraction of moving vehicles that stop once along the way (traffic, a crossing) besides the yield line."""
    relief_m: float = 0.0
    """Terrain: the ground rises and falls by up to this much about the datum z = 0 (0: flat; the fields of the
    generated sequences seq0, seq1 and the sweep are flat). Trees, buildings and vehicles stand on it."""
    relief_wavelength_m: float = 200.0
    """... in smooth waves about this long (three plane waves of random directions, 0.7-1.4 times it)."""
    frames: int = 120
    """Number of frames (5 fps)."""
    fps: float = 5.0
    width: int = 960
    """Rendered width in pixels (AU-AIR: 1920)."""
    height: int = 540
    """Rendered height in pixels (AU-AIR: 1080)."""
    hfov_deg: float = 79.6
    """Nominal horizontal field of view (Bebop 2 video, about 80 degrees: f = 1150 px at 1920 wide); the
    rendered one is off by ``focal_error``."""
    traffic_rate_per_s: float = 0.4
    """Moving vehicles entering the scene per second (Poisson)."""
    stop_fraction: float = 0.35
    """Fraction of vehicles that stop at the yield line even when the ring is free."""
    parked: int = 10
    """Parked look-alike cars (distractors)."""
    orbit_radius_m: float = 24.0
    """Mean horizontal distance of the drone from the roundabout centre."""
    orbit_start_deg: float = 30.0
    orbit_arc_deg: float = 100.0
    """How far the drone circles round the roundabout over the sequence."""
    altitude_min_m: float = 20.0
    altitude_max_m: float = 28.0
    drift_m: float = 12.0
    """How far the orbit's centre drifts over the sequence."""
    wander_m: float = 4.0
    """How far the look-at point wanders around the orbit centre."""
    jpeg_quality: int = 90
    noise_sigma: float = 2.0
    """Sensor noise, grey levels."""
    texture_res_m: float = 0.05
    """Ground texture resolution, metres per texel."""
    scene_extent_m: float = 110.0
    """Half size of the textured area and length of the approach roads."""
    video_start: str = "20190915101500"
    """Recording start, used in frame names (frame_<start>_x_<n>.jpg) and the time dict."""
    first_number: int = 100
    """Frame number of the first frame in its name."""
    latitude0: float = 56.2063
    longitude0: float = 10.1880
    min_visible_fraction: float = 0.5
    """Detections are emitted for objects at least this visible ..."""
    min_box_px: int = 12
    """... whose visible box is at least this many pixels on its shorter side ..."""
    miss_rate: float = 0.03
    """... except for this random fraction of misses."""
    box_jitter: float = 0.03
    """Standard deviation of box-edge jitter, as a fraction of the box size."""
    truth_depth_stride: int = 2
    """Truth depth is stored at 1/stride resolution (float16)."""
    workers: int = 0
    """Rendering processes; 0 = one per core (at most 2) for long sequences, 1 for short ones.
    The output does not depend on it."""

    @property
    def focal(self) -> float:
        """The rendered camera's focal length in pixels."""
        return (self.width / 2) / np.tan(np.deg2rad(self.hfov_deg) / 2) * (1.0 + self.focal_error)


def draw(seed: int) -> dict:
    """The scene, flight and camera of a random variant, drawn from its seed (the ranges of the field)."""
    from .camera import FLIGHTS
    from .families import FAMILIES

    rng = np.random.default_rng([seed, 99])
    scene = FAMILIES[int(rng.integers(len(FAMILIES)))]
    flight = FLIGHTS[int(rng.integers(len(FLIGHTS)))]
    lo = float(rng.uniform(15, 55))
    hi = float(min(lo + rng.uniform(0, 8), 60))
    pitch = float(rng.uniform(40, 90))
    out = {
        "scene": scene, "flight": flight, "altitude_min_m": lo, "altitude_max_m": hi, "pitch_deg": pitch,
        "hfov_deg": float(rng.uniform(60, 95)), "focal_error": float(rng.uniform(-0.03, 0.03)),
        "tree_density": float(rng.uniform(0.5, 1.5)), "building_density": float(rng.uniform(0.3, 1.5)),
        "traffic_rate_per_s": float(rng.uniform(0.15, 0.5)), "stop_fraction": float(rng.uniform(0.2, 0.6)),
        "stop_go_fraction": float(rng.uniform(0.05, 0.4)), "parked": int(rng.integers(4, 25)),
        "speed_mps": float(rng.uniform(2, 6)), "heading_deg": float(rng.uniform(-30, 30) + 180 * rng.integers(2)),
        "follow_road": True,
        "offset_m": float(rng.uniform(0, 12)), "spacing_m": float(rng.uniform(15, 30)),
        "drift_m": float(rng.uniform(1, 8)), "wander_m": float(rng.uniform(1, 4)),
        "orbit_start_deg": float(rng.uniform(0, 360)), "orbit_arc_deg": float(rng.choice([-1, 1]) * rng.uniform(40, 120)),
        "scene_extent_m": 150.0, "texture_res_m": 0.06,
    }
    # an orbit looks at the centre: its radius gives the pitch (kept off nadir, where looking at a point degenerates)
    out["orbit_radius_m"] = float(max(0.5 * (lo + hi) / np.tan(np.deg2rad(min(pitch, 80.0))), 5.0))
    return out


def effective(cfg: Config) -> Config:
    """The config a variant renders with: a random one's draws filled in."""
    if cfg.variant == "fixed":
        return cfg
    if cfg.variant != "random":
        raise ValueError(f"[synth] variant must be 'fixed' or 'random', not {cfg.variant!r}")
    from dataclasses import replace

    drawn = replace(cfg, **draw(cfg.seed))
    return replace(drawn, scene_extent_m=max(drawn.scene_extent_m, forward_reach_m(drawn) + SCENE_EDGE_MARGIN_M))


SCENE_EDGE_MARGIN_M = 19.0
"""A forward pass's view centre stays this far inside the scene's edge at either end of the pass (the random
scene's half size grows to keep it there). A pass's view centre runs (frames - 1) / 2 / fps * speed from the
scene's centre each way, plus its side offset: at the sweep's 200 frames and the fastest draw (6 m/s, 12 m to the
side) that is 131 m of the scene's 150, so every 200-frame variant keeps its scene; at 300 frames a pass at 5.5 m/s
(the twelfth sweep's 6401) had its camera start 192 m from the scene's centre, over bare ground beyond the scene's
texture, and its first 39 frames were not registered."""


def forward_reach_m(cfg: Config) -> float:
    """How far a forward pass's view centre gets from the scene's centre (0 for the other flights, which stay
    within an orbit's radius, a hover's drift or a lawnmower's legs of at most 90 m and its look-ahead of it: at
    most about 116 m)."""
    if cfg.flight != "forward":
        return 0.0
    return (cfg.frames - 1) / 2 / cfg.fps * cfg.speed_mps + cfg.offset_m


def outputs(layout: Layout) -> list[Path]:
    return [layout.source, layout.truth]


def _cfg_key(cfg: Config) -> str:
    return hashlib.sha256(json.dumps(asdict(cfg), sort_keys=True).encode()).hexdigest()[:16]


class World:
    """Everything about a sequence that does not depend on the frame, built deterministically from the config."""

    def __init__(self, cfg: Config):
        from . import camera, scene, traffic

        self.cfg = cfg
        rng = np.random.default_rng(cfg.seed)
        E = cfg.scene_extent_m
        self.lay = scene.make_layout(rng, E, cfg.scene, cfg.tree_density, cfg.building_density)
        self.terrain = scene.terrain(np.random.default_rng([cfg.seed, 4]), cfg.relief_m, cfg.relief_wavelength_m,
                                     E + 60.0)
        self.trees = scene.on_terrain(scene.tree_mesh(self.lay, rng), self.terrain)
        self.buildings = scene.on_terrain(scene.building_mesh(self.lay, rng), self.terrain)
        self.detail = scene._noise(rng, (512, 512), ((16, 1.0), (64, 0.7), (256, 0.5)))
        self.times = np.arange(cfg.frames) / cfg.fps
        T = self.times[-1] if cfg.frames > 1 else 1.0
        self.vehicles = traffic.make_traffic(self.lay, rng, -45.0, T, cfg.traffic_rate_per_s, cfg.stop_fraction,
                                             cfg.parked, E - 5, cfg.stop_go_fraction)
        self.states = traffic.simulate(self.vehicles, self.times, junction=self.lay.junction)
        alt = (cfg.altitude_min_m, cfg.altitude_max_m)
        pitch, heading, dt = np.deg2rad(cfg.pitch_deg), np.deg2rad(cfg.heading_deg), 1.0 / cfg.fps
        if cfg.follow_road:
            heading += float(self.lay.arm_angles[0]) if not self.lay.roads else float(np.arctan2(
                *(self.lay.roads[0][0][-1] - self.lay.roads[0][0][0])[::-1]))
        if cfg.flight == "orbit":
            self.flight = camera.fly(cfg.frames, rng, cfg.orbit_radius_m, cfg.orbit_start_deg, cfg.orbit_arc_deg,
                                     alt, cfg.drift_m, cfg.wander_m)
        elif cfg.flight == "forward":
            self.flight = camera.forward(cfg.frames, rng, dt, cfg.speed_mps, heading, pitch, alt, cfg.offset_m)
        elif cfg.flight == "hover":
            self.flight = camera.hover(cfg.frames, rng, heading, pitch, alt, cfg.drift_m, cfg.offset_m)
        elif cfg.flight == "lawnmower":
            self.flight = camera.lawnmower(cfg.frames, rng, dt, cfg.speed_mps, heading, pitch, alt, cfg.spacing_m)
        else:
            raise ValueError(f"[synth] flight {cfg.flight!r} unknown (choose from {', '.join(camera.FLIGHTS)})")
        self.log = camera.flight_log(self.flight, 1.0 / cfg.fps, rng, cfg.latitude0, cfg.longitude0)
        f = cfg.focal
        self.K = intrinsics_matrix(f, f, cfg.width / 2, cfg.height / 2)
        self._texture_rng = np.random.default_rng([cfg.seed, 1])

    def texture(self):
        from . import scene

        return scene.ground_texture(self.lay, self._texture_rng, self.cfg.scene_extent_m, self.cfg.texture_res_m)

    def cars_at(self, i: int) -> list:
        out = []
        C = self.flight.centres[i]
        for v in self.vehicles:
            if v.moving:
                s = self.states[v.oid][i]
                if not np.isfinite(s[0]):
                    continue
                x, y, yaw = s[:3]
            else:
                x, y, yaw = v.pose
            if np.hypot(x - C[0], y - C[1]) < 160:
                out.append((v.oid, v.dims, v.colour, x, y, yaw, float(self.terrain.height([[x, y]])[0])))
        return out

    def name(self, i: int) -> str:
        return f"frame_{self.cfg.video_start}_x_{self.cfg.first_number + i:07d}.jpg"


def _box_of(mask_slices, k):
    sl = mask_slices[k]
    if sl is None:
        return None
    return sl[1].start, sl[0].start, sl[1].stop - sl[1].start, sl[0].stop - sl[0].start


def render_frame(world: World, renderer, i: int, work: Path) -> None:
    """Render frame i into work/: the JPEG, its truth depth and its per-object rows (each file atomic)."""
    from scipy import ndimage

    cfg = world.cfg
    cars = world.cars_at(i)
    rng = np.random.default_rng([cfg.seed, 2, i])
    rgb, depth, vis, full = renderer.render(world.flight.R[i], world.flight.t[i], cars, rng, cfg.noise_sigma)
    ok, buf = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
    assert ok
    n = len(cars)
    n_vis = np.bincount(vis[vis >= 0], minlength=n) if n else np.zeros(0, int)
    n_all = np.bincount(full[full >= 0], minlength=n) if n else np.zeros(0, int)
    sl_vis = ndimage.find_objects(vis + 1, max_label=n) if n else []
    sl_all = ndimage.find_objects(full + 1, max_label=n) if n else []
    rows = []
    H, W = cfg.height, cfg.width
    for k, (oid, dims, _, x, y, yaw, z0) in enumerate(cars):
        if n_all[k] == 0:
            continue
        tb = _box_of(sl_all, k)
        vb = _box_of(sl_vis, k)
        # truncation: projected 3D box corners vs the image
        L, Wd, Hh = dims
        c, s = np.cos(yaw), np.sin(yaw)
        corners = np.array([[x + c * a - s * b, y + s * a + c * b, z0 + z] for a in (-L / 2, L / 2)
                            for b in (-Wd / 2, Wd / 2) for z in (0.0, Hh)])
        Xc = corners @ world.flight.R[i].T + world.flight.t[i]
        if (Xc[:, 2] > 0.1).all():
            uv = Xc[:, :2] / Xc[:, 2:] * world.K[0, 0] + world.K[:2, 2]
            x0, y0 = uv.min(0)
            x1, y1 = uv.max(0)
            full_a = max((x1 - x0) * (y1 - y0), 1e-6)
            cl_a = max(min(x1, W) - max(x0, 0), 0) * max(min(y1, H) - max(y0, 0), 0)
            inside = float(min(cl_a / full_a, 1.0))
        else:
            inside = 0.0
        vf = float(n_vis[k] / n_all[k])
        row = {"oid": oid, "frame": i, "x": x, "y": y, "yaw": yaw, "box": tb, "pixels": int(n_all[k]),
               "visible_pixels": int(n_vis[k]), "visible_fraction": vf, "in_image": inside, "det": None}
        if vb is not None and vf >= cfg.min_visible_fraction and min(vb[2], vb[3]) >= cfg.min_box_px \
                and rng.random() >= cfg.miss_rate:
            bx, by, bw, bh = vb
            j = rng.normal(0, cfg.box_jitter, 4) * np.array([bw, bh, bw, bh])
            l_ = int(np.clip(round(bx + j[0]), 0, W - 2))
            t_ = int(np.clip(round(by + j[1]), 0, H - 2))
            r_ = int(np.clip(round(bx + bw + j[2]), l_ + 1, W))
            b_ = int(np.clip(round(by + bh + j[3]), t_ + 1, H))
            row["det"] = (l_, t_, r_ - l_, b_ - t_)
        rows.append(row)
    stride = cfg.truth_depth_stride
    d16 = depth[stride // 2::stride, stride // 2::stride]
    d16 = np.where(np.isfinite(d16), d16, 0).astype(np.float16)
    veh = (vis >= 0)[stride // 2::stride, stride // 2::stride]
    tmp = work / f".{i:06d}.tmp"
    np.savez_compressed(tmp.with_suffix(".npz"), depth=d16, vehicle=np.packbits(veh), shape=np.array(veh.shape))
    (work / f".{i:06d}.json.tmp").write_text(json.dumps(rows))
    (work / f".{i:06d}.jpg.tmp").write_bytes(buf.tobytes())
    tmp.with_suffix(".npz").replace(work / f"{i:06d}.npz")
    (work / f".{i:06d}.jpg.tmp").replace(work / f"{i:06d}.jpg")
    (work / f".{i:06d}.json.tmp").replace(work / f"{i:06d}.json")  # last: marks the frame complete


_W: dict = {}


def _init_worker(cfg: Config, work: str, world: World | None = None) -> None:
    from . import render

    world = world or World(cfg)
    tex = np.load(Path(work) / "texture.npy")
    _W["world"] = world
    _W["work"] = Path(work)
    _W["renderer"] = render.Renderer(world.K, cfg.width, cfg.height, tex, cfg.scene_extent_m, cfg.texture_res_m,
                                     world.trees, world.buildings, 4 * cfg.scene_extent_m, world.detail,
                                     world.terrain)


def _render_one(i: int) -> None:
    render_frame(_W["world"], _W["renderer"], i, _W["work"])


def _render_many(idx: list[int]) -> int:
    for i in idx:
        _render_one(i)
    return len(idx)


def _frame_done(work: Path, i: int) -> bool:
    return all((work / f"{i:06d}{ext}").exists() for ext in (".json", ".jpg", ".npz"))


def run(cfg: Config, layout: Layout, manifest) -> Path:
    from . import pictures
    from .scene import scene_trimesh

    cfg = effective(cfg)
    work = layout.work("synth")
    key = _cfg_key(cfg)
    keyfile = work / "config_key"
    if work.exists() and (not keyfile.exists() or keyfile.read_text() != key):
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    keyfile.write_text(key)

    world = World(cfg)
    todo = [i for i in range(cfg.frames) if not _frame_done(work, i)]
    if len(todo) < cfg.frames:
        info(f"  resuming: {cfg.frames - len(todo)} of {cfg.frames} frames already rendered")
    if todo:
        tex_path = work / "texture.npy"
        if not tex_path.exists():
            np.save(work / ".texture.tmp.npy", world.texture())
            (work / ".texture.tmp.npy").replace(tex_path)
        workers = cfg.workers or (min(2, os.cpu_count() or 1) if len(todo) >= 150 else 1)
        if workers == 1:
            _init_worker(cfg, str(work), world)
            for i in progress(todo, f"rendering {manifest.name}"):
                _render_one(i)
        else:
            ctx = mp.get_context("spawn")
            chunks = [todo[k:k + 8] for k in range(0, len(todo), 8)]
            with ctx.Pool(workers, initializer=_init_worker, initargs=(cfg, str(work))) as pool:
                for _ in progress(pool.imap_unordered(_render_many, chunks), f"rendering {manifest.name} ({workers} processes)",
                                  total=len(chunks)):
                    pass

    # assemble source/ and truth/ under temporary names, then publish
    src_tmp, truth_tmp = layout.dir / ".source.tmp", layout.dir / ".truth.tmp"
    for p in (src_tmp, truth_tmp):
        remove(p)
    (src_tmp / "images").mkdir(parents=True)
    (truth_tmp / "depth").mkdir(parents=True)
    rows_all = []
    records = []
    start = dt.datetime.strptime(cfg.video_start, "%Y%m%d%H%M%S")
    for i in range(cfg.frames):
        name = world.name(i)
        shutil.copyfile(work / f"{i:06d}.jpg", src_tmp / "images" / name)
        shutil.copyfile(work / f"{i:06d}.npz", truth_tmp / "depth" / f"{i:06d}.npz")
        rows = json.loads((work / f"{i:06d}.json").read_text())
        rows_all.extend(rows)
        lg = {k: float(v[i]) for k, v in world.log.items()}
        boxes = [{"top": r["det"][1], "left": r["det"][0], "height": r["det"][3], "width": r["det"][2],
                  "class": _class_id(world, r["oid"])} for r in rows if r["det"] is not None]
        records.append({
            "image_name": name, "image_width": float(cfg.width), "image_height": float(cfg.height),
            "platform": "Parrot Bebop 2",
            "time": {"year": start.year, "month": start.month, "day": start.day, "hour": start.hour,
                     "min": start.minute, "sec": start.second, "ms": float((cfg.first_number + i - 1) * 1000 / cfg.fps)},
            "longtitude": lg["longtitude"], "latitude": lg["latitude"], "altitude": round(lg["altitude"], 1),
            "linear_x": lg["linear_x"], "linear_y": lg["linear_y"], "linear_z": lg["linear_z"],
            "angle_phi": lg["angle_phi"], "angle_theta": lg["angle_theta"], "angle_psi": lg["angle_psi"],
            "bbox": boxes,
        })
    # AU-AIR's file is not in frame order; neither is ours (deterministic shuffle)
    order = np.random.default_rng([cfg.seed, 3]).permutation(len(records))
    ann = {"info": {"description": "aatrack generated AU-AIR-format sequence", "version": "1.0",
                    "contributor": "aatrack synth", "seed": cfg.seed},
           "licenses": [], "categories": CATEGORIES, "annotations": [records[k] for k in order]}
    (src_tmp / "annotations.json").write_text(json.dumps(ann))
    _write_truth(world, rows_all, truth_tmp)
    scene_trimesh(world.lay, world.trees, world.buildings, cfg.scene_extent_m, world.terrain).export(
        truth_tmp / "scene.ply")
    pictures.preview(world, rows_all, src_tmp / "images", truth_tmp / "preview.jpg")
    big = cfg.scene_extent_m > 110  # the default scene keeps its picture's framing
    pictures.topview(world, rows_all, truth_tmp / "topview.png", half=cfg.scene_extent_m if big else 70.0,
                     px_per_m=4.0 if big else 8.0)
    publish(src_tmp, layout.source)
    publish(truth_tmp, layout.truth)
    shutil.rmtree(work, ignore_errors=True)
    s = summary(layout)
    info(f"  {cfg.frames} frames {cfg.width}x{cfg.height}; {s['moving_objects']} moving objects in view "
         f"({s['occluded_moving_objects']} occluded at some point), {s['parked_objects']} parked; {s['boxes']} boxes")
    return layout.source


def _class_id(world: World, oid: int) -> int:
    from .traffic import TYPES

    return TYPES[world.vehicles[oid].cls][1]


def _write_truth(world: World, rows: list[dict], out: Path) -> None:
    from .traffic import TYPES

    cfg = world.cfg
    K = world.K
    atomic_write_text(out / "camera.json", json.dumps({
        "schema": "truth_camera/1", "model": "PINHOLE", "width": cfg.width, "height": cfg.height,
        "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "fps": cfg.fps,
        "latitude0": cfg.latitude0, "longitude0": cfg.longitude0, "depth_stride": cfg.truth_depth_stride,
        "ground_plane": [0.0, 0.0, 1.0, 0.0],
        "frame_of_reference": "ground: metres, x east, y north, z up; z = 0 is the ground plane"
                              + ("" if world.terrain.flat else " (the datum of the relief in ground.json)"),
    }, indent=2))
    if not world.terrain.flat:
        atomic_write_text(out / "ground.json", json.dumps(world.terrain.to_json()))
    fl = world.flight
    q = np.array([rotmat_to_qvec(R) for R in fl.R])
    schema.write_parquet({
        "frame": np.arange(cfg.frames, dtype=np.int32), "image_name": [world.name(i) for i in range(cfg.frames)],
        "qvec": q, "tvec": fl.t, "centre": fl.centres,
    }, "truth_poses", out / "poses.parquet")
    vs = world.vehicles
    schema.write_parquet({
        "oid": [v.oid for v in vs], "class_name": [v.cls for v in vs], "class_id": [TYPES[v.cls][1] for v in vs],
        "moving": [v.moving for v in vs], "dims": np.array([v.dims for v in vs]),
        "colour": np.array([v.colour for v in vs]),
    }, "truth_objects", out / "objects.parquet")
    nan4 = (np.nan,) * 4
    schema.write_parquet({
        "oid": [r["oid"] for r in rows], "frame": [r["frame"] for r in rows],
        "ground_xy": np.array([[r["x"], r["y"]] for r in rows]).reshape(-1, 2),
        "yaw": [r["yaw"] for r in rows],
        "box": np.array([r["box"] for r in rows], float).reshape(-1, 4),
        "pixels": [r["pixels"] for r in rows], "visible_pixels": [r["visible_pixels"] for r in rows],
        "visible_fraction": [r["visible_fraction"] for r in rows], "in_image": [r["in_image"] for r in rows],
        "detected": [r["det"] is not None for r in rows],
        "det_box": np.array([r["det"] if r["det"] is not None else nan4 for r in rows], float).reshape(-1, 4),
    }, "truth_object_frames", out / "object_frames.parquet")
    # full trajectories of moving vehicles, whether in view or not
    tr = [(v.oid, i, *world.states[v.oid][i]) for v in vs if v.moving for i in range(cfg.frames)
          if np.isfinite(world.states[v.oid][i][0])]
    schema.write_parquet({
        "oid": [r[0] for r in tr], "frame": [r[1] for r in tr],
        "ground_xy": np.array([[r[2], r[3]] for r in tr]).reshape(-1, 2), "yaw": [r[4] for r in tr],
        "speed": [r[5] for r in tr],
    }, "truth_trajectories", out / "trajectories.parquet")


OCCLUDED_BELOW = 0.9
"""Truth's occlusion rule: an object is occluded in a frame when less than this fraction of it is visible."""


def summary(layout: Layout) -> dict:
    """Counts from the truth, in the shape of the paper's (objects, occluded objects)."""
    of = schema.read_parquet(layout.truth / "object_frames.parquet", "truth_object_frames").to_pydict()
    objs = schema.read_parquet(layout.truth / "objects.parquet", "truth_objects").to_pydict()
    moving = {o for o, m in zip(objs["oid"], objs["moving"]) if m}
    det_by_obj: dict[int, int] = {}
    occl: set[int] = set()
    for o, d in zip(of["oid"], of["detected"]):
        if d:
            det_by_obj[o] = det_by_obj.get(o, 0) + 1
    seen_moving = {o for o in moving if det_by_obj.get(o, 0) >= 3}
    for o, vf, d in zip(of["oid"], of["visible_fraction"], of["detected"]):
        if o in seen_moving and vf < OCCLUDED_BELOW:
            occl.add(o)
    return {
        "moving_objects": len(seen_moving),
        "occluded_moving_objects": len(occl & seen_moving),
        "parked_objects": len({o for o in det_by_obj if o not in moving}),
        "boxes": int(sum(of["detected"])),
    }
