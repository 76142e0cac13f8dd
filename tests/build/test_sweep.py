"""The sweep on one small random variant, through the real pipeline: a report with every figure."""

from __future__ import annotations

import json

from aatrack_build import sweep
from aatrack_build.synth import draw


def test_the_sweep_builds_checks_and_reports_a_random_variant(tmp_path):
    seed = 6001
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


def test_sweep_seeds_skip_the_default_sequences():
    assert not set(sweep.seeds(5, 998)) & sweep.RESERVED_SEEDS and len(sweep.seeds(5, 998)) == 5
