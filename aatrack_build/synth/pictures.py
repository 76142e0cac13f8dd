"""Pictures of a generated sequence, so a person can see what was made."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .scene import ARM_HALF, RING_INNER, RING_OUTER, unit


def _colour(oid: int) -> tuple[int, int, int]:
    h = (oid * 47) % 180
    c = cv2.cvtColor(np.uint8([[[h, 220, 255]]]), cv2.COLOR_HSV2BGR)[0, 0]
    return int(c[0]), int(c[1]), int(c[2])


def preview(world, rows: list[dict], images: Path, out: Path, n: int = 4) -> Path:
    """A 2x2 grid of frames: true boxes (thin, with id and visible fraction) and AU-AIR boxes (thick)."""
    cfg = world.cfg
    picks = np.linspace(0, cfg.frames - 1, n).astype(int)
    tiles = []
    for i in picks:
        img = cv2.imread(str(images / world.name(i)))
        for r in rows:
            if r["frame"] != i:
                continue
            col = _colour(r["oid"])
            x, y, w, h = (int(v) for v in r["box"])
            cv2.rectangle(img, (x, y), (x + w, y + h), col, 1)
            if r["det"] is not None:
                dx, dy, dw, dh = r["det"]
                cv2.rectangle(img, (dx, dy), (dx + dw, dy + dh), (255, 255, 255), 2)
            mov = world.vehicles[r["oid"]].moving
            cv2.putText(img, f"{r['oid']}{'' if mov else 'p'} {r['visible_fraction']:.2f}", (x, max(y - 3, 10)),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.4, col, 1, cv2.LINE_AA)
        cv2.putText(img, f"frame {i}", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA)
        tiles.append(img)
    while len(tiles) % 2:
        tiles.append(np.zeros_like(tiles[0]))
    grid = np.vstack([np.hstack(tiles[k:k + 2]) for k in range(0, len(tiles), 2)])
    if grid.shape[1] > 1920:
        grid = cv2.resize(grid, (1920, int(grid.shape[0] * 1920 / grid.shape[1])), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(out), grid, [cv2.IMWRITE_JPEG_QUALITY, 88])
    return out


def topview(world, rows: list[dict], out: Path, half: float = 70.0, px_per_m: float = 8.0) -> Path:
    """Top view: roads, trees, buildings, vehicle trajectories (moving), parked cars and the camera path."""
    S = int(2 * half * px_per_m)

    def P(xy):
        xy = np.atleast_2d(xy)
        return np.column_stack([(xy[:, 0] + half) * px_per_m, (half - xy[:, 1]) * px_per_m]).astype(np.int32)

    img = np.full((S, S, 3), (70, 120, 70), np.uint8)
    c = tuple(P([0, 0])[0])
    if world.lay.family == "roundabout":
        for a in world.lay.arm_angles:
            u = unit(a)
            cv2.line(img, tuple(P(RING_INNER * u)[0]), tuple(P(200 * u)[0]), (90, 90, 90), int(2 * ARM_HALF * px_per_m))
        cv2.circle(img, c, int((RING_OUTER + RING_INNER) / 2 * px_per_m), (90, 90, 90), int((RING_OUTER - RING_INNER) * px_per_m))
    for poly, hw in world.lay.roads:
        cv2.polylines(img, [P(poly)], False, (90, 90, 90), max(1, int(2 * hw * px_per_m)))
    for lot in world.lay.lots:
        cv2.fillPoly(img, [P(lot)], (90, 90, 90))
    for x, y, sx, sy, yaw, h in world.lay.buildings:
        box = cv2.boxPoints(((float(P([x, y])[0][0]), float(P([x, y])[0][1])), (sx * px_per_m, sy * px_per_m), -np.rad2deg(yaw)))
        cv2.fillPoly(img, [box.astype(np.int32)], (150, 160, 175))
    for x, y, r, _ in world.lay.trees:
        cv2.circle(img, tuple(P([x, y])[0]), int(r * px_per_m), (30, 80, 30), -1)
    seen = {r["oid"] for r in rows if r["det"] is not None}
    for v in world.vehicles:
        if v.oid not in seen:
            continue
        if v.moving:
            tr = world.states[v.oid][:, :2]
            tr = tr[np.isfinite(tr[:, 0])]
            if len(tr) > 1:
                cv2.polylines(img, [P(tr)], False, _colour(v.oid), 2, cv2.LINE_AA)
        else:
            cv2.circle(img, tuple(P(v.pose[:2])[0]), 5, (0, 0, 255), -1)
    cam = world.flight.centres[:, :2]
    cv2.polylines(img, [P(cam)], False, (0, 0, 255), 3, cv2.LINE_AA)
    cv2.circle(img, tuple(P(cam[0])[0]), 8, (0, 0, 255), -1)
    cv2.putText(img, "camera path (red, dot = start); coloured: moving vehicles seen; red dots: parked",
                (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2, cv2.LINE_AA)
    cv2.imwrite(str(out), img)
    return out
