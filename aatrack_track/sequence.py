"""A built sequence as the tracker sees it: frames, ground-truth tracks, cameras, depth. Artifacts only."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from aatrack_core import manifest as mf
from aatrack_core import schema
from aatrack_core.depth import DepthMaps
from aatrack_core.errors import AatrackError
from aatrack_core.geometry import intrinsics_matrix, project, qvec_to_rotmat
from aatrack_core.ground import Ground
from aatrack_core.layout import Layout


GROUND_TRUTHS = ("auto", "truth", "tracks")


class Sequence:
    """``ground_truth`` says what the trackers are scored against (G_t): ``tracks`` the built tracks (the
    dataset's annotation: its boxes and occlusion flags), ``truth`` the generator's truth (every moving vehicle's
    box in the image; absent where less than 90 % of it is visible, the truth's occlusion rule), ``auto`` the
    truth where the sequence has one (generated sequences) and no hand-made annotation was imported as its tracks,
    else the tracks."""

    def __init__(self, manifest: mf.Manifest, root: Path, ground_truth: str = "auto"):
        if ground_truth not in GROUND_TRUTHS:
            raise AatrackError(f"ground truth '{ground_truth}': choose from {', '.join(GROUND_TRUTHS)}")
        self.manifest = manifest
        self.layout = Layout(Path(root), manifest.name)
        lay = self.layout
        for p in (lay.frames, lay.tracks, lay.poses, lay.depth_index):
            if not p.exists():
                raise AatrackError(f"{p} is missing: build the sequence first (aatrack build {manifest.name})")
        self.frames = schema.read_parquet(lay.frames, "frames").to_pydict()
        self.tracks = schema.read_parquet(lay.tracks, "tracks").to_pydict()
        truth = lay.truth / "object_frames.parquet"
        if ground_truth == "truth" and not truth.exists():
            raise AatrackError(f"{truth} is missing: only generated sequences have a truth (use the tracks)")
        # auto: a hand-made annotation imported as the tracks is the sequence's G_t; otherwise the truth if any
        auto = "tracks" if manifest.source.tracks or not truth.exists() else "truth"
        self.ground_truth = auto if ground_truth == "auto" else ground_truth
        if self.ground_truth == "truth":
            self._gt = self._truth_objects(lay)
        poses = schema.read_parquet(lay.poses, "poses").to_pydict()
        self.registered = np.array(poses["registered"])
        self.R = [qvec_to_rotmat(q) if r else None for q, r in zip(poses["qvec"], poses["registered"])]
        self.t = [np.asarray(t) for t in poses["tvec"]]
        self.K = [intrinsics_matrix(*v) for v in zip(poses["fx"], poses["fy"], poses["cx"], poses["cy"])]
        # depth grids are decompressed once per process, like the frames (1.3 MB a frame at 960x540 with the
        # structure depth the masks read), within about 1.5 GB a process (a 1920x1080 sequence keeps its most
        # recent frames)
        grid = schema.read_parquet(lay.depth_index, "depth_index", columns=["grid_width", "grid_height"]).to_pydict()
        cells = max(max(grid["grid_width"]) * max(grid["grid_height"]), 1)
        n = int(min(len(self.frames["frame"]), max(16, 1.5e9 // (10 * cells))))  # two float32 depths, two masks
        self.ground = Ground.load(lay.ground_plane)
        self.depth = DepthMaps(lay.depth, cache_frames=n, ground=self.ground)
        _, self.image_dir = mf.input_paths(manifest, lay)
        self.size = (self.frames["width"][0], self.frames["height"][0])
        self._cache: dict[int, np.ndarray] = {}

    def image(self, f: int) -> np.ndarray:
        im = self._cache.get(f)
        if im is None:
            im = cv2.imread(str(self.image_dir / self.frames["image_name"][f]))
            if im is None:
                raise AatrackError(f"{self.image_dir / self.frames['image_name'][f]}: cannot read frame {f}")
            self._cache[f] = im
        return im

    @staticmethod
    def _truth_objects(lay: Layout) -> dict[int, dict]:
        """The generator's moving vehicles as objects: their in-image boxes, occluded below the truth's visible
        fraction."""
        below = float(schema.load("truth_object_frames").meta["occluded_below"])
        objs = schema.read_parquet(lay.truth / "objects.parquet", "truth_objects",
                                   columns=["oid", "class_id", "moving"]).to_pydict()
        cls = {o: c for o, c, mv in zip(objs["oid"], objs["class_id"], objs["moving"]) if mv}
        of = schema.read_parquet(lay.truth / "object_frames.parquet", "truth_object_frames",
                                 columns=["oid", "frame", "box", "visible_fraction"]).to_pydict()
        rows: dict[int, list] = {}
        for o, f, b, v in zip(of["oid"], of["frame"], of["box"], of["visible_fraction"]):
            if o in cls:
                rows.setdefault(o, []).append((f, b, v))
        out = {}
        for o, r in rows.items():
            r.sort(key=lambda x: x[0])
            out[o] = {"frames": np.array([x[0] for x in r]), "boxes": np.array([x[1] for x in r], float).reshape(-1, 4),
                      "occluded": np.array([x[2] < below for x in r]), "class_id": cls[o]}
        return out

    def objects(self) -> list[int]:
        """Track ids, or the generator's object ids when scored against the truth."""
        if self.ground_truth == "truth":
            return sorted(self._gt)
        return sorted(set(self.tracks["track_id"]))

    def object(self, tid: int) -> dict:
        """frames, boxes (N, 4), occluded (N,), class id of one object (a track, or a truth object)."""
        if self.ground_truth == "truth":
            return self._gt[tid]
        idx = [i for i, t in enumerate(self.tracks["track_id"]) if t == tid]
        return {
            "frames": np.array([self.tracks["frame"][i] for i in idx]),
            "boxes": np.array([[self.tracks[k][i] for k in ("x", "y", "w", "h")] for i in idx], float),
            "occluded": np.array([self.tracks["occluded"][i] for i in idx]),
            "class_id": self.tracks["class_id"][idx[0]],
        }

    # camera helpers (ground frame; heights are above the local ground)
    def to_ground(self, f: int, uv: np.ndarray, height: float) -> np.ndarray:
        X, _ = self.ground.intersect(self.K[f], self.R[f], self.t[f], np.atleast_2d(uv), height)
        return X[:, :2]

    def project(self, f: int, xy: np.ndarray, height: float) -> tuple[np.ndarray, np.ndarray]:
        xy = np.atleast_2d(xy)
        if self.ground.flat:
            X = np.column_stack([xy, np.full(len(xy), height)])
        else:
            X = self.ground.lift(xy, height)
        return project(self.K[f], self.R[f], self.t[f], X)
