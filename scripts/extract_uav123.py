"""Extract UAV123@10fps sequences from a copy of the public ARCF-tracker repository into OTB-layout folders.

    python scripts/extract_uav123.py GIT_DIR OUT [NAME ...]

GIT_DIR is the repository's git directory (a bare copy works: files are read with ``git show``), OUT a data
folder outside this repository. Each sequence becomes ``OUT/NAME/img/000001.jpg ...`` and
``OUT/NAME/groundtruth_rect.txt`` (one x,y,w,h a frame, NaN where the target is absent), which ``aatrack track
OUT/NAME`` reads. The repository ships its sequences as ``seq/<video>/000001.jpg ...`` with the boxes in
``seq/<name>.txt``; a name with a part suffix (``truck4_2``) starts at the frame its demo configuration gives
(``configSeqs_demo_for_ARCF.m``: truck4_2 from frame 193). The frames' licence is not stated: never commit them.
Default NAMEs: every sequence of the demo configuration.

    python scripts/extract_uav123.py GIT_DIR OUT --video truck4

writes the whole video instead (``OUT/truck4/img/`` with every frame of its parts, and ``groundtruth_rect.txt``
joining the parts' boxes; where two parts share a frame the first part's box is kept): the input of the
``truck4`` build (``data_manifests/examples/uav123_truck4.toml``).
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path


def git(gd: str, *args: str) -> bytes:
    r = subprocess.run(["git", "--git-dir", gd, *args], capture_output=True)
    if r.returncode:
        sys.exit(f"{gd}: git {' '.join(args)}: {r.stderr.decode().strip()}")
    return r.stdout


def sequences(gd: str) -> dict[str, tuple[str, int, int]]:
    """name -> (video folder, first frame, last frame), from the demo configuration."""
    cfg = git(gd, "show", "HEAD:configSeqs_demo_for_ARCF.m").decode()
    out = {}
    for m in re.finditer(r"struct\('name','(\w+)','path','[.\\/]*seq[\\/](\w+)[\\/]*','startFrame',(\d+),'endFrame',(\d+)",
                         cfg):
        out[m.group(1)] = (m.group(2), int(m.group(3)), int(m.group(4)))
    return out


def extract(gd: str, out: Path, name: str, video: str, first: int, last: int) -> Path:
    boxes = git(gd, "show", f"HEAD:seq/{name}.txt").decode().split()
    n = min(len(boxes), last - first + 1)
    d = out / name
    (d / "img").mkdir(parents=True, exist_ok=True)
    for i in range(n):
        src = f"HEAD:seq/{video}/{first + i:06d}.jpg"
        (d / "img" / f"{i + 1:06d}.jpg").write_bytes(git(gd, "show", src))
    (d / "groundtruth_rect.txt").write_text("\n".join(boxes[:n]) + "\n")
    return d


def extract_video(gd: str, out: Path, video: str, seqs: dict) -> Path:
    parts = sorted((first, last, name) for name, (v, first, last) in seqs.items() if v == video)
    if not parts:
        sys.exit(f"{gd}: no sequence of video {video!r} in configSeqs_demo_for_ARCF.m")
    last = max(p[1] for p in parts)
    box: dict[int, str] = {}
    for first, end, name in parts:
        for i, b in enumerate(git(gd, "show", f"HEAD:seq/{name}.txt").decode().split()[:end - first + 1]):
            box.setdefault(first + i, b)
    d = out / video
    (d / "img").mkdir(parents=True, exist_ok=True)
    for k in range(1, last + 1):
        (d / "img" / f"{k:06d}.jpg").write_bytes(git(gd, "show", f"HEAD:seq/{video}/{k:06d}.jpg"))
    (d / "groundtruth_rect.txt").write_text("\n".join(box.get(k, "NaN,NaN,NaN,NaN") for k in range(1, last + 1)) + "\n")
    return d


def main(argv: list[str]) -> None:
    if len(argv) < 2:
        sys.exit(__doc__)
    gd, out, names = argv[0], Path(argv[1]), argv[2:]
    seqs = sequences(gd)
    if names[:1] == ["--video"] and len(names) == 2:
        print(f"wrote {extract_video(gd, out, names[1], seqs)}")
        return
    for name in names or sorted(seqs):
        if name not in seqs:
            sys.exit(f"{gd}: no sequence {name!r} in configSeqs_demo_for_ARCF.m (have {', '.join(sorted(seqs))})")
        d = extract(gd, out, name, *seqs[name])
        print(f"wrote {d}")


if __name__ == "__main__":
    main(sys.argv[1:])
