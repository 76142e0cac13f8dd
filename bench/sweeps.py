"""The sweeps side by side: ``python -m bench.sweeps [ROOT ...]`` (default ``build``, ``build/fresh``, ``build/third``).

Reads each built sweep's ``sweep/report.json`` (``aatrack sweep``) and writes ``bench/out/sweeps.{json,md}``:
per truth check, its bar, the median and the worst over every variant of every sweep, how many variants miss it,
and how many hold every bar. The README's sweep row comes from here.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from aatrack_build.sweep import SIGNED
from aatrack_core.fsutil import atomic_write_text

OUT = Path(__file__).resolve().parent / "out"
ROOTS = ("build", "build/fresh", "build/third")


def summary(reports: list[dict]) -> dict:
    limits, lower = reports[0]["limits"], reports[0]["lower_bound"]
    variants = [v for r in reports for v in r["variants"]]
    out = {"variants": len(variants), "hold_every_bar": sum(1 for v in variants if v.get("built") and not v["misses"]),
           "figures": {}}
    for k, bar in limits.items():
        vals = [v["figures"][k] for v in variants if v.get("built") and v["figures"].get(k) is not None]
        mag = [abs(x) if k in SIGNED else x for x in vals]
        worst = min(mag) if lower[k] else max(mag)
        misses = sum(1 for x in mag if (x < bar if lower[k] else x > bar))
        out["figures"][k] = {"bar": bar, "at_least": lower[k], "median": float(np.median(vals)), "worst": float(worst),
                             "misses": misses, "n": len(vals)}
    return out


def main(roots: list[str]) -> None:
    roots = roots or [r for r in ROOTS if (Path(r) / "sweep" / "report.json").exists()]
    if not roots:
        sys.exit("no sweep report: run `aatrack sweep 8` first")
    s = summary([json.loads((Path(r) / "sweep" / "report.json").read_text()) for r in roots])
    s["roots"] = roots
    OUT.mkdir(parents=True, exist_ok=True)
    atomic_write_text(OUT / "sweeps.json", json.dumps(s, indent=1))
    lines = [f"{s['variants']} variants ({', '.join(roots)}); {s['hold_every_bar']} hold every bar.", "",
             "| figure | bar | median | worst | variants missing |", "|---|---|---|---|---|"]
    for k, f in s["figures"].items():
        lines.append(f"| {k} | {'≥' if f['at_least'] else '≤'} {f['bar']:g} | {f['median']:.3g} | {f['worst']:.3g} | "
                     f"{f['misses']} of {f['n']} |")
    atomic_write_text(OUT / "sweeps.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main(sys.argv[1:])
