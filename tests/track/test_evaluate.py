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


def test_vot_long_term_counts_reports_where_target_is_absent():
    r = vot_lt([(GT, PRESENT, PRED, CONF)], n_thresholds=50)
    # thresholds from the pooled confidences {0.2, 0.8, 0.9}:
    # 0.2: Pr (1 + 0.5 + 0) / 3 = 0.5, Re 0.75 -> F 0.6
    # 0.8: reported 0, 2 -> Pr 0.5, Re 0.5 -> F 0.5
    # 0.9: reported 0 -> Pr 1, Re 0.5 -> F 2/3 (the best)
    assert r["F"] == pytest.approx(2 / 3)
    assert r["threshold"] == pytest.approx(0.9)
    assert r["precision"] == pytest.approx(1.0) and r["recall"] == pytest.approx(0.5)
    i = r["curve"]["tau"].index(pytest.approx(0.2))
    assert r["curve"]["precision"][i] == pytest.approx(0.5) and r["curve"]["F"][i] == pytest.approx(0.6)
