"""The sweep on one small random variant, through the real pipeline: a report with every figure."""

from __future__ import annotations

import json

import pytest

from aatrack_build import sweep
from aatrack_build.synth import draw


def test_the_sweep_builds_checks_and_reports_a_random_variant(tmp_path):
    seed = 6007  # 40 frames with two trackable objects
    files = sweep.run(1, seed, frames=40, width=320, height=180, jobs=1, root=tmp_path)
    assert [f.name for f in files] == ["report.md", "report.json", "report.png"] and all(f.exists() for f in files)
    rep = json.loads((tmp_path / "sweep" / "report.json").read_text())
    (row,) = rep["variants"]
    assert row["built"] and row["scene"] == draw(seed)["scene"] and row["half"] == "held-out"
    # every bar's figure is measured, and the summary of one variant is that variant
    assert set(row["figures"]) == {short for _, short, _ in sweep.BARS}
    q = json.loads((tmp_path / f"sweep_{seed}" / "quality.json").read_text())
    undefined = {"occlusion F1"} if q["truth"]["tracks"]["occlusion_true_rows"] == 0 else set()
    assert all((v is None) == (k in undefined) for k, v in row["figures"].items())
    for short, v in row["figures"].items():
        if v is not None:
            assert rep["summary"][short]["all"]["median"] == v == rep["summary"][short]["held-out"]["worst"]
    # the manifest carries only what a user knows: the nominal field of view, not the rendered focal error
    man = (tmp_path / "sweep" / "manifests" / f"sweep_{seed}.toml").read_text()
    assert "focal_error" not in man and f"hfov_deg = {draw(seed)['hfov_deg']:.2f}" in man
    assert row["name"] in (tmp_path / "sweep" / "report.md").read_text()
    _track_the_sweep(tmp_path, row["name"])


def _track_the_sweep(root, name):
    """``aatrack track sweep`` tracks every built variant and names its rows by manifest; two sequences are
    pooled (a copy of the variant under another name: same objects and seeds, so the pooled figure is theirs)."""
    import shutil
    import subprocess
    import sys

    from aatrack_track.run import POOLED, RunConfig, run_all

    r = subprocess.run([sys.executable, "-m", "aatrack_build.cli", "track", "sweep", "--variant", "3d",
                        "--appearance", "dcf", "--runs", "1", "--set", "redetect_windows=4", "--root", str(root)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    res = json.loads((root / "sweep" / "results" / "results.json").read_text())
    assert res["sequences"] == [name] and POOLED not in res["results"]
    assert res["config"]["params"] == [["redetect_windows", 4]]
    assert {o["sequence"] for o in res["per_object"]} == {name}
    man = root / "sweep" / "manifests" / f"{name}.toml"
    twin = root / "twin.toml"
    twin.write_text(man.read_text().replace(f'name = "{name}"', 'name = "twin"'))
    shutil.copytree(root / name, root / "twin")
    t = run_all([str(man), str(twin)], root, RunConfig(runs=1, workers=1, variants=("original",)))
    assert t["sequences"] == [name, "twin"]
    f = [t["results"][n]["original"]["dcf"]["f_final"] for n in (name, "twin", POOLED)]
    assert f[0] == f[1] and f[2] == pytest.approx(f[0], abs=1e-12) and t["results"][POOLED]["original"]["dcf"]["objects"] == \
        2 * t["results"][name]["original"]["dcf"]["objects"]
    bad = subprocess.run([sys.executable, "-m", "aatrack_build.cli", "track", "sweep", "--set", "nope=1",
                          "--root", str(root)], capture_output=True, text=True)
    assert bad.returncode != 0 and "unknown key 'nope'" in bad.stderr + bad.stdout


def test_sweep_seeds_skip_the_default_sequences():
    assert not set(sweep.seeds(5, 998)) & sweep.RESERVED_SEEDS and len(sweep.seeds(5, 998)) == 5


def test_a_sweep_on_relief_says_so_in_its_manifests(tmp_path):
    from aatrack_build.pipeline import Pipeline
    from aatrack_core import manifest as mf

    flat, = sweep.write_manifests(tmp_path / "flat", [5400], 200, 640, 360)
    hilly, = sweep.write_manifests(tmp_path / "hilly", [5400], 200, 640, 360, relief_m=2.0)
    assert "relief_m" not in flat.read_text()
    assert Pipeline(mf.load(str(flat))).config("synth").relief_m == 0.0
    assert Pipeline(mf.load(str(hilly))).config("synth").relief_m == 2.0
