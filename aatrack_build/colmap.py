"""The one module that speaks pycolmap: a few small verbs (database, extract, match, map, read)."""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap


@contextlib.contextmanager
def log_to(folder: Path):
    """Send COLMAP's own log to files in ``folder`` instead of the terminal, its errors too (a candidate initial pair
    that does not initialise logs one; the stage says what failed in its own words)."""
    folder.mkdir(parents=True, exist_ok=True)
    log = pycolmap.logging
    old = (log.logtostderr, log.alsologtostderr, log.minloglevel, log.stderrthreshold)
    pycolmap.logging.logtostderr = False
    pycolmap.logging.alsologtostderr = False
    pycolmap.logging.minloglevel = 0
    pycolmap.logging.stderrthreshold = 3  # FATAL only
    pycolmap.logging.set_log_destination(pycolmap.logging.INFO, str(folder / "colmap.INFO."))
    pycolmap.logging.set_log_destination(pycolmap.logging.WARNING, str(folder / "colmap.WARNING."))
    try:
        yield
    finally:
        log.logtostderr, log.alsologtostderr, log.minloglevel, log.stderrthreshold = old


def _reader(camera_model: str, camera_params: list[float], mask_dir: Path | None = None) -> pycolmap.ImageReaderOptions:
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    reader.camera_params = ",".join(f"{p:.6f}" for p in camera_params)
    if mask_dir is not None:
        reader.mask_path = str(mask_dir)  # for image NAME COLMAP reads mask_dir/NAME.png; black: no features
    return reader


def import_images(db: Path, image_dir: Path, names: list[str], camera_model: str, camera_params: list[float]) -> None:
    """Create the database and register the images in the given order with one shared camera.

    Sequential matching pairs follow database image ids, and extraction threads
    finish out of order, so the ids are fixed here first.
    """
    with pycolmap.Database.open(str(db)):
        pass
    pycolmap.import_images(db, image_dir, camera_mode=pycolmap.CameraMode.SINGLE, image_names=names,
                           options=_reader(camera_model, camera_params))


def extract(db: Path, image_dir: Path, names: list[str], camera_model: str, camera_params: list[float],
            max_features: int, threads: int, first_octave: int = -1, mask_dir: Path | None = None,
            max_image_size: int = 0) -> None:
    """SIFT on the CPU for images already in the database (see import_images); ``mask_dir`` holds per-image masks;
    ``max_image_size`` > 0: from the image scaled down to that longer side (the keypoints scaled back)."""
    reader = _reader(camera_model, camera_params, mask_dir)
    ex = pycolmap.FeatureExtractionOptions()
    ex.num_threads = threads
    ex.use_gpu = False
    if max_image_size > 0:
        ex.max_image_size = max_image_size
    ex.sift.max_num_features = max_features
    ex.sift.first_octave = first_octave
    pycolmap.extract_features(db, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=ex, device=pycolmap.Device.cpu)


def set_camera(db: Path, camera_model: str, camera_params: list[float]) -> None:
    """Give the database's one shared camera this model and these (prior) parameters: features and matches do not
    depend on them, so a change of camera model or prior reuses them."""
    with pycolmap.Database.open(str(db)) as d:
        cams = d.read_all_cameras()
        if len(cams) != 1:
            raise ValueError(f"{db}: {len(cams)} cameras; one shared camera expected")
        old = cams[0]
        cam = pycolmap.Camera(model=camera_model, width=old.width, height=old.height, params=list(camera_params))
        cam.camera_id = old.camera_id
        cam.has_prior_focal_length = True
        d.update_camera(cam)


def set_pose_priors(db: Path, positions: dict[str, np.ndarray], sigma: np.ndarray) -> int:
    """Replace the database's pose priors: per image name a position (metres, any Cartesian frame, e.g. east, north,
    altitude) with the diagonal standard deviations ``sigma`` (3,). Returns how many were written."""
    cov = np.diag(np.asarray(sigma, float) ** 2)
    n = 0
    with pycolmap.Database.open(str(db)) as d:
        d.clear_pose_priors()
        for im in d.read_all_images():
            X = positions.get(im.name)
            if X is None or not np.all(np.isfinite(X)):
                continue
            d.write_pose_prior(pycolmap.PosePrior(
                corr_data_id=im.data_id, position=np.asarray(X, float), position_covariance=cov,
                coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN))
            n += 1
    return n


def clear_matches(db: Path) -> None:
    with pycolmap.Database.open(str(db)) as d:
        d.clear_matches()
        d.clear_two_view_geometries()


def feature_counts(db: Path) -> dict[str, int]:
    """Keypoints per image name."""
    with pycolmap.Database.open(str(db)) as d:
        return {im.name: int(d.num_keypoints_for_image(im.image_id)) for im in d.read_all_images()}


def extract_again(db: Path, image_dir: Path, names: list[str], camera_model: str, camera_params: list[float],
                  max_features: int, threads: int, first_octave: int, mask_dir: Path | None = None) -> None:
    """Replace these images' features with SIFT's from ``first_octave``, in a database without matches (matches
    index the keypoints they replace)."""
    import sqlite3

    with pycolmap.Database.open(str(db)) as d:
        if d.num_matches() or d.num_verified_image_pairs():
            raise ValueError(f"{db}: matched already; its features cannot be replaced")
        ids = [(im.image_id,) for im in d.read_all_images() if im.name in set(names)]
    con = sqlite3.connect(db)  # COLMAP's extractor skips an image whose keypoints are stored
    with con:
        con.executemany("DELETE FROM keypoints WHERE image_id = ?", ids)
        con.executemany("DELETE FROM descriptors WHERE image_id = ?", ids)
    con.close()
    extract(db, image_dir, names, camera_model, camera_params, max_features, threads, first_octave, mask_dir)


def image_names_in_db(db: Path) -> list[str]:
    if not db.exists():
        return []
    with pycolmap.Database.open(str(db)) as d:
        return [im.name for im in sorted(d.read_all_images(), key=lambda i: i.image_id)]


def _matching(threads: int) -> pycolmap.FeatureMatchingOptions:
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = threads
    mo.use_gpu = False
    return mo


def match_sequential(db: Path, overlap: int, threads: int, quadratic: bool = False) -> None:
    mo = _matching(threads)
    po = pycolmap.SequentialPairingOptions()
    po.overlap = overlap
    po.quadratic_overlap = quadratic
    po.loop_detection = False
    pycolmap.match_sequential(db, matching_options=mo, pairing_options=po, verification_options=_verification(),
                              device=pycolmap.Device.cpu)


def match_pairs(db: Path, pairs: list[tuple[str, str]], threads: int) -> None:
    """Match and verify these image pairs (by name), no others; pairs the database has matched already are kept."""
    import tempfile

    with tempfile.TemporaryDirectory(dir=Path(db).parent) as d:
        lst = Path(d) / "pairs.txt"
        lst.write_text("".join(f"{a} {b}\n" for a, b in pairs))
        po = pycolmap.ImportedPairingOptions()
        po.match_list_path = str(lst)
        pycolmap.match_image_pairs(db, matching_options=_matching(threads), pairing_options=po, verification_options=_verification(),
                                   device=pycolmap.Device.cpu)


def matched_pairs(db: Path) -> set[tuple[str, str]]:
    """The image pairs (by name, in image id order) the database holds matches for."""
    with pycolmap.Database.open(str(db)) as d:
        name = {im.image_id: im.name for im in d.read_all_images()}
        ids, _ = d.read_num_matches()
    return {tuple(name[i] for i in pycolmap.pair_id_to_image_pair(int(p))) for p in ids}


def _verification() -> pycolmap.TwoViewGeometryOptions:
    """Geometric verification with a fixed RANSAC seed: each pair's result no longer depends on which thread ran it."""
    v = pycolmap.TwoViewGeometryOptions()
    v.ransac.random_seed = 0
    return v


def match_exhaustive(db: Path, threads: int) -> None:
    pycolmap.match_exhaustive(db, matching_options=_matching(threads), device=pycolmap.Device.cpu)


@dataclass(frozen=True)
class MapOptions:
    threads: int = 2
    refine_focal: bool = False
    refine_extra: bool = False
    prior_position: bool = False
    refine_principal_point: bool = False
    seed: int = 0
    global_ba_ratio: float = 1.1
    global_ba_iterations: int = 50
    global_ba_refinements: int = 5
    ignore_redundant_points: bool = False
    init_min_tri_angle_deg: float = 16.0
    global_ba_function_tolerance: float = 0.0
    local_ba_refinements: int = 2
    local_ba_iterations: int = -1
    """-1: the solver's default."""
    image_names: tuple[str, ...] = ()
    """Map only these images (all when empty)."""
    init_pair: tuple[str, ...] = ()
    """Start the model from these two images (by name) instead of the pair COLMAP picks itself."""
    defaults: bool = False


def incremental_map(db: Path, image_dir: Path, out: Path, opt: MapOptions, on_image=None,
                    start_from: Path | None = None) -> dict[int, pycolmap.Reconstruction]:
    """COLMAP's incremental mapping with these options; from the model in ``start_from`` (one model, no other
    started) where given."""
    o = pycolmap.IncrementalPipelineOptions()
    if not opt.defaults:
        o.num_threads = opt.threads
        o.ba_refine_focal_length = opt.refine_focal
        o.ba_refine_principal_point = opt.refine_principal_point
        o.ba_refine_extra_params = opt.refine_extra
        o.use_prior_position = opt.prior_position
        o.use_robust_loss_on_prior_position = True
        o.random_seed = opt.seed
        o.ba_global_frames_ratio = opt.global_ba_ratio
        o.ba_global_points_ratio = opt.global_ba_ratio
        o.ba_global_max_num_iterations = opt.global_ba_iterations
        o.ba_global_max_refinements = opt.global_ba_refinements
        o.ba_global_function_tolerance = opt.global_ba_function_tolerance
        o.ba_local_max_refinements = opt.local_ba_refinements
        o.ba_local_max_num_iterations = opt.local_ba_iterations
        o.mapper.ba_global_ignore_redundant_points3D = opt.ignore_redundant_points
        o.mapper.init_min_tri_angle = opt.init_min_tri_angle_deg
        o.mapper.num_threads = opt.threads
        o.mapper.random_seed = opt.seed
        o.extract_colors = True
        if opt.image_names:
            o.image_names = list(opt.image_names)
        if opt.init_pair:
            with pycolmap.Database.open(str(db)) as d:
                ids = {im.name: im.image_id for im in d.read_all_images()}
            o.init_image_id1, o.init_image_id2 = (ids[n] for n in opt.init_pair)
    else:
        o.num_threads = opt.threads
    out.mkdir(parents=True, exist_ok=True)
    if start_from is not None:
        o.multiple_models = False
        return pycolmap.incremental_mapping(db, image_dir, out, options=o, input_path=start_from,
                                            next_image_callback=on_image)
    return pycolmap.incremental_mapping(db, image_dir, out, options=o, next_image_callback=on_image)


def largest(models: dict[int, pycolmap.Reconstruction]) -> tuple[pycolmap.Reconstruction | None, list[int]]:
    """The model with the most registered images, and the sizes of the others."""
    if not models:
        return None, []
    ranked = sorted(models.values(), key=lambda r: r.num_reg_images(), reverse=True)
    return ranked[0], [r.num_reg_images() for r in ranked[1:]]


def join_overlapping(models: dict[int, pycolmap.Reconstruction], min_common: int) -> dict[int, pycolmap.Reconstruction]:
    """The models joined, largest first, into one where they share at least ``min_common`` registered frames: each is
    brought into the growing model's frame by the similarity its shared frames' poses agree on
    (``_pose_similarity``), its other frames added at their poses and its points added to the model's, one point
    where both triangulated the same feature. Keyed 0 (the joined model) and on for the models left apart. The
    joined model is not adjusted here: ``incremental_map(start_from=...)`` goes on from it."""
    ranked = sorted(models.values(), key=lambda r: r.num_reg_images(), reverse=True)
    if len(ranked) < 2:
        return models
    base, rest = pycolmap.Reconstruction(ranked[0]), ranked[1:]
    while rest:
        other = max(rest, key=lambda r: len(base.find_common_reg_image_ids(r)))
        if not _join(base, other, min_common):
            break
        rest.remove(other)
    return dict(enumerate([base, *rest]))


def _join(into: pycolmap.Reconstruction, other: pycolmap.Reconstruction, min_common: int) -> bool:
    """``other`` added to ``into`` (``join_overlapping``); False, and ``into`` untouched, where they share too few
    frames or no similarity aligns them."""
    common = [a for a, _ in into.find_common_reg_image_ids(other)]
    if len(common) < min_common:
        return False
    sim = _pose_similarity(into, other, common)
    if sim is None:
        return False
    other = pycolmap.Reconstruction(other)
    other.transform(sim)
    for iid in other.reg_image_ids():
        if not into.exists_image(iid):
            im = other.image(iid)
            xy = np.array([p.xy for p in im.points2D], float).reshape(-1, 2)
            into.add_image_with_trivial_frame(pycolmap.Image(name=im.name, keypoints=xy, camera_id=im.camera_id,
                                                             image_id=iid), im.cam_from_world())
    for p in other.points3D.values():
        els = [(e.image_id, e.point2D_idx) for e in p.track.elements]
        ids = sorted({into.image(i).points2D[j].point3D_id for i, j in els if into.image(i).points2D[j].has_point3D()})
        free = [(i, j) for i, j in els if not into.image(i).points2D[j].has_point3D()]
        if ids:  # the same feature triangulated in both: one point, observed in the frames of both
            seen = {e.image_id for e in into.point3D(ids[0]).track.elements}
            for i, j in free:
                if i not in seen:
                    into.add_observation(ids[0], pycolmap.TrackElement(i, j))
                    seen.add(i)
        elif len({i for i, _ in free}) >= 2:
            track = pycolmap.Track()
            for i, j in free:
                track.add_element(i, j)
            into.add_point3D(p.xyz, track, p.color)
    return True


def _pose_similarity(into: pycolmap.Reconstruction, other: pycolmap.Reconstruction, common: list[int]):
    """The similarity that takes ``other``'s frame to ``into``'s from the poses of the frames both registered: the
    rotation their orientations agree on, then scale and shift from their centres (a few frames along a straight
    path fix no rotation about it by their centres alone). None where the centres do not span a baseline."""
    Ra = [into.image(i).cam_from_world().rotation.matrix() for i in common]
    Rb = [other.image(i).cam_from_world().rotation.matrix() for i in common]
    u, _, vt = np.linalg.svd(sum(a.T @ b for a, b in zip(Ra, Rb)))
    R = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt  # other -> into: R_into^T R_other, averaged
    Ca = np.array([into.image(i).projection_center() for i in common])
    Cb = np.array([other.image(i).projection_center() for i in common]) @ R.T
    da, db = Ca - Ca.mean(0), Cb - Cb.mean(0)
    if float((db ** 2).sum()) <= 1e-12:
        return None
    scale = float((da * db).sum() / (db ** 2).sum())
    if scale <= 0:
        return None
    return pycolmap.Sim3d(scale, pycolmap.Rotation3d(R), Ca.mean(0) - scale * Cb.mean(0))


def wide_pairs(db: Path, names: list[str], k: int) -> list[tuple[str, str]]:
    """Up to ``k`` initial pairs for the mapper among ``names``: the verified pairs farthest apart in that list whose
    geometry is an essential or fundamental matrix (a homography's two poses are the ambiguity these avoid) with
    the inliers the mapper asks of an initial pair, the most inliers first, no two starting within half that
    distance of each other."""
    min_inliers = pycolmap.IncrementalMapperOptions().init_min_num_inliers
    where = {n: i for i, n in enumerate(names)}
    ok = {int(pycolmap.TwoViewGeometryConfiguration.CALIBRATED), int(pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED)}
    found = []
    with pycolmap.Database.open(str(db)) as d:
        name = {im.image_id: im.name for im in d.read_all_images()}
        pair_ids, geometries = d.read_two_view_geometries()
    for pid, g in zip(pair_ids, geometries):
        a, b = (name[i] for i in pycolmap.pair_id_to_image_pair(pid))
        n = int(g.inlier_matches.shape[0])
        if a in where and b in where and int(g.config) in ok and n >= min_inliers:
            a, b = sorted((a, b), key=where.get)
            found.append((where[b] - where[a], n, a, b))
    if not found:
        return []
    gap = max(f[0] for f in found)
    out: list[tuple[str, str]] = []
    for _, _, a, b in sorted((f for f in found if f[0] == gap), key=lambda f: -f[1]):
        if len(out) < k and all(abs(where[a] - where[c]) >= gap / 2 for c, _ in out):
            out.append((a, b))
    return out


def write_model(rec: pycolmap.Reconstruction, folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(folder))


def read_model(folder: Path) -> pycolmap.Reconstruction:
    return pycolmap.Reconstruction(str(folder))


def _camera_entries(cam: pycolmap.Camera) -> dict:
    return {"model": cam.model.name, "params": np.asarray(cam.params, float), "width": cam.width,
            "height": cam.height, "intrinsics": [float(cam.focal_length_x), float(cam.focal_length_y),
                                                 float(cam.principal_point_x), float(cam.principal_point_y)]}


def poses(rec: pycolmap.Reconstruction) -> dict[str, dict]:
    """Per registered image name: qvec (w,x,y,z), tvec, centre, camera params and its pinhole intrinsics (fx, fy,
    cx, cy), observations, mean reprojection error."""
    out = {}
    errs: dict[int, list[float]] = {}
    for pid, p in rec.points3D.items():
        for el in p.track.elements:
            errs.setdefault(el.image_id, []).append(p.error)
    for iid, im in rec.images.items():
        if not im.has_pose:
            continue
        T = im.cam_from_world()
        x, y, z, w = T.rotation.quat
        cam = rec.cameras[im.camera_id]
        out[im.name] = {
            "qvec": np.array([w, x, y, z]), "tvec": np.asarray(T.translation, float),
            "centre": np.asarray(im.projection_center(), float), **_camera_entries(cam),
            "observations": int(im.num_points3D), "error": float(np.mean(errs.get(iid, [np.nan]))),
        }
    return out


def register_to_model(db: Path, rec: pycolmap.Reconstruction, names: list[str], seed: int = 0) -> dict[str, dict]:
    """Absolute poses of images that are not in ``rec``, in the entries of ``poses``. An image's 2D-3D
    correspondences come through its verified matches to every image whose features are tied to the model's
    points: the model's own images, then the images registered here (by their inliers), so a frame matched only
    to other non-model frames still finds points (passes until none is added). Each pose is COLMAP's LO-RANSAC and
    refinement with the model's camera and the incremental mapper's own acceptance (at least 30 inliers and a
    quarter of the correspondences within 12 px). Images that fail are left out. The model itself is not
    changed: these images add no observations (``adjust_with_registered`` adds them); each entry's ``inliers``
    maps the image's feature index to the model's point id."""
    mo = pycolmap.IncrementalMapperOptions()
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = mo.abs_pose_max_error
    est.ransac.random_seed = seed
    cam = next(iter(rec.cameras.values()))
    xyz = {pid: p.xyz for pid, p in rec.points3D.items()}
    out: dict[str, dict] = {}
    with pycolmap.Database.open(str(db)) as d:
        ids = {im.name: im.image_id for im in d.read_all_images()}
        # feature index -> point id, per image tied to the model
        tied = {im.name: {k: p.point3D_id for k, p in enumerate(im.points2D) if p.has_point3D()}
                for im in rec.images.values() if im.has_pose}
        todo = [n for n in names if n in ids and n not in tied]
        while todo:
            added = []
            for n in todo:
                i = ids[n]
                feats, pids = [], []
                for m, fmap in tied.items():
                    if not d.exists_two_view_geometry(i, ids[m]):
                        continue
                    for a, b in np.asarray(d.read_two_view_geometry(i, ids[m]).inlier_matches):  # columns: i, m
                        if int(b) in fmap:
                            feats.append(int(a))
                            pids.append(fmap[int(b)])
                if len(feats) < mo.abs_pose_min_num_inliers:
                    continue
                xy = d.read_keypoints(i)[:, :2]
                P2, P3 = xy[feats].astype(float), np.array([xyz[p] for p in pids], float)
                r = pycolmap.estimate_and_refine_absolute_pose(P2, P3, cam, est)
                if r is None or r["num_inliers"] < max(mo.abs_pose_min_num_inliers, mo.abs_pose_min_inlier_ratio * len(P2)):
                    continue
                T, ok = r["cam_from_world"], np.asarray(r["inlier_mask"], bool)
                R, t = T.rotation.matrix(), np.asarray(T.translation, float)
                uv = cam.img_from_cam(P3[ok] @ R.T + t)
                x, y, z, w = T.rotation.quat
                out[n] = {"qvec": np.array([w, x, y, z]), "tvec": t, "centre": -R.T @ t, **_camera_entries(cam),
                          "observations": int(ok.sum()), "error": float(np.mean(np.linalg.norm(uv - P2[ok], axis=1)))}
                inliers = {f: p for f, p, k in zip(feats, pids, ok) if k}
                out[n]["inliers"] = inliers
                added.append((n, inliers))
            if not added:
                break
            tied.update(added)
            todo = [n for n in todo if n not in out]
    return out


def spread_subset(xy: np.ndarray, k: int, width: int, height: int) -> np.ndarray:
    """Indices of at most ``k`` of the image points ``xy`` (N x 2) spread over the image: a grid of about k / 2
    cells of the image's aspect, the first point of every cell taken, then every cell's second, and so on (within a
    cell, in the order given). Sorted; all of them when N <= k."""
    n = len(xy)
    if n <= k:
        return np.arange(n)
    nx = max(1, round(np.sqrt(k / 2 * width / height)))
    ny = max(1, round(np.sqrt(k / 2 * height / width)))
    cx = np.clip((xy[:, 0] * nx / width).astype(int), 0, nx - 1)
    cy = np.clip((xy[:, 1] * ny / height).astype(int), 0, ny - 1)
    cell = cy * nx + cx
    order = np.argsort(cell, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(cell[order]) != 0])
    rank = np.empty(n, int)
    rank[order] = np.arange(n) - np.repeat(starts, np.diff(np.r_[starts, n]))  # a point's place in its cell
    return np.sort(np.lexsort((np.arange(n), rank))[:k])


def adjust_with_registered(db: Path, rec: pycolmap.Reconstruction, registered: dict[str, dict], iterations: int,
                           refine_focal: bool, refine_extra: bool, max_error_px: float = 4.0,
                           max_observations: int = 0) -> int:
    """Add the images ``register_to_model`` registered to ``rec``, at their poses, with their inliers within
    ``max_error_px`` of the model's points as observations (the incremental mapper's own filter), at most
    ``max_observations`` of them an image spread over it (``spread_subset``; 0: all), then adjust every pose, point
    and the focal length (and the radial term with ``refine_extra``) together for at most ``iterations`` (Ceres,
    one thread, a Cauchy loss: the inliers were taken at 12 px). An image ``rec`` already holds (a keyframe the
    mapper left unregistered) is not added and keeps its registered pose. Returns the observations added."""
    cam_id = next(iter(rec.cameras))
    cam = rec.cameras[cam_id]
    added = 0
    with pycolmap.Database.open(str(db)) as d:
        ids = {im.name: im.image_id for im in d.read_all_images()}
        for n, e in registered.items():
            if rec.exists_image(ids[n]):
                continue
            xy = d.read_keypoints(ids[n])[:, :2].astype(float)
            T = pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(e["qvec"])[[1, 2, 3, 0]]), np.asarray(e["tvec"]))
            rec.add_image_with_trivial_frame(pycolmap.Image(name=n, keypoints=xy, camera_id=cam_id, image_id=ids[n]),
                                             T)
            feats = np.array(list(e["inliers"]), int)
            pids = np.array([e["inliers"][f] for f in feats], int)
            X = np.array([rec.point3D(int(p)).xyz for p in pids], float).reshape(-1, 3)
            R = T.rotation.matrix()
            near = np.linalg.norm(cam.img_from_cam(X @ R.T + np.asarray(e["tvec"])) - xy[feats], axis=1) <= max_error_px
            feats, pids = feats[near], pids[near]
            first = np.sort(np.unique(pids, return_index=True)[1])  # one observation of a point per image
            feats, pids = feats[first], pids[first]
            if max_observations:
                keep = spread_subset(xy[feats], max_observations, cam.width, cam.height)
                feats, pids = feats[keep], pids[keep]
            for f, p in zip(feats.tolist(), pids.tolist()):
                rec.add_observation(p, pycolmap.TrackElement(ids[n], f))
            added += len(feats)
    o = pycolmap.BundleAdjustmentOptions()
    o.refine_focal_length = refine_focal
    o.refine_extra_params = refine_extra
    o.refine_principal_point = False
    o.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    o.ceres.solver_options.num_threads = 1
    o.ceres.solver_options.max_num_iterations = iterations
    pycolmap.bundle_adjustment(rec, o)
    return added


def focal_sigma(rec: pycolmap.Reconstruction, refine_extra: bool, max_images: int = 100) -> float | None:
    """The focal length's standard deviation (pixels) that bundle adjustment's covariance gives for the model's
    observations, the other camera parameters refined with it as ``refine_extra`` says: COLMAP's covariance for unit
    pixel noise, scaled by the model's noise per image axis (its mean reprojection error over sqrt(pi/2), the mean of a
    2D Gaussian's norm). It measures how well the images hold the focal length, not any systematic error. A model
    of more than ``max_images`` images is measured on that many evenly spaced, and the figure divided by the square
    root of their ratio (information grows with the frames): on seq0 (887 frames) all of them gave 0.0046 % of the
    focal length in 261 s, 100 of them 0.0049 % in 10 s. None when the estimate fails."""
    ids = sorted(iid for iid, im in rec.images.items() if im.has_pose)
    use = ids if len(ids) <= max_images else [ids[k] for k in np.linspace(0, len(ids) - 1, max_images).round().astype(int)]
    if len(use) < len(ids):  # a copy without the other images' observations (held fixed, they would add information)
        rec = pycolmap.Reconstruction(rec)
        keep = set(use)
        for iid in ids:
            if iid not in keep:
                im = rec.image(iid)
                for k, p in enumerate(im.points2D):
                    if p.has_point3D():
                        if rec.point3D(p.point3D_id).track.length() > 2:
                            rec.delete_observation(iid, k)
                        else:
                            rec.delete_point3D(p.point3D_id)
    cfg = pycolmap.BundleAdjustmentConfig()
    for iid in use:
        cfg.add_image(iid)
    cfg.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    o = pycolmap.BundleAdjustmentOptions()
    o.print_summary = False
    o.refine_focal_length = True
    o.refine_extra_params = refine_extra
    o.refine_principal_point = False
    ba = pycolmap.create_default_ceres_bundle_adjuster(o, cfg, rec)
    cov = pycolmap.estimate_ba_covariance(pycolmap.BACovarianceOptions(), rec, ba)
    cam = rec.camera(next(iter(rec.cameras)))
    C = cov.get_other_params_cov(cam.params) if cov is not None else None  # the block's free entries, focal first
    if C is None or not np.isfinite(C[0, 0]) or C[0, 0] <= 0:
        return None
    return float(np.sqrt(C[0, 0] * len(use) / len(ids)) * rec.compute_mean_reprojection_error() / np.sqrt(np.pi / 2))


def points(rec: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    ids = np.array(sorted(rec.points3D), dtype=np.int64)
    P = [rec.points3D[i] for i in ids]
    return {
        "point_id": ids,
        "xyz": np.array([p.xyz for p in P], float).reshape(-1, 3),
        "rgb": np.array([p.color for p in P], np.uint8).reshape(-1, 3),
        "error": np.array([p.error for p in P], float),
        "track_length": np.array([p.track.length() for p in P], np.int32),
        # image ids follow frame order (images are imported in frame order), so this is a span in frames
        "frame_span": np.array([_span(p) for p in P], np.int32),
    }


def observations(rec: pycolmap.Reconstruction, point_ids: np.ndarray) -> dict[str, np.ndarray]:
    """Every observation of the given points: the point's row in ``point_ids``, the image's name and the pixel."""
    row, name, xy = [], [], []
    names = {iid: im.name for iid, im in rec.images.items()}
    p2d = {iid: im.points2D for iid, im in rec.images.items()}
    for k, pid in enumerate(point_ids):
        for el in rec.points3D[int(pid)].track.elements:
            row.append(k)
            name.append(names[el.image_id])
            xy.append(p2d[el.image_id][el.point2D_idx].xy)
    return {"row": np.asarray(row, np.int64), "image_name": np.asarray(name, object),
            "xy": np.asarray(xy, float).reshape(-1, 2)}


def _span(p) -> int:
    ids = [el.image_id for el in p.track.elements]
    return max(ids) - min(ids)


def version() -> str:
    return f"pycolmap {pycolmap.__version__}"


__all__ = ["os"]
