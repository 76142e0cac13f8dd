"""Dense structure from a registered neighbour: rectified two-view stereo (OpenCV's semi-global matching).

Sparse SfM points make a canopy solid only where the camera saw it long and from many sides; a drone that
passes a tree in a few seconds, or hovers high above it, leaves a handful of noisy points. Every frame has
registered neighbours, though: with a partner at a useful baseline, rectification and SGBM give a depth for
most textured pixels, and a pixel whose depth lies well in front of the ground (more than the stereo's own
uncertainty, and higher than the depth stage's ``min_height_m`` above the ground) is structure in that frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class StereoParams:
    target_angle_deg: float = 5.0
    """Wanted triangulation angle at the ground (baseline / ground range): depth noise falls with it, matching
    gets harder with it; a few degrees is what aerial stereo pairs use."""
    min_angle_deg: float = 1.5
    """No partner with less than this: its depths would be noisier than the structure it should find."""
    max_offset_frames: int = 40
    """Partners are searched this many frames either side."""
    max_axis_angle_deg: float = 25.0
    """The partner's optical axis turned at most this far from the frame's (rectification distorts beyond)."""
    work_width: int = 640
    """Stereo runs on images scaled to at most this width."""
    disparity_sigma_px: float = 0.5
    """Disparity error assumed for a depth's uncertainty (SGBM is sub-pixel where it matches: on a generated
    hover the depths of canopies erred by 1 %, a third of a pixel)."""
    sigma_k: float = 2.0
    """A pixel is structure when its depth is in front of the ground by more than this many sigmas (and its point
    higher than the depth stage's ``min_height_m`` above the ground)."""
    block: int = 5
    """SGBM block size (odd, pixels of the working image)."""
    max_stretch: float = 5.0
    """The rectified image holds the pixels of frame i that it stretches at most this many times (see
    ``_rectifier``); past it a rectified block spans a single one of the frame's pixels, and the pixels lie next to
    the epipole, where depth from disparity is ill-conditioned. Chosen on the tune half of the first sweep (a
    throwaway harness that reruns the depth and tracks stages on the builds): occlusion F1 of 5002 / 5004 / 5006
    read 0.894 / 0.975 / 0.942 at 3, 0.894 / 0.981 / 0.934 at 5, 0.894 / 0.969 / 0.938 at 8; structure marked on
    5004, the worst, 80.5 / 81.9 / 84.6 %; SGBM's time on 5004, 0.09 / 0.32 / 0.55 s a pair (0.15 s before)."""
    calibration_window: float = 0.12
    """A pair's ground is searched within this fraction of its disparity from where the poses and the built ground
    put it (``ground_offset``): on the generated sweeps' pairs it lay 1-9 % off (sweep_6202's hover pair 4-9 %,
    from its poses; 5804's pairs 1-3 %, from its ground); a disparity 12 % above the ground's is a surface 11 %
    nearer, 3.2 m up under a camera 30 m above the ground, which the window leaves out."""
    max_area: float = 6.0
    """The rectified image holds at most this many times the working image's pixels (SGBM's time and memory grow
    with it); the focal length shrinks past it. On the first sweep and seq0/seq1 the median pair needs 2-5.6 and
    the largest 8.7."""


def partner(i: int, C: np.ndarray, axes: np.ndarray, reg: np.ndarray, range_m: float, p: StereoParams) -> int | None:
    """The registered frame near i whose baseline gives the triangulation angle closest to the target."""
    best, best_cost = None, np.inf
    lo, hi = max(0, i - p.max_offset_frames), min(len(C), i + p.max_offset_frames + 1)
    for j in range(lo, hi):
        if j == i or not reg[j]:
            continue
        ang = np.rad2deg(np.linalg.norm(C[j] - C[i]) / max(range_m, 1e-6))
        if ang < p.min_angle_deg:
            continue
        if np.rad2deg(np.arccos(np.clip(axes[i] @ axes[j], -1, 1))) > p.max_axis_angle_deg:
            continue
        cost = abs(np.log(ang / p.target_angle_deg)) + 0.002 * abs(j - i)
        if cost < best_cost:
            best, best_cost = j, cost
    return best


def _rectifier(K: np.ndarray, Ri: np.ndarray, Ci: np.ndarray, Cj: np.ndarray, size: tuple[int, int],
               max_stretch: float, max_area: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int], float] | None:
    """A rectified camera shared by both frames: x along the baseline (so disparities run along rows and frame
    i is the left image), z as close to frame i's optical axis as that allows. Returns R_rect (world ->
    rectified), K_rect, the homography of frame i, the size and the baseline; None when no pixel of frame i
    rectifies within ``max_stretch`` (a baseline along the optical axis).

    Its focal length squeezes none of frame i's pixels (the least stretched one keeps its size), and the image
    holds the pixels it stretches at most ``max_stretch`` times. A baseline with a large component along the
    optical axis, as on a forward flight with the camera pitched down, puts the epipole in or near the image:
    the pixels round it stretch without bound (their disparity goes to zero, and their depth is ill-conditioned
    anyway) and some rays of frame i point behind the rectified camera. Bounds taken over all of frame i then
    shrank the focal length to fit (on sweep seed 5004 to 0.02-0.6 of frame i's), so that SGBM's block, and the
    halo it puts beside a canopy, covered up to fifty times as many of frame i's pixels. (OpenCV's stereoRectify
    keeps only part of the image in that case too, by its own rule.)"""
    b = Cj - Ci
    B = float(np.linalg.norm(b))
    x = b / B
    z0 = Ri[2]
    z = z0 - (z0 @ x) * x
    if np.linalg.norm(z) < 1e-3:  # the baseline along the optical axis: no rectified camera sees frame i
        return None
    z /= np.linalg.norm(z)
    y = np.cross(z, x)
    Rr = np.stack([x, y, z])
    W, H = size
    M = Rr @ Ri.T @ np.linalg.inv(K)  # frame i's pixel -> direction in the rectified frame
    u, v = np.meshgrid(np.linspace(0, W, 41), np.linspace(0, H, 23))
    d = np.column_stack([u.ravel(), v.ravel(), np.ones(u.size)]) @ M.T
    front = d[:, 2] > 1e-6 * np.linalg.norm(d, axis=1)
    dz = np.where(front, d[:, 2], 1.0)
    p = d[:, :2] / dz[:, None]
    # the Jacobian of p by frame i's pixel, and its singular values (stretch per pixel, before the focal length)
    J = (M[None, :2, :2] * dz[:, None, None] - d[:, :2, None] * M[None, 2:3, :2]) / dz[:, None, None] ** 2
    sv = np.linalg.svd(J, compute_uv=False)
    f = 1.0 / sv[front, 1].min()
    keep = front & (f * sv[:, 0] <= max_stretch)
    if not keep.any():
        return None
    lo, hi = p[keep].min(0), p[keep].max(0)
    area = (hi - lo).prod() * f * f
    if area > max_area:
        f *= np.sqrt(max_area / area)
    Kr = np.array([[f, 0, -lo[0] * f], [0, f, -lo[1] * f], [0, 0, 1.0]])
    out = (int(np.ceil((hi[0] - lo[0]) * f)) + 1, int(np.ceil((hi[1] - lo[1]) * f)) + 1)
    Hi = Kr @ Rr @ Ri.T @ np.linalg.inv(K)
    return Rr, Kr, Hi, out, B


def _match(img_i: np.ndarray, img_j: np.ndarray, K: np.ndarray, Ri, ti, Rj, tj, uv: np.ndarray, p: StereoParams):
    """SGBM disparities of the pair (i, j) at pixels uv of frame i (NaN where no match), with where the pixels lie
    in the rectified image and the rectification (focal length, baseline, rotation); None without one.

    A match counts only where both SGBM blocks lie on their own image's pixels: past an image's edge the
    rectified image is the warp's black fill, and SGBM returns a disparity there all the same. On sweep seed 5004
    (one frame's stereo against its truth depth, a throwaway script), among the cells kept as structure the share
    whose depth is within 10 % of the truth went 0.44 -> 0.86 in the left tenth of frame 20, 0.79 -> 0.95 in the
    rest of it, 0.69 -> 0.97 in frame 100."""
    H, W = img_i.shape[:2]
    s = min(1.0, p.work_width / W)
    size = (int(round(W * s)), int(round(H * s)))
    Ks = K.copy()
    Ks[:2] *= s
    gi = cv2.resize(cv2.cvtColor(img_i, cv2.COLOR_BGR2GRAY), size, interpolation=cv2.INTER_AREA)
    gj = cv2.resize(cv2.cvtColor(img_j, cv2.COLOR_BGR2GRAY), size, interpolation=cv2.INTER_AREA)
    Ci, Cj = -Ri.T @ ti, -Rj.T @ tj
    rect = _rectifier(Ks, Ri, Ci, Cj, size, p.max_stretch, p.max_area * size[0] * size[1])
    if rect is None:
        return None
    Rr, Kr, Hi, out, B = rect
    Hj = Kr @ Rr @ Rj.T @ np.linalg.inv(Ks)
    r1 = cv2.warpPerspective(gi, Hi, out, flags=cv2.INTER_LINEAR)
    r2 = cv2.warpPerspective(gj, Hj, out, flags=cv2.INTER_LINEAR)
    # where each rectified image holds its own pixels, less half a block: a block reaching past an image's edge
    # compares against the warp's black fill, and SGBM finds a disparity there all the same
    one = np.full(gi.shape, 255, np.uint8)
    kern = np.ones((p.block, p.block), np.uint8)
    own1 = cv2.erode(cv2.warpPerspective(one, Hi, out, flags=cv2.INTER_NEAREST), kern) > 0
    own2 = cv2.erode(cv2.warpPerspective(one, Hj, out, flags=cv2.INTER_NEAREST), kern) > 0
    f = float(Kr[0, 0])
    n_d = 16 * int(np.clip(np.ceil(f * B / 8.0 / 16), 2, 12))  # up to f·B / 8 m: structure 8 m from the camera
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=n_d, blockSize=p.block, P1=8 * p.block ** 2,
                                 P2=32 * p.block ** 2, disp12MaxDiff=1, uniquenessRatio=10, speckleWindowSize=60,
                                 speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM)
    disp = sgbm.compute(r1, r2).astype(np.float32) / 16.0
    q = np.column_stack([uv * s, np.ones(len(uv))]) @ Hi.T
    with np.errstate(divide="ignore", invalid="ignore"):
        ur, vr = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
    ok = (q[:, 2] > 0) & (ur >= 0) & (ur < out[0] - 1) & (vr >= 0) & (vr < out[1] - 1)
    d = np.full(len(uv), np.nan, np.float32)
    d[ok] = disp[vr[ok].astype(int), ur[ok].astype(int)]
    d[d <= 0.5] = np.nan
    # a match counts only where both blocks lie on their images' own pixels
    k = np.flatnonzero(ok & np.isfinite(d))
    row, u2 = vr[k].astype(int), np.round(ur[k] - d[k]).astype(int)
    own = own1[row, ur[k].astype(int)] & (u2 >= 0) & own2[row, np.maximum(u2, 0)]
    d[k[~own]] = np.nan
    return {"d": d, "ur": ur, "vr": vr, "Kr": Kr, "B": B, "Rr": Rr, "Ci": Ci}


def depth_at(img_i: np.ndarray, img_j: np.ndarray, K: np.ndarray, Ri, ti, Rj, tj, uv: np.ndarray,
             p: StereoParams, z_ground: np.ndarray | None = None,
             ground_ratio: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """z-depth (camera i) and its sigma at pixels uv of frame i from the pair (i, j); NaN where no match
    (``_match``).

    With ``z_ground`` (the ground's z-depth in camera i per pixel) the pair is calibrated on the ground it sees
    (``ground_offset``), less the error every pair of the sequence shares, ``ground_ratio`` (``ground_ratio``)."""
    nan = np.full(len(uv), np.nan, np.float32)
    m = _match(img_i, img_j, K, Ri, ti, Rj, tj, uv, p)
    if m is None:
        return nan, nan
    d, ur, vr, Kr, B, Rr, Ci = m["d"], m["ur"], m["vr"], m["Kr"], m["B"], m["Rr"], m["Ci"]
    f = float(Kr[0, 0])
    if z_ground is not None:
        d = (d - ground_offset(m, uv, z_ground, K, Ri, ti, p)[0]) * ground_ratio
    with np.errstate(divide="ignore", invalid="ignore"):
        Zr = f * B / d
        Xr = np.column_stack([(ur - Kr[0, 2]) / f * Zr, (vr - Kr[1, 2]) / f * Zr, Zr])
        Xw = Ci + Xr @ Rr
        z = Xw @ Ri[2] + ti[2]
        sigma = Zr ** 2 * p.disparity_sigma_px / (f * B) * (z / Zr)
    return z, sigma


def ground_ratio(img_i: np.ndarray, img_j: np.ndarray, K: np.ndarray, Ri, ti, Rj, tj, uv: np.ndarray,
                 p: StereoParams, z_ground: np.ndarray) -> float:
    """The pair's measured disparity of its ground over the disparity its poses give that ground (the peak of
    ``ground_offset``); NaN without a rectification or ground enough."""
    m = _match(img_i, img_j, K, Ri, ti, Rj, tj, uv, p)
    return float("nan") if m is None else ground_offset(m, uv, z_ground, K, Ri, ti, p)[1]


def ground_offset(m: dict, uv: np.ndarray, z_ground: np.ndarray, K: np.ndarray, Ri, ti,
                  p: StereoParams) -> tuple[np.ndarray, float]:
    """The pair's disparity error, measured on its ground (``m``, a ``_match``): an affine function of the
    rectified pixel fitted to the measured disparities less the ground's, robustly (most pixels see the ground;
    structure, nearer, is the outliers), and the ratio of measured to ground disparity it gives in the middle.

    Two poses a short baseline apart carry an error of a few hundredths of a degree in their relative rotation,
    and over a baseline of a metre that is pixels of disparity: a generated hover's pair (sweep_6202,
    frames 85 and 53, 0.96 m apart at 31 m) read its whole ground 4-9 % near, and a strip of road 3-4 m "high"
    became structure in every frame. An error of rotation adds a disparity that is constant (about the rectified
    camera's y axis) or linear in the row (about its z axis), and one of the baseline's length scales it, so the
    affine function takes out what the poses put in; what stands above the ground stays above it.

    What every pair of a sequence reads alike is not the poses' error but the built ground's (a field a metre
    off, a scale): ``depth_at`` puts that part back (``ground_ratio``), so correct poses keep their points where
    they are and the pairs' points still meet in the voxels."""
    from scipy.optimize import least_squares

    d, ur, vr, Ci, Rr = m["d"], m["ur"], m["vr"], m["Ci"], m["Rr"]
    fB = float(m["Kr"][0, 0]) * m["B"]
    rays = np.column_stack([(uv - K[:2, 2]) / np.diag(K)[:2], np.ones(len(uv))])
    with np.errstate(invalid="ignore"):
        zr = ((rays * z_ground[:, None] - ti) @ Ri - Ci) @ Rr[2]  # the ground's depth in the rectified camera
        dg = fB / zr
    ok = np.isfinite(d) & np.isfinite(dg) & (zr > 0)
    out = np.zeros(len(d))
    if ok.sum() < 50:
        return out, np.nan
    u0, v0 = float(np.median(ur[ok])), float(np.median(vr[ok]))

    def design(sel):  # thousands of pixels from the middle: a well-scaled fit
        return np.column_stack([np.ones(sel.sum()), (ur[sel] - u0) / 1000.0, (vr[sel] - v0) / 1000.0])

    r = d[ok] - dg[ok]
    # start from the ground's peak: the commonest ratio of measured to ground disparity within the window (where
    # structure covers half a frame, its disparities outnumber the ground's, and the median lies among them)
    q = d[ok] / dg[ok]
    w = p.calibration_window
    hist, edges = np.histogram(q, bins=np.linspace(1 - w, 1 + w, int(round(2 * w / 0.005)) + 1))
    hist = np.convolve(hist, np.ones(3), "same")
    q0 = 0.5 * (edges[np.argmax(hist)] + edges[np.argmax(hist) + 1])
    x0 = np.array([(q0 - 1) * float(np.median(dg[ok])), 0.0, 0.0])
    A = design(ok)
    fit = least_squares(lambda x: A @ x - r, x0, loss="cauchy", f_scale=p.disparity_sigma_px)
    out[np.isfinite(ur) & np.isfinite(vr)] = design(np.isfinite(ur) & np.isfinite(vr)) @ fit.x
    return out, 1 + fit.x[0] / float(np.median(dg[ok]))
