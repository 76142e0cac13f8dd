"""A built sequence from Python (a notebook, a script): frames, poses, depth at pixels, tracks, in a few lines.

    from aatrack_core.dataset import open_sequence
    s = open_sequence("seq0")                 # build/seq0, or root="..." for another build folder
    img = s.frame(100)                        # H x W x 3 BGR uint8
    pose = s.pose(100)                        # R, t (world->camera, ground frame), K, centre, registered
    z = s.depth(100, [[480, 300], [10, 10]])  # z-depth in metres at pixels (NaN where unknown)
    rows = s.tracks(frame=100)                # the AU-AIR-Track style boxes of that frame
    one = s.track(rows["track_id"][0])        # one object's rows, in frame order

Only artifacts are read; nothing is built. Everything returned is plain numpy / dict data.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import manifest as mf
from . import schema
from .depth import DepthMaps
from .errors import AatrackError
from .geometry import intrinsics_matrix, qvec_to_rotmat
from .ground import FLAT, Ground
from .layout import Layout

_DEFAULT_ROOT = Path(__file__).resolve().parent.parent / "build"


@dataclass(frozen=True)
class Pose:
    registered: bool
    R: np.ndarray
    """world->camera rotation (ground frame: metres, z up, ground plane z = 0)."""
    t: np.ndarray
    K: np.ndarray
    centre: np.ndarray


class BuiltSequence:
    def __init__(self, name: str, root: str | Path | None = None):
        self.manifest = mf.load(name)
        root = Path(root) if root is not None else Path(os.environ.get("AATRACK_BUILD", _DEFAULT_ROOT))
        self.layout = Layout(root, self.manifest.name)
        for p in (self.layout.frames, self.layout.poses):
            if not p.exists():
                raise AatrackError(f"{p} is missing: build the sequence first (aatrack build {self.manifest.name})")
        self.frames = schema.read_parquet(self.layout.frames, "frames").to_pydict()
        self._poses = schema.read_parquet(self.layout.poses, "poses").to_pydict()
        self._tracks = None
        self._depth = None
        self._ground = None
        _, self.image_dir = mf.input_paths(self.manifest, self.layout)

    def __len__(self) -> int:
        return len(self.frames["frame"])

    def __repr__(self) -> str:
        return f"BuiltSequence({self.manifest.name!r}, {len(self)} frames, {self.layout.dir})"

    def _check(self, f: int) -> int:
        if not 0 <= f < len(self):
            raise IndexError(f"{self.manifest.name} has frames 0..{len(self) - 1}, not {f}")
        return int(f)

    def frame(self, f: int) -> np.ndarray:
        import cv2

        p = self.image_dir / self.frames["image_name"][self._check(f)]
        img = cv2.imread(str(p))
        if img is None:
            raise AatrackError(f"{p}: cannot read frame {f}")
        return img

    def pose(self, f: int) -> Pose:
        P = self._poses
        i = self._check(f)
        reg = bool(P["registered"][i])
        return Pose(reg, qvec_to_rotmat(P["qvec"][i]) if reg else np.full((3, 3), np.nan), np.asarray(P["tvec"][i]),
                    intrinsics_matrix(P["fx"][i], P["fy"][i], P["cx"][i], P["cy"][i]), np.asarray(P["centre"][i]))

    def depth(self, f: int, uv) -> np.ndarray:
        if self._depth is None:
            self._depth = DepthMaps(self.layout.depth)
        return self._depth.at(self._check(f), np.asarray(uv, float))

    def ground_point(self, f: int, uv, height: float = 0.0) -> np.ndarray:
        """Where pixels' rays meet the surface ``height`` metres above the ground (ground frame, metres): the plane
        z = height, or the local height field raised by it (``aatrack_core.ground``)."""
        p = self.pose(f)
        X, _ = self.ground.intersect(p.K, p.R, p.t, np.atleast_2d(np.asarray(uv, float)), height)
        return X

    @property
    def ground(self) -> Ground:
        if self._ground is None:
            gp = self.layout.ground_plane
            self._ground = Ground.load(gp) if gp.exists() else FLAT
        return self._ground

    def _all_tracks(self) -> dict:
        if self._tracks is None:
            if not self.layout.tracks.exists():
                raise AatrackError(f"{self.layout.tracks} is missing: build the tracks stage first")
            self._tracks = schema.read_parquet(self.layout.tracks, "tracks").to_pydict()
        return self._tracks

    def _rows(self, keep) -> dict:
        t = self._all_tracks()
        idx = [i for i in range(len(t["frame"])) if keep(i)]
        idx.sort(key=lambda i: (t["track_id"][i], t["frame"][i]))
        return {k: [v[i] for i in idx] for k, v in t.items()}

    def tracks(self, frame: int | None = None) -> dict:
        """Track rows (columns as schemas/tracks.toml), all of them or those of one frame."""
        t = self._all_tracks()
        return self._rows(lambda i: frame is None or t["frame"][i] == frame)

    def track(self, track_id: int) -> dict:
        t = self._all_tracks()
        rows = self._rows(lambda i: t["track_id"][i] == track_id)
        if not rows["frame"]:
            raise KeyError(f"{self.manifest.name} has no track {track_id}")
        return rows

    def track_ids(self) -> list[int]:
        return sorted(set(self._all_tracks()["track_id"]))


def open_sequence(name: str, root: str | Path | None = None) -> BuiltSequence:
    """A built sequence by manifest name (or path); ``root`` is the build folder (default ./build or $AATRACK_BUILD)."""
    return BuiltSequence(name, root)
