"""Read an aatrack export with the toolkits' own loaders; print what they read as JSON.

Runs in the toolkits' environment (``.venv-toolkits``: got10k, vot-toolkit, TrackEval), not the project's:
``python tests/toolkits/load_exports.py FORMAT DIR``. Boxes are lists of [x, y, w, h] (null where absent).
"""

import contextlib
import glob
import io
import json
import os
import sys

import numpy as np


def boxes(a):
    return [None if not np.isfinite(b).all() else [float(v) for v in b] for b in np.atleast_2d(a)]


def got10k(root):
    from got10k.datasets import GOT10k

    ds = GOT10k(root, subset="val", return_meta=True)
    out = {}
    for i, name in enumerate(ds.seq_names):
        img_files, anno, meta = ds[i]
        out[name] = {"images": len(img_files), "boxes": boxes(anno), "absence": meta["absence"].astype(int).tolist(),
                     "cover": meta["cover"].astype(int).tolist(), "cut": meta["cut_by_image"].astype(int).tolist(),
                     "object_class": meta["object_class"]}
    return out


def lasot(root):
    from got10k.datasets import LaSOT

    # got10k 0.1.3's LaSOT class lists its sequences from LaSOT's own split file; give it the export's instead,
    # as the first half of its __init__ does, and read each sequence with its own __getitem__ and _fetch_meta
    ds = LaSOT.__new__(LaSOT)
    ds.root_dir, ds.subset, ds.return_meta = root, "test", True
    ds.anno_files = sorted(glob.glob(os.path.join(root, "*/*/groundtruth.txt")))
    ds.seq_dirs = [os.path.join(os.path.dirname(f), "img") for f in ds.anno_files]
    ds.seq_names = [os.path.basename(os.path.dirname(f)) for f in ds.anno_files]
    out = {}
    for i, name in enumerate(ds.seq_names):
        img_files, anno, meta = ds[i]
        out[name] = {"images": len(img_files), "boxes": boxes(anno),
                     "full_occlusion": np.atleast_1d(meta["full_occlusion"]).astype(int).tolist(),
                     "out_of_view": np.atleast_1d(meta["out_of_view"]).astype(int).tolist()}
    return out


def vot(root):
    from vot.dataset.common import list_sequences, read_sequence
    from vot.region import Special

    out = {}
    for name in list_sequences(root):
        seq = read_sequence(os.path.join(root, name))
        gt = []
        for i in range(len(seq)):
            r = seq.groundtruth(i)
            gt.append(None if isinstance(r, Special) else [r.x, r.y, r.width, r.height])
        out[name] = {"images": len(seq), "boxes": gt, "size": [seq.width, seq.height],
                     "occlusion": [int("occlusion" in seq.tags(i)) for i in range(len(seq))],
                     "absence": [int("absence" in seq.tags(i)) for i in range(len(seq))]}
    return out


def mot(root):
    with contextlib.redirect_stdout(io.StringIO()):  # TrackEval announces the datasets it could not import
        from trackeval.datasets import MotChallenge2DBox
    import shutil
    import tempfile

    trackers = tempfile.mkdtemp()  # the reader wants a tracker: the ground truth itself, outside the export
    os.makedirs(os.path.join(trackers, "gt", "data"))
    with open(os.path.join(root, "seqmap.txt")) as f:
        for seq in f.read().split()[1:]:
            shutil.copy(os.path.join(root, seq, "gt", "gt.txt"), os.path.join(trackers, "gt", "data", seq + ".txt"))
    cfg = MotChallenge2DBox.get_default_dataset_config()
    cfg.update({"GT_FOLDER": root, "TRACKERS_FOLDER": trackers, "SKIP_SPLIT_FOL": True,
                "SEQMAP_FILE": os.path.join(root, "seqmap.txt"), "TRACKERS_TO_EVAL": ["gt"],
                "CLASSES_TO_EVAL": ["pedestrian"], "PRINT_CONFIG": False})
    with contextlib.redirect_stdout(io.StringIO()):
        ds = MotChallenge2DBox(cfg)
    out = {}
    for seq in ds.seq_list:
        raw = ds._load_raw_file(None, seq, is_gt=True)
        rows = []
        for t in range(raw["num_timesteps"]):
            for i, d, c, z in zip(raw["gt_ids"][t], raw["gt_dets"][t], raw["gt_classes"][t],
                                  raw["gt_extras"][t]["zero_marked"]):
                rows.append([t, int(i), *map(float, d), int(c), int(z)])
        out[seq] = {"timesteps": raw["num_timesteps"], "rows": rows}
    return out


if __name__ == "__main__":
    fmt, root = sys.argv[1], sys.argv[2]
    print(json.dumps({"got10k": got10k, "lasot": lasot, "vot": vot, "mot": mot}[fmt](root)))
