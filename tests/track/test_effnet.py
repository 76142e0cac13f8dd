"""The EfficientNet-Lite0 weights from the wheel are the real ImageNet weights."""

import json

import cv2
import numpy as np
import torch

from aatrack_track import effnet

from ..conftest import SAMPLE


def _car_crops(limit=60):
    d = json.loads((SAMPLE / "annotations.json").read_text())
    crops = []
    for r in d["annotations"]:
        im = cv2.imread(str(SAMPLE / "images" / r["image_name"]))
        for b in r["bbox"]:
            if b["class"] != 1 or b["width"] < 60:
                continue
            x, y, w, h = b["left"], b["top"], b["width"], b["height"]
            s = int(max(w, h) * 1.15)
            cx, cy = x + w // 2, y + h // 2
            crops.append(cv2.resize(im[max(cy - s // 2, 0):cy + s // 2, max(cx - s // 2, 0):cx + s // 2], (224, 224)))
            if len(crops) >= limit:
                return crops
    return crops


def _vehicle_hits(model, crops):
    hits = 0
    for c in crops:
        with torch.no_grad():
            top = torch.topk(model(effnet.to_tensor(c))[0], 5).indices.tolist()
        hits += bool(set(top) & effnet.VEHICLE_CLASSES)
    return hits / len(crops)


def test_car_crops_classify_as_road_vehicles():
    crops = _car_crops()
    real = _vehicle_hits(effnet.load(), crops)
    torch.manual_seed(0)
    rnd = _vehicle_hits(effnet.EfficientNetLite0().eval(), crops)
    # measured on all 187 car crops of the sample: 59 % with the wheel's weights, 0 % with random ones
    assert real >= 0.4 and rnd <= 0.1


def test_feature_map_shapes():
    o = effnet.load().features(effnet.to_tensor(np.zeros((128, 128, 3), np.uint8)), 4)
    assert tuple(o[2].shape) == (1, 24, 32, 32) and tuple(o[4].shape) == (1, 40, 16, 16)


def test_folded_batch_norms_give_the_trained_networks_features():
    crops = [cv2.resize(c, (128, 128)) for c in _car_crops(8)]
    x = torch.cat([effnet.to_tensor(c) for c in crops])
    with torch.no_grad():
        a, b = effnet.load_weights().features(x, 4), effnet.load().features(x, 4)
    for k in (2, 4):  # the blocks the deep model reads; rounding only (measured: 1e-6 of the largest value)
        assert float((a[k] - b[k]).abs().max()) <= 1e-4 * float(a[k].abs().max())
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in effnet.load().modules())
