"""Does each rule of the 3d filter pay on the sweep? ``python -m bench.ablate_3d [RULE ...]``

Runs the 3d variant over every built sweep variant (``aatrack sweep``) with the default parameters and with
each rule switched off, the same seeds for both (paired runs), and writes ``bench/out/ablation_3d.{json,md}``:
pooled f_final per appearance model for the tune half (even seeds) and the held-out half (odd seeds), and the
paired difference "rule on - rule off". A rule is kept when it pays on the tune half; the held-out half shows
whether that holds. A rule that is off by default (``SWITCHED_ON``) is measured the other way round: its runs
switch it on.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

from aatrack_core.fsutil import atomic_write_text
from aatrack_track.run import RunConfig, run_all

OUT = Path(__file__).resolve().parent / "out"
ROOT = Path(os.environ.get("AATRACK_BUILD", "build"))
RUNS = int(os.environ.get("ABLATION_RUNS", "2"))

SWITCHED_ON = {  # rule off by default -> the parameters that switch it on
    "particle rule (50 % of the cluster behind structure)": {"occluded_fraction": 0.5},
}
RULES = {  # rule -> the parameters that switch it off
    "flat-score rule": {"flat_peak": 0.0, "flat_spread": 1.01},
    "reappearance score": {"reappear_score": 0.0},
    "search windows while hidden": {"redetect_windows": 0},
    "speed bound while hidden": {"occluded_speed_factor": 0.0},
    "partly hidden: no learning": {"freeze_fraction": 1.01},
    "structure mask for the appearance model": {"mask_structure": False},
    "box from the class cuboid": {"box_from_cuboid": False},
    "heading from the last frames' displacement": {"heading_frames": 0},
    "first velocities spread": {"init_vel_spread_m": 0.0},
}


def _half(name: str) -> str:
    return "tune" if int(name.rsplit("_", 1)[1]) % 2 == 0 else "held-out"


def _scores(table: dict) -> dict:
    """(sequence, object, appearance, seed) -> f_max of the 3d runs."""
    return {(r["sequence"], r["object"], r["appearance"], r["seed"]): r["f_max"]
            for r in table["per_object"] if r["variant"] == "3d"}


def main(only: list[str]) -> None:
    names = [str(p) for p in sorted((ROOT / "sweep" / "manifests").glob("*.toml"))
             if (ROOT / p.stem / "tracks.parquet").exists()]
    if not names:
        sys.exit(f"no built sweep variant under {ROOT}: run `aatrack sweep 8` first")
    apps = ("dcf", "deep")
    base = _scores(run_all(names, ROOT, RunConfig(runs=RUNS, variants=("3d",), appearance=apps)))
    rows = []
    for rule, change in {**RULES, **SWITCHED_ON}.items():
        if only and not any(o in rule for o in only):
            continue
        other = _scores(run_all(names, ROOT, RunConfig(runs=RUNS, variants=("3d",), appearance=apps,
                                                       params=tuple(change.items()))))
        on, abl = (other, base) if rule in SWITCHED_ON else (base, other)
        for a in apps:
            for half in ("tune", "held-out"):
                keys = [k for k in base if k[2] == a and _half(k[0]) == half]
                d = np.array([on[k] - abl[k] for k in keys])
                per_seq = {}
                for k, x in zip(keys, d):
                    per_seq.setdefault(k[0], []).append(x)
                rows.append({"rule": rule, "change": change, "default": "off" if rule in SWITCHED_ON else "on",
                             "appearance": a, "half": half, "f_on": float(np.mean([on[k] for k in keys])),
                             "f_off": float(np.mean([abl[k] for k in keys])), "gain": float(d.mean()),
                             "gain_se": float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan"),
                             "sequences_gaining": int(sum(np.mean(v) > 0 for v in per_seq.values())),
                             "sequences": len(per_seq), "runs": len(d)})
        print(f"{rule}: " + ", ".join(f"{r['appearance']} {r['half']} {r['gain']:+.4f}" for r in rows if r["rule"] == rule),
              flush=True)
    OUT.mkdir(parents=True, exist_ok=True)
    atomic_write_text(OUT / "ablation_3d.json", json.dumps({"runs": RUNS, "rows": rows}, indent=1))
    lines = ["| rule | measured against | dcf tune | dcf held-out | deep tune | deep held-out |",
             "|---|---|---|---|---|---|"]
    for rule in dict.fromkeys(r["rule"] for r in rows):
        cells = []
        for a in apps:
            for half in ("tune", "held-out"):
                r = next(x for x in rows if x["rule"] == rule and x["appearance"] == a and x["half"] == half)
                cells.append(f"{r['gain']:+.3f} ± {r['gain_se']:.3f} ({r['sequences_gaining']}/{r['sequences']})")
        change = ", ".join(f"{k}={v}" for k, v in {**RULES, **SWITCHED_ON}[rule].items())
        how = "on as" if rule in SWITCHED_ON else "off as"
        lines.append(f"| {rule} | {how} `{change}` | " + " | ".join(cells) + " |")
    lines += ["", f"Gain = pooled f_final with the rule minus without it (paired: same objects and seeds, {RUNS} runs), "
              "± its standard error; (k/n): sequences whose mean gain is positive."]
    atomic_write_text(OUT / "ablation_3d.md", "\n".join(lines) + "\n")
    print(f"wrote {OUT / 'ablation_3d.md'}")


if __name__ == "__main__":
    main(sys.argv[1:])
