"""Both evaluation protocols on hand-computed cases."""

import numpy as np
import pytest

from aatrack_track.evaluate import clip_box, curves, f_max, iou, vot_lt

GT = np.array([[0, 0, 10, 10], [0, 0, 10, 10], [0, 0, 10, 10]], float)
PRESENT = np.array([True, True, False])  # frame 2: the object is occluded, G_t is empty
PRED = np.array([[0, 0, 10, 10], [0, 0, 10, 5], [50, 50, 10, 10]], float)  # IoU 1, 0.5, -
CONF = np.array([0.9, 0.2, 0.8])


def test_iou():
    assert iou(GT[:2], PRED[:2]) == pytest.approx([1.0, 0.5])
    assert iou(np.array([[0, 0, 1, 1]]), np.array([[5, 5, 1, 1]]))[0] == 0


def test_boxes_are_clipped_to_the_image():
    np.testing.assert_allclose(clip_box([-10, 500, 40, 80], (960, 540)), [0, 500, 30, 40])
    np.testing.assert_allclose(clip_box([950, -5, 20, 20], (960, 540)), [950, 0, 10, 15])
    np.testing.assert_allclose(clip_box([100, 100, 50, 60], (960, 540)), [100, 100, 50, 60])
    assert clip_box([1000, 100, 50, 60], (960, 540))[2] == 0  # wholly outside: no area


def test_paper_protocol_by_hand():
    Pr, Re, F = curves(GT, PRESENT, PRED, CONF, np.array([0.0, 0.5, 0.95]))
    # tau 0: both non-empty in frames 0, 1 -> Pr 0.75; Re = (1 + 0.5) / 2
    # tau 0.5: reported 0 and 2; both in frame 0 -> Pr 1, Re 0.5, F 2/3
    # tau 0.95: nothing reported -> 0
    assert Pr == pytest.approx([0.75, 1.0, 0.0])
    assert Re == pytest.approx([0.75, 0.5, 0.0])
    assert F == pytest.approx([0.75, 2 / 3, 0.0])
    assert f_max(GT, PRESENT, PRED, CONF) == pytest.approx(0.75)


def test_vot_long_term_by_hand():
    gt = np.where(PRESENT[:, None], GT, np.nan)  # frame 2: G_t empty
    r = vot_lt([{"gt": gt, "size": (100, 100), "runs": [(PRED, CONF)]}])
    # thresholds +inf, 0.9, 0.8, 0.2, -inf; overlaps on the pixel grid 1, 0.5 and 0 (a box where G_t is empty):
    # 0.9: frame 0 reported -> Pr 1, Re 1 / 2 -> F 2/3; 0.2 and below: Pr 1.5 / 3, Re 1.5 / 2 -> F 0.6
    assert r["curve"]["tau"] == [np.inf, 0.9, 0.8, 0.2, -np.inf]
    assert r["F"] == pytest.approx(2 / 3) and r["threshold"] == 0.9
    assert r["precision"] == pytest.approx(1.0) and r["recall"] == pytest.approx(0.5)
    assert r["curve"]["precision"][0] == 1 and r["curve"]["recall"][0] == 0  # nothing reported above +inf
    assert r["curve"]["F"][3] == pytest.approx(0.6)
    # a report without a box where the target is absent overlaps by 1 and counts
    nobox = PRED.copy()
    nobox[2] = np.nan
    r = vot_lt([{"gt": gt, "size": (100, 100), "runs": [(nobox, CONF)]}])
    assert r["curve"]["precision"][3] == pytest.approx(2.5 / 3)


def _random_cases(n: int, seed: int = 7) -> list[dict]:
    """Long-term cases like the project's (a box every frame) and harder ones: reports without a box, absent targets,
    boxes across the image border or of zero size, half-pixel coordinates, tied and missing confidences."""
    rng = np.random.default_rng(seed)
    cases = []
    for k in range(n):
        objects = []
        for _ in range(int(rng.integers(1, 4))):
            W, H = int(rng.integers(40, 400)), int(rng.integers(40, 300))
            N = int(rng.integers(3, 60))
            gt = np.column_stack([rng.uniform(-20, W, N), rng.uniform(-20, H, N), rng.uniform(0, 80, N),
                                  rng.uniform(0, 80, N)])
            if k % 3 == 0:
                gt = np.round(gt * 2) / 2  # half pixels: the rounding's ties
            gt[rng.random(N) < 0.25] = np.nan
            runs = []
            for _ in range(int(rng.integers(1, 4))):
                pred = gt + rng.normal(0, 6, gt.shape)
                lost = np.isnan(pred[:, 0])
                pred[lost] = np.column_stack([rng.uniform(0, W, lost.sum()), rng.uniform(0, H, lost.sum()),
                                              rng.uniform(1, 50, lost.sum()), rng.uniform(1, 50, lost.sum())])
                pred[:, 2:] = np.abs(pred[:, 2:])
                if k % 2:
                    pred[rng.random(N) < 0.2] = np.nan  # frames the tracker reports no box for
                if k % 5 == 0:
                    pred[rng.random(N) < 0.1, 2] = 0.0
                conf = rng.random(N)
                if k % 4 == 0:
                    conf = np.round(conf, 1)  # ties
                if k % 7 == 0:
                    conf[rng.random(N) < 0.1] = np.nan
                runs.append((pred, conf))
            objects.append({"gt": gt, "size": (W, H), "runs": runs})
        cases.append({"objects": objects, "resolution": int(rng.choice([10, 30, 100]))})
    return cases


def _js(a):
    return [None if not np.all(np.isfinite(r)) else [float(v) for v in r] for r in np.atleast_2d(a)]


def test_vot_long_term_equals_vot_toolkit_on_random_cases(tmp_path):
    """The same F, precision, recall and threshold as vot-toolkit 0.9.0's own functions, to 1e-9."""
    import json
    import subprocess

    from tests.conftest import ROOT

    py = ROOT / ".venv-toolkits" / "bin" / "python"
    assert py.exists(), "the toolkits' environment is missing: `make test` installs it (.venv-toolkits)"
    cases = _random_cases(300)
    (tmp_path / "cases.json").write_text(json.dumps([
        {"resolution": c["resolution"], "objects": [
            {"gt": _js(o["gt"]), "size": o["size"],
             "runs": [(_js(p), [None if np.isnan(x) else float(x) for x in conf]) for p, conf in o["runs"]]}
            for o in c["objects"]]} for c in cases]))
    r = subprocess.run([str(py), str(ROOT / "tests" / "toolkits" / "vot_longterm.py"), str(tmp_path / "cases.json")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    ref = json.loads(r.stdout)
    no_box = 0
    for c, want in zip(cases, ref):
        got = vot_lt(c["objects"], c["resolution"])
        for k in ("F", "precision", "recall", "threshold"):
            assert got[k] == pytest.approx(want[k], abs=1e-9), (k, c["resolution"])
        no_box += any(np.isnan(p).any() for o in c["objects"] for p, _ in o["runs"])
    assert no_box >= 100  # the box-less reports were exercised
