"""VOT long-term precision / recall / F of random cases by vot-toolkit's own functions; prints JSON.

Runs in the toolkits' environment: ``python tests/toolkits/vot_longterm.py CASES.json``. Overlaps, thresholds and
the per-sequence curves are the toolkit's (``calculate_overlaps`` inside ``compute_tpr_curves``,
``determine_thresholds``); the averaging over runs and sequences and the F at its maximum follow its
``PrecisionRecallCurves``, ``PrecisionRecallCurve``, ``FScoreCurve`` and ``PrecisionRecall`` analyses, which need
a workspace to run as they are.
"""

import json
import sys

from vot.analysis.longterm import compute_tpr_curves, determine_thresholds
from vot.region import Special
from vot.region.shapes import Rectangle


class _Seq:
    def __init__(self, gt, size):
        self._gt, self.size = gt, tuple(size)

    def groundtruth(self):
        return self._gt


def region(b):
    return Special(0) if b is None else Rectangle(*b)


def case(c):
    objs = [(_Seq([region(b) for b in o["gt"]], o["size"]), [([region(b) for b in p], conf) for p, conf in o["runs"]])
            for o in c["objects"]]
    scores = [x if x is not None else float("nan") for _, runs in objs for _, conf in runs for x in conf]
    th = determine_thresholds(scores, c["resolution"])
    curve = None
    for seq, runs in objs:
        pr, re = [0.0] * len(th), [0.0] * len(th)
        for traj, conf in runs:
            conf = [x if x is not None else float("nan") for x in conf]
            p, r = compute_tpr_curves(traj, conf, seq, th)
            pr = [a + b for a, b in zip(pr, p)]
            re = [a + b for a, b in zip(re, r)]
        part = [(a / len(runs), b / len(runs)) for a, b in zip(pr, re)]
        curve = part if curve is None else [(a + c_, b + d) for (a, b), (c_, d) in zip(curve, part)]
    curve = [(p / len(objs), r / len(objs)) for p, r in curve]
    f = [2 * p * r / (p + r) if p + r > 0 else float("nan") for p, r in curve]
    best = max(f)
    i = f.index(best)
    return {"F": best, "precision": curve[i][0], "recall": curve[i][1], "threshold": th[i]}


if __name__ == "__main__":
    with open(sys.argv[1]) as fp:
        print(json.dumps([case(c) for c in json.load(fp)]))
