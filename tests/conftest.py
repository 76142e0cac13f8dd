import json
import os
import shutil
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared"
SAMPLE = SHARED / "data" / "auair_subset"

os.environ.setdefault("AATRACK_QUIET", "1")


def write_manifest(path: Path, body: str) -> Path:
    path.write_text(body)
    return path


@pytest.fixture
def cli(monkeypatch, capsys):
    """Run ``aatrack ARGS...`` in this process, as the shell would: returns (exit code, stderr, stdout)."""
    from aatrack_build.cli import main

    def run(*args):
        monkeypatch.setattr(sys, "argv", ["aatrack", *map(str, args)])
        code = 0
        try:
            main()
        except SystemExit as e:
            code = e.code
        cap = capsys.readouterr()
        return code, cap.err.strip(), cap.out

    return run


@pytest.fixture
def sample_copy(tmp_path):
    """A writable copy of the first video of the real AU-AIR sample (10 records) + a manifest for it."""
    data = json.loads((SAMPLE / "annotations.json").read_text())
    video = "20190829091111_x"
    recs = [r for r in data["annotations"] if f"_{video}_" in r["image_name"]]
    src = tmp_path / "auair"
    (src / "images").mkdir(parents=True)
    for r in recs:
        shutil.copy(SAMPLE / "images" / r["image_name"], src / "images" / r["image_name"])
    data["annotations"] = recs
    (src / "annotations.json").write_text(json.dumps(data))
    man = write_manifest(tmp_path / "mini.toml", f"""
name = "mini"
description = "test copy"
[source]
kind = "auair"
annotations = "{src / 'annotations.json'}"
images = "{src / 'images'}"
video = "{video}"
""")
    return {"dir": src, "ann": src / "annotations.json", "images": src / "images", "manifest": man,
            "data": data, "root": tmp_path / "build"}


@pytest.fixture(scope="session")
def tiny_build(tmp_path_factory):
    """The 'tiny' generated sequence, built once per test session through the real pipeline."""
    from aatrack_build.pipeline import Pipeline
    from aatrack_core import manifest as mf

    root = tmp_path_factory.mktemp("build")
    p = Pipeline(mf.load("tiny"), root)
    p.run(until="check")
    return p
