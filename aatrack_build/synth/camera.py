"""The drone's flight: a Parrot Bebop 2 circling and drifting over the roundabout, and its flight log."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aatrack_core.geometry import look_at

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
