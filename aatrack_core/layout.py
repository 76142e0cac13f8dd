"""Where every artifact of a built sequence lives. Nothing else builds paths."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Layout:
    """Paths of one built sequence: ``<root>/<seq>/...``."""

    root: Path
    seq: str

    @property
    def dir(self) -> Path:
        return Path(self.root) / self.seq

    # source (AU-AIR-format input, generated or linked)
    @property
    def source(self) -> Path:
        return self.dir / "source"

    @property
    def images(self) -> Path:
        return self.source / "images"

    @property
    def annotations(self) -> Path:
        return self.source / "annotations.json"

    @property
    def truth(self) -> Path:
        """Ground truth of generated sequences; read by checks, never by stages."""
        return self.dir / "truth"

    # ingest
    @property
    def frames(self) -> Path:
        return self.dir / "frames.parquet"

    @property
    def detections(self) -> Path:
        return self.dir / "detections.parquet"

    @property
    def ingest_report(self) -> Path:
        return self.dir / "ingest_report.json"

    # sfm
    @property
    def sfm(self) -> Path:
        return self.dir / "sfm"

    @property
    def poses_sfm(self) -> Path:
        """Poses in the SfM model's arbitrary frame."""
        return self.sfm / "poses_sfm.parquet"

    @property
    def poses(self) -> Path:
        """Poses in the metric ground frame (written by the cloud stage)."""
        return self.dir / "poses.parquet"

    # cloud
    @property
    def points(self) -> Path:
        return self.dir / "points.parquet"

    @property
    def points_ply(self) -> Path:
        return self.dir / "points.ply"

    @property
    def ground_plane(self) -> Path:
        return self.dir / "ground_plane.json"

    # depth
    @property
    def depth(self) -> Path:
        return self.dir / "depth"

    @property
    def depth_index(self) -> Path:
        return self.depth / "depth_index.parquet"

    # tracks
    @property
    def tracks(self) -> Path:
        return self.dir / "tracks.parquet"

    @property
    def tracks_report(self) -> Path:
        return self.dir / "tracks_report.json"

    # check
    @property
    def quality(self) -> Path:
        return self.dir / "quality.json"

    @property
    def runs(self) -> Path:
        return self.dir / "runs"

    @property
    def viz(self) -> Path:
        return self.dir / "viz"

    # bookkeeping
    @property
    def stamps(self) -> Path:
        return self.dir / ".stamps"

    def stamp(self, stage: str) -> Path:
        return self.stamps / f"{stage}.json"

    @property
    def hash_cache(self) -> Path:
        return self.stamps / "hashcache.json"

    def work(self, stage: str) -> Path:
        """Scratch space of a running stage; removed or reused on rerun."""
        return self.dir / ".work" / stage

    def cache(self, stage: str) -> Path:
        """Intermediate results a stage keeps between runs, keyed by the settings that made them (SfM's features
        and matches); not outputs, and kept when the stage finishes."""
        return self.dir / ".cache" / stage

    @property
    def effective_config(self) -> Path:
        return self.dir / "config.json"
