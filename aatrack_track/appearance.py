"""Appearance models: online discriminative correlation filters that return a dense score map.

The contract every appearance model follows (open for learned trackers such as
ATOM/DiMP): ``init(image, box)``; ``score(image, centre, size) -> ScoreMap``
(a dense similarity map over a search area around ``centre``, its mapping from
map cells to image pixels, the best box and a confidence), optionally searched
over given relative ``scales`` only; ``score_many`` does several search areas of
one image at once; ``update(image, centre, size)`` learns at a position the
caller chooses — the particle filters override the model's own maximum with
their estimate — and may take its sample from the frame's score map, handed
over as ``search``, instead of extracting the patch again. Each takes an
optional ``mask`` (an array over the image, or anything with its ``shape``
that slices and converts like one, at the image's resolution or a coarser
one, 1 where a pixel may be used, 0 where it may not): the 3d filter masks
the structure that stands in front of the object, so an occluder is neither
learnt nor matched. A model may declare the score-map peak it typically shows
on its target (``params.typical_peak``); the particle filters' flat-score and
reappearance thresholds are fractions of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np
from scipy import fft as sfft


@dataclass(frozen=True)
class DCFParams:
    """Hand-crafted-feature DCF preset (every parameter documented where it is declared)."""

    search_scale: float = 3.0
    """Search area side = search_scale x sqrt(w h) of the target."""
    size: int = 160
    """The search area is resampled to size x size pixels; features are pooled in 4 x 4 cells."""
    lam: float = 1e-2
    """Ridge regularisation of the filter."""
    learning_rate: float = 0.1
    """Weight of a new frame in the running filter (pytracking uses 0.01 at 30 fps; at 5 fps targets turn and
    the camera moves far more between frames)."""
    update_every: int = 1
    """Learn every n-th valid frame."""
    update_threshold: float = 0.35
    """Only frames whose confidence reaches this are valid for learning."""
    sigma_factor: float = 0.1
    """Gaussian label width as a fraction of the target size (in cells)."""
    scales: tuple[float, ...] = (0.96, 1.0, 1.04)
    """Relative scales searched each frame."""
    scale_smoothing: float = 0.3
    """Weight of the newly found scale."""
    init_rotations: tuple[float, ...] = (-30.0, -15.0, 15.0, 30.0)
    """Extra training samples at these in-plane rotations (degrees) of the first patch: targets turn."""
    typical_peak: float = 0.63
    """Median score-map peak while tracking (seq1, 10 objects, 3d variant): the particle filters set their
    flat-score and reappearance thresholds as fractions of it."""
    reuse_search: bool = True
    """Learn from the search area's features, shifted to the estimate (in the Fourier domain, as ECO trains on its
    detection sample), when ``update`` is handed the frame's score map and the estimate lies within
    ``reuse_max_shift`` of the map's centre at a side within ``reuse_max_side_change`` of it; otherwise extract a
    patch at the estimate. Saves one feature extraction of every learnt frame: a third of the 3d filter's, a quarter
    of the original's. Side by side on the same build (both models, three variants, five runs; f_final extracting a
    patch -> shifting the search area's features, dcf original / 2d / 3d, then deep): seq0 0.383 / 0.408 / 0.493 ->
    0.409 / 0.407 / 0.505 and 0.446 / 0.482 / 0.537 -> 0.451 / 0.482 / 0.540; seq1 0.373 / 0.408 / 0.514 -> 0.393 /
    0.399 / 0.528 and 0.440 / 0.443 / 0.506 -> 0.440 / 0.452 / 0.515. On a fifth sweep (5600-5603, built after the
    choice and untouched by it; two runs), pooled: dcf 0.541 / 0.553 / 0.639 -> 0.540 / 0.548 / 0.640, deep 0.539 /
    0.562 / 0.611 -> 0.536 / 0.558 / 0.614: the same within the runs' noise, at one extraction fewer. Moving the
    features by whole cells instead, the cells from beyond the search area weighted 0 and the window laid at the
    estimate, lost more seeds of the synthetic car pulling away (``tests/track/test_occlusion_3d.py``, its first ten
    seeds; 3 against 2, and 1 extracting; measured once with code not kept): left out. The two bounds below were set
    before any run, not tuned."""
    reuse_max_shift: float = 0.25
    """... the largest shift as a fraction of the search area's side (the Hann window fades the wrapped-round edge)."""
    reuse_max_side_change: float = 0.05
    """... and the largest relative change of the search area's side."""


@dataclass
class ScoreMap:
    scores: np.ndarray  # (n, n) float32, ~1 at a perfect match
    centre: np.ndarray  # image position of the map's centre cell
    cell_px: float  # image pixels per map cell
    box: np.ndarray  # (x, y, w, h) of the best position at the best scale
    confidence: float
    sample: np.ndarray | None = field(default=None, repr=False)
    """The best scale's windowed, transformed features (the model's own, for ``update(..., search=)``)."""

    def to_pixels(self, ij: np.ndarray) -> np.ndarray:
        """Map cells (row, col) -> image pixels (u, v)."""
        n = self.scores.shape[0]
        ij = np.atleast_2d(ij).astype(float)
        return self.centre + (ij[:, ::-1] - n / 2) * self.cell_px

    def smoothed(self, sigma_px: float) -> "ScoreMap":
        """The map blurred by a Gaussian of sigma_px image pixels (a likelihood with a usable slope), peak kept."""
        sig = max(sigma_px / self.cell_px, 0.5)
        s = cv2.GaussianBlur(np.clip(self.scores, 0, None), (0, 0), sig)
        s *= max(float(self.scores.max()), 1e-6) / max(float(s.max()), 1e-6)
        return ScoreMap(s, self.centre, self.cell_px, self.box, self.confidence, self.sample)

    def local_max(self, uv: np.ndarray, radius_px: float) -> float:
        """Highest score within radius_px of an image position."""
        n = self.scores.shape[0]
        c = (np.asarray(uv, float).reshape(2) - self.centre) / self.cell_px + n / 2
        r = max(radius_px / self.cell_px, 1.0)
        x0, x1 = int(max(c[0] - r, 0)), int(min(c[0] + r + 1, n))
        y0, y1 = int(max(c[1] - r, 0)), int(min(c[1] + r + 1, n))
        if x1 <= x0 or y1 <= y0:
            return 0.0
        return float(self.scores[y0:y1, x0:x1].max())

    def at(self, uv: np.ndarray) -> np.ndarray:
        """Bilinear score at image pixels (N, 2); 0 outside the map."""
        n = self.scores.shape[0]
        c = (np.asarray(uv, float) - self.centre) / self.cell_px + n / 2
        x, y = c[:, 0], c[:, 1]
        ok = (x >= 0) & (y >= 0) & (x <= n - 1) & (y <= n - 1)
        x0 = np.minimum(np.maximum(np.floor(x).astype(int), 0), n - 2)  # np.clip's values at under half its cost
        y0 = np.minimum(np.maximum(np.floor(y).astype(int), 0), n - 2)
        fx, fy = np.minimum(np.maximum(x - x0, 0), 1), np.minimum(np.maximum(y - y0, 0), 1)
        s = self.scores
        v = (s[y0, x0] * (1 - fx) * (1 - fy) + s[y0, x0 + 1] * fx * (1 - fy) + s[y0 + 1, x0] * (1 - fx) * fy
             + s[y0 + 1, x0 + 1] * fx * fy)
        return np.where(ok, v, 0.0)


@lru_cache(maxsize=4)
def _freqs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer frequencies of an (n, n) real FFT's rows (n, 1) and columns (1, n // 2 + 1)."""
    return np.fft.fftfreq(n, 1 / n)[:, None], np.fft.rfftfreq(n, 1 / n)[None, :]


@lru_cache(maxsize=8)
def _cell_index(h: int, w: int, cell: int) -> np.ndarray:
    """Flat index of each pixel's cell (row-major over the n x n cells of the square patch); cached, read-only."""
    n = h // cell
    rows = np.minimum(np.arange(h) // cell, n - 1)
    cols = np.minimum(np.arange(w) // cell, n - 1)
    idx = (rows[:, None] * n + cols[None, :]).ravel().astype(np.int32)
    idx.flags.writeable = False
    return idx


@lru_cache(maxsize=4)
def _bin_offsets(bins: int, nn: int) -> np.ndarray:
    """Start of each signed orientation bin's unsigned histogram in the pooled array ((bin mod bins) x nn)."""
    off = ((np.arange(2 * bins) % bins) * nn).astype(np.int32)
    off.flags.writeable = False
    return off


def features(patch: np.ndarray, cell: int = 4, bins: int = 9) -> np.ndarray:
    """(C, n/cell, n/cell) float32: HOG-like histograms of unsigned gradient orientation (bins channels,
    magnitude-weighted, pooled over cell x cell pixels), grey level and CIELAB colour; zero-mean per channel."""
    p = patch.astype(np.float32) / 255.0
    grey = cv2.cvtColor(p, cv2.COLOR_BGR2GRAY)
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    mag, ang = cv2.cartToPolar(gx, gy)  # angle in [0, 2 pi), to about 0.3 degrees
    a = ang.ravel() * np.float32(bins / np.pi)  # [0, 2 bins]: signed orientation in bins
    lo = a.astype(np.int32)  # truncation is floor here (a >= 0)
    np.minimum(lo, 2 * bins - 1, out=lo)
    frac = a - lo
    n = patch.shape[0] // cell
    nn = n * n
    # pool the magnitude into (bin, cell row, cell col), split linearly between the two nearest unsigned bins; the
    # last bin's upper neighbour is bin 0, pooled into an extra bin and added after (the same sums in the same
    # order as indexing bin 0 directly, without a second pass over the pixels to find them)
    c_idx = _cell_index(patch.shape[0], patch.shape[1], cell)
    i_lo = _bin_offsets(bins, nn)[lo] + c_idx
    m = mag.ravel()
    w_hi = m * frac
    hog = np.bincount(i_lo, m - w_hi, bins * nn)
    hi = np.bincount(i_lo + nn, w_hi, (bins + 1) * nn)
    hi[:nn] += hi[bins * nn:]
    hog += hi[:bins * nn]
    pooled = (hog.reshape(bins, n, n) / (cell * cell)).astype(np.float32)
    norm = np.sqrt(np.sum(np.square(pooled), axis=0)) + 0.05
    lab = cv2.cvtColor(cv2.resize(p, (n, n), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2Lab)  # colour of the cell
    f = np.empty((bins + 3, n, n), np.float32)  # filled in place (15 % faster than stacking, same values)
    np.divide(pooled, norm, out=f[:bins])
    f[bins] = cv2.resize(grey, (n, n), interpolation=cv2.INTER_AREA) * 2
    f[bins + 1] = lab[..., 1] / 30.0
    f[bins + 2] = lab[..., 2] / 30.0
    return f - f.mean(axis=(1, 2), keepdims=True)


def _rfft2(x: np.ndarray) -> np.ndarray:
    """Real 2-D FFT over the last two axes in single precision (the filter only ever needs real responses)."""
    return sfft.rfft2(np.asarray(x, np.float32), axes=(-2, -1))


def _inside(shape, centre, side: float, n: int) -> np.ndarray:
    """(n, n) mask of the feature cells of a search area that lie wholly inside the image. Cells beyond the border
    would hold the border's replicated pixels, which stay where the image ends: learnt into the filter, they hold it
    to the image instead of the target. Masking them (one run, dcf seq0 / seq1): original 0.358 / 0.425 ->
    0.365 / 0.436, 3d 0.422 / 0.512 -> 0.429 / 0.532."""
    H, W = shape[:2]
    k = np.arange(n) * (side / n)
    x0, y0 = centre[0] - side / 2, centre[1] - side / 2
    mx = (x0 + k >= 0) & (x0 + k + side / n <= W)
    my = (y0 + k >= 0) & (y0 + k + side / n <= H)
    return np.outer(my, mx).astype(np.float32)


def _subcell(row: np.ndarray, k: int) -> float:
    """Sub-cell offset of a peak from a parabola through it and its neighbours."""
    if k <= 0 or k >= len(row) - 1:
        return 0.0
    a, b, c = row[k - 1], row[k], row[k + 1]
    d = a - 2 * b + c
    return float(np.clip(0.5 * (a - c) / d, -0.5, 0.5)) if d < 0 else 0.0


class DCF:
    """Multi-channel discriminative correlation filter on hand-crafted features, with scale search."""

    name = "dcf"
    map_stride = 4  # resampled patch pixels per feature cell

    def __init__(self, params: DCFParams = DCFParams()):
        self.p = params
        n = params.size // self.map_stride
        self.n = n
        self.window = np.outer(np.hanning(n), np.hanning(n)).astype(np.float32)
        self.frames_seen = 0

    def _patch(self, image, centre, side, scale=1.0):
        """The search area resampled to size x size pixels (scale: the array's pixels per image pixel)."""
        n = self.p.size
        s = side / n * scale
        M = np.array([[s, 0, (centre[0] - side / 2) * scale], [0, s, (centre[1] - side / 2) * scale]], np.float32)
        return cv2.warpAffine(image, M, (n, n), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)

    def _mask_crop(self, mask, image, centre, side):
        """The mask's cells under the search area and a cell round it (within the mask), float32, with the crop's
        first column and row and the mask's cells per image pixel; None for a search area off the mask."""
        k = mask.shape[1] / image.shape[1]
        c0, r0 = max(int((centre[0] - side / 2) * k) - 1, 0), max(int((centre[1] - side / 2) * k) - 1, 0)
        c1 = min(int((centre[0] + side / 2) * k) + 2, mask.shape[1])
        r1 = min(int((centre[1] + side / 2) * k) + 2, mask.shape[0])
        if c1 <= c0 or r1 <= r0:
            return None, 0, 0, k
        return np.asarray(mask[r0:r1, c0:c1], np.float32), c0, r0, k

    def _mask_patch(self, mask, image, centre, side, crop=None):
        """The caller's mask over the search area, size x size (the mask may be coarser than the image), resampled
        from its crop there (``_mask_crop``): a search area reads a few hundred of the mask's cells, and thresholding
        and warping the whole structure mask took a tenth of the 3d filter's time."""
        crop = crop or self._mask_crop(mask, image, centre, side)
        a, c0, r0, k = crop
        if a is None:  # off the mask: the whole mask, its border replicated
            a, c0, r0 = np.asarray(mask, np.float32), 0, 0
        n = self.p.size
        s = side / n * k
        M = np.array([[s, 0, (centre[0] - side / 2) * k - c0], [0, s, (centre[1] - side / 2) * k - r0]], np.float32)
        return cv2.warpAffine(a, M, (n, n), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)

    def _usable(self, mask, image, centre, side):
        """(n, n) fraction of each feature cell's pixels the caller's mask allows (1 without a mask)."""
        if mask is None:
            return 1.0
        crop = self._mask_crop(mask, image, centre, side)
        if crop[0] is None or crop[0].min(initial=1.0) >= 1.0:  # all usable is the common case
            return 1.0
        return cv2.resize(self._mask_patch(mask, image, centre, side, crop), (self.n, self.n),
                          interpolation=cv2.INTER_AREA)

    def _feat(self, image, centre, side, mask=None):
        return self._feats(image, [(centre, side, mask)])[0]

    def _feats(self, image, areas) -> list[np.ndarray]:
        """Windowed, transformed feature maps of search areas (centre, side, mask), one batch of patches."""
        maps = self._feature_maps([self._patch(image, c, side) for c, side, _ in areas])
        return [_rfft2(f * (self.window * _inside(image.shape, c, side, self.n) * self._usable(mask, image, c, side)))
                for f, (c, side, mask) in zip(maps, areas)]

    def _feature_map(self, patch):
        return features(patch)

    def _feature_maps(self, patches) -> list[np.ndarray]:
        """Feature maps of several patches (a model that batches its forward passes overrides this)."""
        return [self._feature_map(p) for p in patches]

    def init(self, image: np.ndarray, box, mask=None) -> None:
        x, y, w, h = box
        self.size = np.array([w, h], float)
        self.centre = np.array([x + w / 2, y + h / 2])
        n = self.n
        side = self.p.search_scale * np.sqrt(w * h)
        sig = self.p.sigma_factor * n / self.p.search_scale
        yy, xx = np.mgrid[0:n, 0:n] - n // 2
        g = np.exp(-0.5 * (xx ** 2 + yy ** 2) / sig ** 2)
        self.Y = _rfft2(np.fft.ifftshift(g).astype(np.float32))
        X = self._feat(image, self.centre, side, mask)
        self.A = self.Y[None] * np.conj(X)
        self.B = (X * np.conj(X)).real.sum(0) + self.p.lam
        if self.p.init_rotations:
            patch = self._patch(image, self.centre, side)
            inside_px = _inside(image.shape, self.centre, side, self.p.size)  # the patch's pixels within the image
            if mask is not None:  # ... and allowed by the caller's mask
                inside_px = inside_px * (self._mask_patch(mask, image, self.centre, side) > 0.5)
            c = (self.p.size / 2 - 0.5, self.p.size / 2 - 0.5)
            for a in self.p.init_rotations:
                M = cv2.getRotationMatrix2D(c, a, 1.0)
                rot = cv2.warpAffine(patch, M, patch.shape[1::-1], borderMode=cv2.BORDER_REPLICATE)
                inside = cv2.resize(cv2.warpAffine(inside_px, M, patch.shape[1::-1], flags=cv2.INTER_NEAREST),
                                    (n, n), interpolation=cv2.INTER_AREA) > 0.999  # cells wholly in the image
                Xr = _rfft2(self._feature_map(rot) * (self.window * inside))
                self.A += self.Y[None] * np.conj(Xr)
                self.B += (Xr * np.conj(Xr)).real.sum(0) + self.p.lam
            k = 1 + len(self.p.init_rotations)
            self.A /= k
            self.B /= k
        self.peak0 = 1.0
        s = self._respond(X)
        self.peak0 = float(s.max()) or 1.0

    def _shifted(self, sm: ScoreMap | None, centre, side) -> np.ndarray | None:
        """The score map's features moved so that ``centre`` is their centre cell (a phase ramp on the windowed
        sample, the sub-cell shift included, as ECO shifts its detection sample), or None where they do not cover a
        search area of ``side`` there."""
        if sm is None or sm.sample is None:
            return None
        n = self.n
        d = (np.asarray(centre, float) - sm.centre) / sm.cell_px  # cells (x, y)
        far = np.abs(d).max() > self.p.reuse_max_shift * n
        if far or abs(side / (sm.cell_px * n) - 1) > self.p.reuse_max_side_change:
            return None
        ky, kx = _freqs(n)
        return sm.sample * np.exp(2j * np.pi * (ky * d[1] + kx * d[0]) / n).astype(np.complex64)

    def _respond(self, X):
        R = sfft.irfft2((self.A * X).sum(0) / self.B, s=(self.n, self.n), axes=(-2, -1))
        return np.fft.fftshift(R) / self.peak0

    def score(self, image: np.ndarray, centre=None, size=None, mask=None, scales=None) -> ScoreMap:
        """The score map around centre (default: the last position) for a target of size (default: the last
        size), searched over ``scales`` (default: the preset's)."""
        centre = self.centre if centre is None else centre
        size = self.size if size is None else size
        return self.score_many(image, [centre], [size], [mask], scales)[0]

    def score_many(self, image: np.ndarray, centres, sizes, masks, scales=None) -> list[ScoreMap]:
        """Score maps of several search areas of one image, their patches extracted as one batch."""
        scales = self.p.scales if scales is None else tuple(scales)
        sides = [self.p.search_scale * np.sqrt(sz[0] * sz[1]) for sz in map(np.asarray, sizes)]
        X = self._feats(image, [(np.asarray(c, float), side * sc, m)
                                for c, side, m in zip(centres, sides, masks) for sc in scales])
        out = []
        for k, (centre, size, side) in enumerate(zip(centres, sizes, sides)):
            best = None
            for sc, x in zip(scales, X[k * len(scales):(k + 1) * len(scales)]):
                s = self._respond(x).astype(np.float32)
                pk = float(s.max())
                if best is None or pk > best[0]:
                    best = (pk, s, side * sc, sc, x)
            out.append(self._score_map(np.asarray(centre, float), np.asarray(size, float), *best))
        return out

    def _score_map(self, centre, size, pk, s, side, sc, x) -> ScoreMap:
        """The best scale's response -> the score map with its sub-cell peak, the scaled box and the confidence
        (and its features x, for learning)."""
        n = self.n
        i, j = np.unravel_index(np.argmax(s), s.shape)
        cell = side / n
        pos = centre + (np.array([j + _subcell(s[i, :], j), i + _subcell(s[:, j], i)]) - n / 2) * cell
        new_size = size * (1 - self.p.scale_smoothing + self.p.scale_smoothing * sc)
        box = np.r_[pos - new_size / 2, new_size]
        return ScoreMap(s, centre.copy(), cell, box, float(np.clip(pk, 0, 1.5)), x)

    def update(self, image: np.ndarray, centre, size, confidence: float, mask=None, search: ScoreMap | None = None
               ) -> None:
        """Learn at the given position (the caller's estimate), only from valid frames. ``search``: a score map
        of this image; its features, shifted to the estimate, are the sample when they cover it (``reuse_search``)."""
        self.centre = np.asarray(centre, float)
        self.size = np.asarray(size, float)
        if confidence < self.p.update_threshold:
            return
        self.frames_seen += 1
        if self.frames_seen % self.p.update_every:
            return
        side = self.p.search_scale * np.sqrt(self.size[0] * self.size[1])
        X = self._shifted(search, self.centre, side) if self.p.reuse_search else None
        if X is None:
            X = self._feat(image, self.centre, side, mask)
        eta = self.p.learning_rate
        self.A = (1 - eta) * self.A + eta * self.Y[None] * np.conj(X)
        self.B = (1 - eta) * self.B + eta * ((X * np.conj(X)).real.sum(0) + self.p.lam)


@dataclass(frozen=True)
class DeepDCFParams(DCFParams):
    """The same online filter on EfficientNet-Lite0 features (ImageNet weights from the PyPI wheel)."""

    size: int = 128
    """Resampled search patch in pixels; the feature map is size / 4 cells (block 2, stride 4)."""
    learning_rate: float = 0.015
    lam: float = 1e-1
    typical_peak: float = 0.33


class DeepDCF(DCF):
    """DCF on deep features: block 2 (stride 4, 24 channels) and block 4 (stride 8, 40 channels, upsampled)."""

    name = "deep"
    map_stride = 4

    def __init__(self, params: DeepDCFParams = DeepDCFParams()):
        super().__init__(params)
        import torch

        from . import effnet

        self.torch = torch
        self.net = effnet.load()
        self.to_tensor = effnet.to_tensor

    def _feature_map(self, patch):
        """Block 2 and block 4 (upsampled), each normalised by its spread; zero-mean per channel. One patch per
        forward pass: on one CPU thread at 128 x 128 a patch alone cost 4.1 ms and 3.2 ms in a batch of 3, but in
        the tracker (seq1, every object, 3d) batches of 3 made the network's element-wise layers twice as slow (their
        activations outgrow the cache) and the steps 20 % slower."""
        torch = self.torch
        with torch.no_grad():
            o = self.net.features(self.to_tensor(patch), 4)
            a = o[2][0]
            b = torch.nn.functional.interpolate(o[4], size=a.shape[-2:], mode="bilinear", align_corners=False)[0]
            f = torch.cat([a / (a.std() + 1e-6), b / (b.std() + 1e-6)]).numpy()
        return f - f.mean(axis=(1, 2), keepdims=True)


APPEARANCE = {"dcf": (DCF, DCFParams()), "deep": (DeepDCF, DeepDCFParams())}
