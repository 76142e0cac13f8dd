"""The drone's flight and its flight log: an orbit round the scene's centre, a forward pass, a hover with drift,
or a lawnmower survey; the camera's pitch below the horizon is fixed by the flight (orbits look at the centre)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aatrack_core.geometry import look_at

FLIGHTS = ("orbit", "forward", "hover", "lawnmower")
EARTH_R = 6378137.0
G = 9.81


@dataclass(frozen=True)
class Flight:
    centres: np.ndarray  # (N, 3) camera centres, world (ground frame)
    R: np.ndarray  # (N, 3, 3) world->camera
    t: np.ndarray  # (N, 3)
    targets: np.ndarray  # (N, 3) look-at points


def _smooth_noise(rng, n, sigma, corr_frames):
    """Zero-mean noise with standard deviation sigma, correlated over ~corr_frames."""
    w = rng.standard_normal(n + 4 * corr_frames)
    k = np.exp(-0.5 * (np.arange(-2 * corr_frames, 2 * corr_frames + 1) / max(corr_frames, 1)) ** 2)
    x = np.convolve(w, k / np.linalg.norm(k), mode="same")[2 * corr_frames: 2 * corr_frames + n]
    return sigma * x


def fly(n: int, rng: np.random.Generator, orbit_radius: float, orbit_start_deg: float, orbit_arc_deg: float,
        altitude: tuple[float, float], drift_m: float, wander_m: float) -> Flight:
    u = np.linspace(0, 1, n)
    th = np.deg2rad(orbit_start_deg + orbit_arc_deg * (u + 0.04 * np.sin(2 * np.pi * 1.5 * u)))
    rho = orbit_radius * (1 + 0.15 * np.sin(2 * np.pi * (0.7 * u + rng.uniform())))
    drift_dir = rng.uniform(0, 2 * np.pi)
    c = drift_m * (u - 0.5)[:, None] * np.array([np.cos(drift_dir), np.sin(drift_dir)])
    h = altitude[0] + (altitude[1] - altitude[0]) * (0.5 - 0.5 * np.cos(2 * np.pi * (0.6 * u + rng.uniform(0, 0.3))))
    centres = np.column_stack([c[:, 0] + rho * np.cos(th), c[:, 1] + rho * np.sin(th), h])
    wander = np.column_stack([_smooth_noise(rng, n, wander_m, 60), _smooth_noise(rng, n, wander_m, 60), np.zeros(n)])
    targets = np.column_stack([c, np.zeros(n)]) + wander
    roll = _smooth_noise(rng, n, np.deg2rad(0.6), 10)
    R = np.stack([look_at(centres[i], targets[i], roll[i]) for i in range(n)])
    t = -np.einsum("nij,nj->ni", R, centres)
    return Flight(centres, R, t, targets)


def rotation(yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """World->camera rotation (COLMAP axes) of a camera heading ``yaw`` (rad, from +x towards +y) and looking
    ``pitch`` below the horizon (pi/2: straight down); image right is the heading's right, also at nadir."""
    f = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), -np.sin(pitch)])
    x = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    R = np.stack([x, np.cross(f, x), f])
    if roll:
        c, s = np.cos(roll), np.sin(roll)
        R = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) @ R
    return R


def _posed(rng: np.random.Generator, centres: np.ndarray, yaw: np.ndarray, pitch: np.ndarray) -> Flight:
    """Flight from camera centres and headings: gimbal noise on yaw, pitch and roll; look-at = optical axis on z=0."""
    n = len(centres)
    yaw = yaw + _smooth_noise(rng, n, np.deg2rad(1.5), 15)
    pitch = np.clip(pitch + _smooth_noise(rng, n, np.deg2rad(0.8), 15), np.deg2rad(20), np.deg2rad(90))
    roll = _smooth_noise(rng, n, np.deg2rad(0.6), 10)
    R = np.stack([rotation(yaw[i], pitch[i], roll[i]) for i in range(n)])
    t = -np.einsum("nij,nj->ni", R, centres)
    f = R[:, 2]
    targets = centres + f * (centres[:, 2] / np.maximum(-f[:, 2], 0.05))[:, None]
    return Flight(centres, R, t, targets)


def _altitude(rng: np.random.Generator, n: int, altitude: tuple[float, float]) -> np.ndarray:
    u = np.linspace(0, 1, n)
    return altitude[0] + (altitude[1] - altitude[0]) * (0.5 - 0.5 * np.cos(2 * np.pi * (0.6 * u + rng.uniform(0, 0.3))))


def _back_off(h: np.ndarray, pitch: float) -> np.ndarray:
    """Horizontal distance from the camera to where its optical axis meets the ground."""
    return h / np.tan(pitch) if pitch < np.deg2rad(89.9) else np.zeros_like(h)


def forward(n: int, rng: np.random.Generator, dt: float, speed: float, heading: float, pitch: float,
            altitude: tuple[float, float], offset_m: float) -> Flight:
    """A straight pass at ``speed`` m/s along ``heading``, the view's centre crossing the scene's centre,
    ``offset_m`` to one side of it, with a few metres of lateral wander."""
    d = np.array([np.cos(heading), np.sin(heading)])
    side = np.array([d[1], -d[0]])
    h = _altitude(rng, n, altitude)
    s = (np.arange(n) - (n - 1) / 2) * dt * speed
    look = s[:, None] * d + (offset_m + _smooth_noise(rng, n, 1.5, 40))[:, None] * side
    xy = look - _back_off(h, pitch)[:, None] * d
    return _posed(rng, np.column_stack([xy, h]), np.full(n, heading), np.full(n, pitch))


def hover(n: int, rng: np.random.Generator, heading: float, pitch: float, altitude: tuple[float, float],
          drift_m: float, offset_m: float) -> Flight:
    """Holding station near the scene's centre: the position drifts by about ``drift_m``, the heading turns slowly."""
    u = np.linspace(0, 1, n)
    yaw = heading + np.deg2rad(rng.uniform(-40, 40)) * (u - 0.5)
    h = _altitude(rng, n, (altitude[0], min(altitude[0] + 2.0, altitude[1])))
    look = rng.uniform(-offset_m, offset_m, 2) + np.column_stack([_smooth_noise(rng, n, drift_m, 60),
                                                                  _smooth_noise(rng, n, drift_m, 60)])
    xy = look - _back_off(h, pitch)[:, None] * np.column_stack([np.cos(yaw), np.sin(yaw)])
    return _posed(rng, np.column_stack([xy, h]), yaw, np.full(n, pitch))


def lawnmower(n: int, rng: np.random.Generator, dt: float, speed: float, heading: float, pitch: float,
              altitude: tuple[float, float], spacing_m: float) -> Flight:
    """A survey: the drone flies parallel legs along ``heading`` ``spacing_m`` apart, turning at their ends, at
    ``speed`` m/s; the camera looks along the direction of travel."""
    from .traffic import _chaikin

    total = speed * dt * (n - 1)
    leg = float(np.clip(total / 3.2, 30.0, 90.0))
    legs = int(np.ceil(total / (leg + spacing_m))) + 1
    d = np.array([np.cos(heading), np.sin(heading)])
    side = np.array([d[1], -d[0]])
    pts = []
    for k in range(legs):
        a, b = (-leg / 2, leg / 2) if k % 2 == 0 else (leg / 2, -leg / 2)
        off = (k - (legs - 1) / 2) * spacing_m
        pts += [a * d + off * side, b * d + off * side]
    path = _chaikin(np.array(pts), 3)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arc = np.r_[0, np.cumsum(seg)]
    s = np.linspace(0, min(total, arc[-1]), n) + max(0.0, (arc[-1] - total) / 2)
    xy = np.column_stack([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])])
    tang = np.gradient(xy, axis=0)
    yaw = np.unwrap(np.arctan2(tang[:, 1], tang[:, 0]))
    k = np.exp(-0.5 * (np.arange(-15, 16) / 5.0) ** 2)
    yaw = np.convolve(np.pad(yaw, 15, mode="edge"), k / k.sum(), mode="valid")
    h = _altitude(rng, n, altitude)  # the drone flies the pattern; its camera looks ahead along the leg
    return _posed(rng, np.column_stack([xy, h]), yaw, np.full(n, pitch))


def flight_log(f: Flight, dt: float, rng: np.random.Generator, lat0: float, lon0: float) -> dict[str, np.ndarray]:
    """What the drone reports: GPS (noisy), altitude in mm, NED speeds, body angles."""
    n = len(f.centres)
    gps = f.centres[:, :2] + np.column_stack([_smooth_noise(rng, n, 1.0, 25), _smooth_noise(rng, n, 1.0, 25)]) \
        + 0.25 * rng.standard_normal((n, 2))
    lat = lat0 + np.rad2deg(gps[:, 1] / EARTH_R)
    lon = lon0 + np.rad2deg(gps[:, 0] / (EARTH_R * np.cos(np.deg2rad(lat0))))
    alt = f.centres[:, 2] + _smooth_noise(rng, n, 0.15, 20) + 0.03 * rng.standard_normal(n)
    vel = np.gradient(f.centres, dt, axis=0)
    acc = np.gradient(vel, dt, axis=0)
    fwd = f.R[:, 2, :2] / np.linalg.norm(f.R[:, 2, :2], axis=1, keepdims=True)  # camera heading on the ground
    right = np.column_stack([fwd[:, 1], -fwd[:, 0]])
    psi = np.arctan2(fwd[:, 0], fwd[:, 1])  # from north, clockwise
    theta = -np.arctan2((acc[:, :2] * fwd).sum(1), G) + 0.01 * rng.standard_normal(n)
    phi = np.arctan2((acc[:, :2] * right).sum(1), G) + 0.01 * rng.standard_normal(n)
    noise = 0.05 * rng.standard_normal((n, 3))
    return {
        "latitude": lat, "longtitude": lon, "altitude": alt * 1000.0,
        "linear_x": vel[:, 1] + noise[:, 0], "linear_y": vel[:, 0] + noise[:, 1], "linear_z": -vel[:, 2] + noise[:, 2],
        "angle_phi": phi, "angle_theta": theta, "angle_psi": psi,
    }
