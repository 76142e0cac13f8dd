"""Builds on a real local Ray cluster: a head and two worker nodes, each a separate `ray start` with one CPU.

The cluster's builds have the checksums of the local ones, a worker killed in the middle of a stage leads to a
retry with the same outputs, a stage's bad-input error arrives as one line and is not retried, and without --ray
Ray is not imported."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from aatrack_build.pipeline import Pipeline
from aatrack_core import manifest as mf

from .test_faults import ROOT, _copy, _outputs, _some_depth_baked


@pytest.fixture(scope="module")
def cluster():
    from aatrack_build import cluster as cl

    try:
        import ray  # noqa: F401
    except ImportError:
        pytest.fail("Ray is missing: `make test` installs it (requirements-ray.txt)")

    address = cl.start_local_cluster(workers=2, cpus=1)
    yield address
    cl.stop_local_cluster()


def _build(*args, wait=True, **env_vars):
    cmd = [sys.executable, "-m", "aatrack_build.cli", "build", *map(str, args)]
    env = {**os.environ, "AATRACK_QUIET": "1", **env_vars}
    if not wait:
        return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)


def _attempts(layout, stage) -> list[str]:
    from aatrack_build.cluster import attempts_log

    f = attempts_log(layout, stage)
    return f.read_text().splitlines() if f.exists() else []


def test_cluster_builds_have_the_local_checksums(cluster, tmp_path):
    # two small random variants, scheduled at once; SfM on one thread, as tiny's, so that two builds can give the
    # same bytes (two threads match in a varying order). The local builds run side by side with the process's
    # threads: no artifact names the build folder, and none depends on the threads OpenMP code is given (Ray gives
    # a one-CPU task one)
    ms = []
    for name, seed, frames in (("rv", 6007, 40), ("rw", 6011, 32)):
        man = tmp_path / f"{name}.toml"
        man.write_text(f'name = "{name}"\n[source]\nkind = "synth"\n[synth]\nvariant = "random"\nseed = {seed}\n'
                       f'frames = {frames}\nwidth = 320\nheight = 180\n[stages.sfm]\nthreads = 1\n'
                       '[stages.check]\nenforce_truth = false\n')
        ms.append(mf.load(str(man)))
    r = _build(*(m.path for m in ms), "--root", tmp_path / "local", "--jobs", "2")
    assert r.returncode == 0, r.stderr[-2000:]
    r = _build(*(m.path for m in ms), "--root", tmp_path / "ray", "--ray", cluster)
    assert r.returncode == 0, r.stderr[-2000:]
    for m in ms:
        got = Pipeline(m, tmp_path / "ray")
        want, have = _outputs(Pipeline(m, tmp_path / "local")), _outputs(got)
        assert have.keys() == want.keys()
        assert [k for k in have if have[k] != want[k]] == [], m.name
        assert all(len(_attempts(got.layout, s.name)) == 1 for s in got.stages())  # every stage ran once


def test_a_worker_killed_mid_stage_is_retried_with_the_same_outputs(cluster, tiny_build, tmp_path):
    reference = _outputs(tiny_build)
    p = _copy(tiny_build, tmp_path)
    proc = _build("tiny", "--root", tmp_path, "--force", "depth", "--ray", cluster, wait=False)
    t0 = time.time()
    while not (_some_depth_baked(p.layout.dir) and _attempts(p.layout, "depth")):
        assert proc.poll() is None, proc.stderr.read()[-1000:]
        assert time.time() - t0 < 300
        time.sleep(0.05)
    pid = int(_attempts(p.layout, "depth")[0].split()[0])
    os.kill(pid, signal.SIGKILL)  # the worker process running the depth task
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-2000:]
    tries = _attempts(p.layout, "depth")
    assert len(tries) == 2 and tries[1].split()[0] != str(pid)
    got = _outputs(p)
    assert got.keys() == reference.keys()
    assert [k for k in got if got[k] != reference[k]] == []


def test_bad_input_fails_once_with_the_local_one_line_error(cluster, sample_copy, cli):
    s = sample_copy
    d = json.loads(s["ann"].read_text())
    del d["annotations"][2]["altitude"]
    s["ann"].write_text(json.dumps(d))
    code, local_err, _ = cli("build", s["manifest"], "--until", "ingest", "--root", s["root"] / "local")
    assert code == 1 and "field 'altitude'" in local_err
    r = _build(s["manifest"], "--until", "ingest", "--root", s["root"] / "ray", "--ray", cluster)
    assert r.returncode == 1
    assert local_err.replace(str(s["root"] / "local"), "") in r.stderr.replace(str(s["root"] / "ray"), "")
    lay = Pipeline(mf.load(str(s["manifest"])), s["root"] / "ray").layout
    assert len(_attempts(lay, "ingest")) == 1 and not lay.stamp("ingest").exists()  # not retried, not published


def test_without_ray_ray_is_not_imported(tiny_build):
    code = ("import sys; from aatrack_build.cli import main; sys.argv = ['aatrack', 'build', 'tiny', '--root', "
            f"{str(tiny_build.layout.root)!r}]\ntry:\n    main()\nexcept SystemExit:\n    pass\n"
            "assert 'ray' not in sys.modules, 'ray imported'")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                       env={**os.environ, "AATRACK_QUIET": "1"})
    assert r.returncode == 0, r.stderr[-1000:]


def test_tracker_jobs_on_the_cluster_give_the_local_table(cluster, tiny_build, tmp_path):
    args = ["track", "tiny", "--root", str(tiny_build.layout.root), "--runs", "1", "--variant", "2d",
            "--appearance", "dcf"]
    env = {**os.environ, "AATRACK_QUIET": "1"}
    for where, extra in (("local", []), ("ray", ["--ray", cluster])):
        r = subprocess.run([sys.executable, "-m", "aatrack_build.cli", *args, "--out", str(tmp_path / where), *extra],
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
    local, on_ray = (json.loads((tmp_path / w / "results.json").read_text()) for w in ("local", "ray"))
    key = lambda t: sorted((o["object"], o["seed"], o["f_max"]) for o in t["per_object"])  # noqa: E731
    assert key(on_ray) == key(local) and len(key(local)) >= 1
