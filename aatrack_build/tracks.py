"""Stage ``tracks``: link AU-AIR detections into tracks with identities, keep the moving ones, flag occlusions.

Detections are compared where motion is physical: each box centre is cast onto
a plane at the height of a vehicle's middle above the ground plane, in metres,
so a panning or circling camera does not break identities. Tracks follow a
constant-velocity model; frame-to-frame assignment is a Hungarian matching
(scipy) on predicted ground distance, gated by a radius that grows while a
track is hidden. Gaps are bridged with boxes interpolated along the ground
path and projected back. Occlusion evidence per frame: a gap the object could
have been seen in, or scene structure hiding at least a tenth of the object's
pixels (its cuboid ray-cast against the depth map's structure, refitted to the
detection box first); optionally an overlapping nearer box.

A detection box cut short of the expected box, with structure within 8 px of it, was evidence too until the
stereo structure made the depth maps solid. On those maps (the tracks stage rerun on the first sweep's builds
and seq0/seq1 with the squeeze-free rectification's depth, a throwaway harness) the rows it alone flagged were 6
occluded and 22 not (their truth 0.99-1.0 visible), and the tune half settled it: 5006 lost 11 false flags and
no true one (occlusion F1 0.934 -> 0.957), 5002 and 5004 did not change (0.894, 0.981). Held-out: 5001 0.868 ->
0.875, 5007 0.871 -> 0.873, 5003 and 5005 unchanged (0.930, 0.918); seq0 0.899 -> 0.903, seq1 0.906 -> 0.900
(three of its flags were true). A shrunken box still lowers a row's ``visible_fraction``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.optimize import linear_sum_assignment

from aatrack_core import manifest as mf
from aatrack_core import schema
from aatrack_core.depth import DepthMaps
from aatrack_core.fsutil import atomic_write_text
from aatrack_core.geometry import intrinsics_matrix, project, qvec_to_rotmat
from aatrack_core.ground import FLAT, Ground
from aatrack_core.layout import Layout
from aatrack_core.ui import info, progress
from aatrack_core.vehicles import CLASS_DIMS

@dataclass(frozen=True)
class Config:
    centre_height_frac: float = 0.5
    """A box's centre is cast onto the surface this fraction of its class's height above the ground (a vehicle's
    middle: a car's 0.73 m, a bus's 1.55 m; at 0.75 m for every class a truck's cast missed its footprint's centre
    by 0.41 m against 0.18, median on sweep_5801's true cameras). Occlusion F1, the tracks stage of the first and
    sixth sweeps' builds and seq0/seq1 rerun, 0.75 m -> half the height: tune half 5002 0.889 -> 0.913, 5800 0.888
    -> 0.894, 5802 0.819 -> 0.826, 5006 0.959 -> 0.956, the other three within 0.001; held-out 5801 0.774 -> 0.797,
    5805 0.841 -> 0.866, 5003 0.935 -> 0.946, 5807 0.841 -> 0.850, 5803 0.894 -> 0.896, 5001 0.889 -> 0.882, 5007
    0.890 -> 0.878; seq0 0.896 -> 0.896, seq1 0.892 -> 0.897; IDF1 5805 0.964 -> 0.970, 5807 0.806 -> 0.805."""
    gate_m: float = 2.5
    """Largest distance between a track's predicted position and a detection in the next frame."""
    gate_growth_ms: float = 3.0
    """Extra gate radius per second a track has been hidden (0.6 m a frame at 5 fps): how far a vehicle's speed
    may have changed the prediction, as a speed."""
    velocity_smoothing: float = 0.5
    """Weight of the newest velocity measurement (exponential smoothing)."""
    stitch_max_s: float = 6.0
    """Tracklets are stitched across hidden stretches up to this long (seconds of the object's motion, so the
    same at any frame rate) ... 15 s was measured (the tracks stage of the sweeps' builds rerun, with the speed
    test against the ends' mean that ``stitch_speed_slack_ms`` describes): on the tune half
    5004 IDF1 0.952 -> 0.964 and occlusion F1 0.825 -> 0.899, 5006 moving recall 0.889 -> 1.0 (cars in a hover's
    parking lot hidden under trees for 10-14 s); held out, 5007 recall 0.944 -> 1.0, but 5005 IDF1 0.842 -> 0.779
    and seq0 occlusion F1 0.897 -> 0.842, moving recall 0.970 -> 0.955: over a longer gap the straight chord the
    veto and the speed test assume is no longer the path (wrong joins on seq0's roundabout after 7 and 13 s).
    With the interval test, 15 s against 6 s: 5004 and 5006 gain the same, but seq0 occlusion F1 0.896 -> 0.843,
    5001 IDF1 0.908 -> 0.874, 5005 0.885 -> 0.821. 8 s and 10 s (the tracks stage of 45 sweep builds and seq0/seq1
    rerun on their calibrated depth maps): held-out 6207 IDF1 0.969 -> 0.998 and 6203 0.920 -> 0.946 at both, but
    on the tune half 5800 0.932 -> 0.666, 5802 0.975 -> 0.898 and 5902 0.970 -> 0.917 at 8 s (wrong joins), and the
    tune half's bars missed 25 -> 26 and 27."""
    stitch_speed_slack_ms: float = 3.0
    """... when the speed needed to bridge the gap is at most this above the faster of the tracklets' own speeds
    at the joined ends ...
    A vehicle whose speed changes monotonically over the gap averages a speed between its speeds at the two
    ends, so the test is against that interval, widened by this and ``stitch_speed_drop_ms`` for the end speeds'
    error (a two-detection tracklet's speed is one displacement's jitter). Against the ends' mean speed instead,
    which it replaced, a car seen at 7 m/s then for two frames at an apparent 2 m/s could not be joined 8 frames on
    at 7.7 m/s. With
    the interval (the tracks stage of the sweeps' builds rerun): held-out 5005 moving recall 0.833 -> 1.0, precision
    0.833 -> 0.857, IDF1 0.842 -> 0.885, 5007 occlusion F1 0.875 -> 0.884, seq0 IDF1 0.966 -> 0.978; no other figure
    of the twelve variants, seq0 or seq1 moves by more than 0.003."""
    stitch_speed_drop_ms: float = 4.0
    """... or below the slower of them by at most this (a chord around the ring is shorter than the path) ..."""
    stitch_position_error_m: float = 1.0
    """... the distance across the gap given this much slack for the error of the two cast positions it joins
    (the speed limits above then hold up to this over the gap's time). A tracklet ends and begins where its box is
    cut, by a tree or the image border, and the centre of a box of the visible part lies up to half a vehicle from
    the true one: sweep_5904's car jumped 2.0 m between two consecutive frames as a canopy's edge cut its box anew
    (9.9 m/s needed against 3.3 and 5.2 at the ends), and its two halves stayed apart. The slack shrinks with the
    gap, so a long gap's speed test is as before. Chosen on the tune half (the tracks stage of the sixth and
    seventh sweeps' builds rerun, 0 -> 1 m): IDF1 5904 0.932 -> 1.000, 5806 0.947 -> 0.949, the other six the
    same; 2.5 m (linking's gate) gains the same there. Held-out: 1 m changes nothing; 2.5 m 5907 0.969 -> 0.971,
    5803 occlusion F1 0.906 -> 0.908. seq1 IDF1 0.984 -> 0.995 at both, seq0 the same; on the first sweep nothing
    moves at 1 m. No figure lower but 5904's occlusion F1 (0.957 -> 0.953). It is 1 m, not 2.5: at 2.5 m a gap
    of 1.6 s that needs 11 m/s between ends seen at 7 m/s would be joined."""
    stitch_cut_error: bool = True
    """... grown by each joined end's own error where its box is cut, by a canopy or the image border
    (``cut_centre_errors``): a 1 m slack is a whole box's."""
    stitch_max_turn_deg: float = 90.0
    """... the chord across the gap within this angle of each tracklet's heading (a car on a 10 m roundabout
    turns 170 degrees in 6 s at 5 m/s: its chord lies 85 degrees off either heading). Set from that, not from
    data; measured: IDF1 on the tune half unchanged but for seed 5006 (0.974 -> 0.977), held-out 5001 0.895 ->
    0.908, 5007 0.949 -> 0.954, 5101 0.924 -> 0.965; the third sweep 5204 0.929 -> 0.944, 5202 0.983 -> 0.970;
    seq0 0.939 -> 0.966 (seq1 0.977 both) ..."""
    stitch_heading_min_speed_ms: float = 1.0
    """... where the tracklet moves at least this fast (slower, its heading is the boxes' jitter) ..."""
    stitch_max_colour: float = 25.0
    """... and their mean colours (CIELAB) differ by less than this."""
    # Measured (generated truth): with the "could it have been hidden" veto the speed and colour limits could be
    # widened from 1.5 m/s and 12 to these: seq0 IDF1 0.90 -> 0.92, occlusion F1 0.77 -> 0.81; seq1 IDF1 0.96 -> 0.99.
    stitch_max_unexplained_frac: float = 0.2
    """... and at most this fraction of the gap's frames (plus one) would have shown the object in plain view:
    well inside the image, big enough to detect and not behind structure in the depth map."""
    stitch_hidden_any_gap: bool = True
    """A gap longer than ``stitch_max_s`` may still be joined where the vehicle drove into it and out of it (both
    ends at ``stitch_heading_min_speed_ms`` or faster) and, moving straight across it, it would have stayed in the
    view in every frame (inside the image and big enough to detect), behind structure but for the veto's
    ``stitch_max_unexplained_frac``: a vehicle that was in the view all along and hidden by the canopy or building
    in front of it could not have been anywhere else, however long it waited there. ``stitch_max_s`` bounds the
    gaps where it may have left the view, and a look-alike may come back in its place. Both ends driving keeps a
    parked car's tracklet out of such a join (a car driving under a canopy and a parked car coming out from under
    it). The tracks stage rerun on 45 sweep builds and seq0/seq1, without -> with: tune half (even seeds) bars
    missed 20 -> 19 (5006 moving recall 0.926 -> 1.0), pooled occlusion F1 0.906 -> 0.912, mean IDF1 0.959 ->
    0.961 (5902 0.970 -> 0.978 and occlusion F1 0.753 -> 0.826, but 6004's occlusion F1 0.923 -> 0.906); held-out
    half 24 -> 23 (6203 IDF1 0.938 -> 0.990), 0.912 -> 0.917, 0.938 -> 0.941; seq0 IDF1 0.982 -> 0.983, moving
    recall 1.0 -> 0.985 (one car's tracklet joined to another's). A bound of 15 s gives the same but for 5902; 30 s
    the same as none. Without the driving ends, parked cars were joined to moving ones: held-out 5901 IDF1 0.973 ->
    0.956, tune half 6006 0.994 -> 0.948 and 5806 0.957 -> 0.937 (both under the bar). With no frame in plain view
    allowed but one (instead of the veto's fraction), 5902's gain is lost and nothing else changes. It costs the
    ray casts of the long gaps: stitching seq0 takes about 7 s instead of 1 s (31 long candidates, a median 122
    frames of gap)."""
    stitch_standing_any_gap: bool = True
    """Two tracklets that both stand still in one place (``_standing_pair``: each spans less than the moving
    rule's ``moving_min_extent_m``, and their median positions lie that close) may be joined across a gap of any
    length, past ``stitch_max_s``: a vehicle that stood there before and stands there after was there while
    hidden, however long a canopy or the drifting view hid it. The wait adds nothing to such a join's cost, so the
    parked car's own earlier tracklet takes its later one before a car that drove under the same tree can. Found on
    the eighth sweep's tune-half 6006 (a hover over a parking lot): a car driving under a canopy at 6.5 m/s was
    joined, 3 s on, to a parked car coming out from under it after 18 s hidden, and the pair read as one moving
    track. The tracks stage rerun on the builds of the first, sixth, seventh and eighth sweeps (32 variants) and
    seq0/seq1 (``python -m bench.tracks_rules ROOT ...``), without -> with: tune half 6006 IDF1 0.829 -> 0.978
    (occlusion F1 0.952 -> 0.941), 5906 IDF1 0.948 -> 0.946 and occlusion F1 0.922 -> 0.919 (a parked car already
    joined to a passer-by gains its own later boxes), 6004 occlusion F1 0.936 -> 0.934; the held-out half and
    seq0/seq1 unchanged, and the ninth sweep's six built variants too. Measured beside it and not kept: a cost for
    the change of speed across the gap (3 m/s^2 as the unit), which moved no tune-half figure and lowered held-out
    6003 IDF1 0.866 -> 0.821 (6005 0.965 -> 0.971, seq0 0.982 -> 0.981)."""
    link_max_gap_s: float = 1.0
    """Frame-to-frame linking bridges missing detections for at most this long (5 frames at 5 fps); longer gaps are
    left to stitching, which checks that the object could have been hidden."""
    link_max_colour: float = 20.0
    """Frame-to-frame linking also needs the box's mean colour (CIELAB) within this of the track's running mean.
    Measured on seq0: consecutive boxes of one object differ by 1.2 (median) and 14 (99th percentile), boxes of
    two objects in the same or next frame by 40 (median); with this gate seq0 IDF1 0.938 -> 0.952 and moving
    recall 0.940 -> 0.955 (a track no longer jumps to a differently coloured car passing within the gate). A box
    within this of the track's last box passes too: a vehicle coming out of a canopy's shade or in across the image
    border changes colour step by step (5806's car: 45 -> 75 in eight frames), faster than the running mean follows.
    That, on the tracks stage of the first, sixth and seventh sweeps' builds (the parking variants rebuilt): IDF1
    tune half 5806 0.919 -> 0.947, 5906 0.929 -> 0.948, six more +0.001-0.003; held-out 5005 0.885 -> 0.906 (moving
    precision 0.857 -> 1.0), 5001 +0.007, five more +0.001-0.004, but 5803 0.994 -> 0.968 and 5801 0.993 -> 0.986;
    occlusion F1 tune 5806 0.902 -> 0.919, 5004 0.981 -> 0.963; held-out 5801 0.836 -> 0.807, 5803 0.895 -> 0.900,
    5001 +0.005; seq1 IDF1 0.975 -> 0.984, occlusion F1 0.897 -> 0.894. Misses of the bars: tune half the same, held-out
    IDF1 6 -> 5, moving precision 2 -> 1, occlusion F1 6 -> 5; the medians up on both halves."""
    heading_half_window_s: float = 1.0
    """A vehicle's heading is the direction of its path's motion from this long before to as long after (5 frames
    at 5 fps; 1 frame, the plain central difference, swung buses round at the image border: seq1 occlusion F1
    0.756 -> 0.775)."""
    heading_chord_m: float = 3.0
    """... and each end of that window moves out until it lies at least this far from the frame's position, so
    the heading of a vehicle that crawls or stops is the direction it came from, not its cast positions' noise (the
    rule before held the heading below 0.05 m a frame: a bus stopping beside a canopy swung 10-180 degrees, its
    cuboid into the trees, 20 false flags on sweep_5801). Chosen on the tune half by the headings' error against the
    truth's (modulo 180 degrees, rows more than 10 degrees off, mean over 5000-5006 and 5800-5806 even seeds): before
    0.080; 1 m 0.077, 2 m 0.068, 3 m 0.060, 4 and 6 m worse on four of them. Held-out half (5001-5007, 5801-5807 odd)
    0.109 -> 0.075, lower on all eight; seq0 0.330 -> 0.309, seq1 0.261 -> 0.247. Occlusion F1 moves within the
    rows at the 0.9 line except on 5801: tune half 5002 0.894 -> 0.889, the other seven the same; held-out 5801
    0.726 -> 0.774, 5007 0.873 -> 0.890, 5807 0.859 -> 0.841, 5003 +0.005, 5803 +0.001, the rest the same; seq0
    0.903 -> 0.896, seq1 0.900 -> 0.897 (tracks stage rerun on the sweeps' builds)."""
    border_px: float = 2.0
    """A box edge this close to the image border is cut by it (the box covers the visible part only)."""
    unclip_max_frames: int = 1000
    """A cut box is completed from the track's nearest box clear of the border within this many frames: the parked
    cars the moving rule must reject keep their apparent size for as long as a hover lasts (the parked drift with
    10 frames and unbounded: ``python -m bench.tracks_rules``)."""
    unclip_class_size: bool = True
    """A track whose every box is cut (a vehicle entering the view in the last frames) is completed from its class
    cuboid's box (``_class_boxes``), not left at its cut casts."""
    path_whole_boxes: bool = True
    """The ground path (and with it the cuboid the occlusion evidence ray-casts) is smoothed from the completed
    boxes' casts as the moving rule's is, not from the cut boxes'. A bus half below the image's edge of a hover
    (sweep_6100, tune half) was cast 2.4-4.3 m short of where it was and turned 9-11 degrees, so its cuboid reached
    under a tree the bus was clear of: 36 rows flagged at 31-71 % hidden where the truth had 7-10 %. The tracks stage
    rerun on the first, sixth to ninth sweeps' builds and seq0/seq1, plain -> completed casts, pooled occlusion F1
    (each half's rows together): tune half (even seeds) 0.884 -> 0.892, held-out half (odd) 0.904 -> 0.908,
    seq0/seq1 0.896 -> 0.903; 6100 0.634 -> 0.925 and 5002 0.913 -> 0.957, against 6006 0.941 -> 0.909 and 6004
    0.934 -> 0.924 on the tune half; held out, 6107 0.615 -> 0.889, 6007 0.872 -> 0.897, against 5907 0.879 ->
    0.852, 5005 0.903 -> 0.885 and 5903 0.923 -> 0.906; IDF1 moved on 5004 only (0.975 -> 0.971). Completed only
    from boxes within 5 s (the apparent size of a turning car changes; 1 and 2 s the same), 6100 stayed at 0.634:
    its bus is cut for 7 s. (An earlier version of the completion, measured once on sweep_5104 whose build is gone,
    moved a turning car's cuboids off its trees: 0.908 -> 0.856.)"""
    min_detections: int = 5
    """Tracks with fewer detections are dropped: a piece of a few boxes is as often a fragment of a car that has
    its own track (IDF1) or a look-alike's glimpse (moving precision) as a car seen only that long, and the truth
    scores the objects with 5 detected boxes or more. The tracks stage rerun on the first, sixth and seventh sweeps'
    builds, 5 -> 4 -> 3: tune half (even seeds) 5006 moving recall 0.926 -> 1.0 -> 1.0, 5800 0.900 -> 0.900 ->
    1.0, 5804 0.615 -> 0.692 -> 0.692 (occlusion F1 0.837 -> 0.814), but at 3 5004 moving precision 1.0 -> 0.947;
    held-out 5001 IDF1 0.951 -> 0.944 -> 0.944 (under the bar), at 3 seq1 moving precision 1.0 -> 0.970; at 8 the
    bars missed over the 24 variants and seq0/seq1 went 31 -> 35 (moving recall 10 -> 15)."""
    moving_min_extent_m: float = 2.0
    """Moving-object rule: a track is moving when its ground positions span at least this many metres: more than a
    parked car's position drifts while the view moves round it. Measured as the smoothed extent of the pure parked
    tracks (one object each, at least 5 detections): with boxes cut by the image border cast as they are it
    reached nearly 3 m on forward flights over lots, so the rule needed 3 m; with the cut boxes completed
    (``unclipped_positions``) it stays under 1.5 m (``python -m bench.tracks_rules`` gives both per half). 2 m
    chosen on the tune half (even seeds), 3 m -> 2 m: moving recall median / worst 0.945 / 0.852 -> 0.969 / 0.889
    there, held-out 0.979 / 0.833 -> 1.0 / 0.833, third sweep 0.975 / 0.692 -> 0.975 / 0.846; moving precision
    1.0 on the tune half, held-out worst 0.833 (seed 5005: a five-detection track in the image's corner that
    mixes a parked car with a passer-by). A car that moves less than this while in view (a queue at a junction)
    reads as parked ..."""
    moving_min_speed_ms: float = 1.0
    """... and in a quarter of its track it moves faster than this (parked cars are distractors). Both are
    measured on the ground path smoothed over ``moving_smooth_s`` and speeds over ``moving_baseline_s`` ... A car
    that waits at a junction for most of the time it is seen fails this clause (sweep_5602: two cars moving 4.2 and
    2.8 m, moving recall 0.818). Switched off (0), the extent alone deciding, on the tracks stage of the same builds:
    tune half (5000-5006) moving recall 5004 0.889 -> 0.944, IDF1 0.952 -> 0.973, the rest the same; held-out half
    5007 recall 0.944 -> 1.0, but 5001 IDF1 0.908 -> 0.691 and moving precision 1.0 -> 0.933; seq0 precision 0.985 ->
    0.957; a fifth sweep (5600-5603) 5602 recall 0.818 -> 1.0, IDF1 0.840 -> 0.943. It stays on: what it drops is not
    only parked cars' drift, and a waiting car needs a mechanism that tells it from a parked one
    (``traffic_spot_m``), or 2 s in all above this speed (``moving_min_time_s``: 5602's two waiting cars creep, 1.4
    and 0.6 s above 1 m/s, at most 2.6 and 1.5 m/s). Nor does switching it off while tracklets at rest (net speed
    under ``stitch_heading_min_speed_ms``) are never stitched, which keeps parked cars out of moving tracks (5001's
    three mixed chains): moving precision held everywhere and
    recall rose (5602 0.818 -> 1.0, 5004 0.889 -> 0.944, 5007 0.944 -> 1.0, 5001 0.846 -> 0.923), but a car's stops
    were no longer joined to its motion: IDF1 5004 0.952 -> 0.945, 5007 0.954 -> 0.944, seq0 0.966 -> 0.949, seq1
    0.977 -> 0.962, occlusion F1 5004 0.825 -> 0.787, 5001 0.875 -> 0.833, and seq0's moving precision 0.985 -> 0.958
    (with the interval speed test of ``stitch_speed_slack_ms``, against the figures before it; code not kept)."""
    traffic_spot_m: float = 1.8
    """A track too still for the moving rule is still a moving object when it stands in traffic: a vehicle that
    moved on its own drove through its place (its median position) at another time, its path within this of it.
    A car's width: closer than that the two footprints overlap, so the place is a lane, not a bay, and the still
    one waits in it (the truth counts a car queueing at a junction as moving; a parked car's drift cannot tell it).
    Set from the width, not from data. Measured on the tracks stage of the first and sixth sweeps' builds and
    seq0/seq1, rerun: the still tracks of moving objects it accepts lie 0.00-0.42 m from a passer's path; with the
    passing time outside the still track's frames, parked cars lie 1.95 m or more from one, but for a generator
    fault since mended (on sweep_5001 a lot's driveway ran through a parked car: 0.36 m). Tune half (even seeds):
    moving recall 5004 0.889 -> 0.944, 5006 0.889 -> 0.926; IDF1 5004 0.952 -> 0.973, 5006 0.971 -> 0.973, 5806
    0.929 -> 0.919 (a piece of a car whose other pieces have their own tracks); occlusion F1 5806 0.897 -> 0.902,
    5006 0.957 -> 0.959; the other five the same. Held-out half: 5803 recall 0.833 -> 0.944, IDF1 0.929 -> 0.966,
    occlusion F1 0.872 -> 0.894; 5801 recall 0.944 -> 1.0, IDF1 0.975 -> 0.992; 5001 recall 0.846 -> 0.923, IDF1
    0.908 -> 0.878 (the parked car in the driveway); the other five the same. seq0 recall 0.970 -> 1.0, IDF1 0.978
    -> 0.981; seq1 occlusion F1 0.897 -> 0.893 (three false flags on the piece it adds) ..."""
    traffic_through_m: float = 4.5
    """... and the passer's path runs on at least this far (a car's length) before and after the place: it drove
    through and did not stop there (a track that ends at the place may be the still vehicle itself, before it
    stopped) ..."""
    traffic_through_speed_ms: float = 3.0
    """... or, on a side where it runs on less, its path begins (ends) there at this speed or more over its first (last)
    second: it came into view (left it) at the place driving through, not from rest or to a stop. From rest a car covers
    at most half its acceleration in its first second, 1.5 m at a brisk 3 m/s^2, so a vehicle starting off from the
    place reads 1.5 m/s or less; twice that is taken. 0 switches it off. Set from that, not from data; the tracks stage
    rerun on 45 sweep builds and seq0/seq1, off -> 3 m/s: tune half (even seeds) moving recall 6202 0.929 -> 1.0 and
    6204 0.941 -> 1.0 (cars waiting where others came into the view), held-out 5901 0.952 -> 1.0, IDF1 up on all three,
    moving precision the same everywhere; but the van it adds to 5901 carries three false flags at the 0.9 visible line
    (occlusion F1 0.902 -> 0.889, under the bar). 2 m/s gives the same, 5 m/s loses 6204's car."""
    moving_min_time_s: float = 2.0
    """... or for this long in all: a car that waits for most of the time it is seen and then drives off (a quarter
    of a 16 s track is 4 s; sweep_5902's car waited 13 s, then drove 11 m). Chosen on the tune half (even seeds of
    the first, sixth and seventh sweeps, the tracks stage rerun on their builds, the parking variants rebuilt
    without cars in the driveways): 1 s 5902 IDF1 0.883 -> 0.907 and moving recall 0.733 -> 0.867, but 5804
    occlusion F1 0.855 -> 0.775; 2 s 5902 IDF1 0.883 -> 0.969, recall 0.733 -> 0.800, occlusion F1 0.738 -> 0.743,
    nothing lower; 3 s changes none of them. Held-out half at 2 s: 5803 IDF1 0.966 -> 0.994, recall 0.944 -> 1.0,
    occlusion F1 0.8956 -> 0.8950, the other eleven and seq0/seq1 the same (at 1 s 5901 occlusion F1 0.906 ->
    0.827). Tried before the in-traffic and standing-stitch rules and the driveways' mending, on the first sweep, it
    had cost 5001 IDF1 0.908 -> 0.826 (parked cars joined to moving ones)."""
    moving_smooth_s: float = 1.0
    """... a running median over this long: a box's edges jitter by a few percent of its size, so a position
    cast from one box errs by about a tenth of a metre at 15 px/m ..."""
    moving_baseline_s: float = 1.0
    """... and displacements over this long: frame-to-frame, that error alone reads as 1 m/s at 5 fps (parked cars
    of a forward flight at 27 m over a parking lot passed as moving), over 1 s of the smoothed path a parked car
    read 0.04-0.06 m/s (median). Short tracks use their whole length."""
    depth_margin_m: float = 1.0
    """Depth evidence: a pixel of the object is hidden when the depth map's structure is this much nearer."""
    depth_min_fraction: float = 0.1
    """Occluded when at least this fraction of the object's pixels (a cuboid of the class's size, ray-cast on the
    depth grid, inside the image) are hidden by structure: the truth's rule, visible fraction below 0.9. The false
    flags outnumber the misses (precision 0.79-0.91 against recall 0.88-1.0 on most sweep builds), but a higher bar
    loses more than it gains (tracks stage rerun on the sweep's builds 5000-5007, 5600-5603; occlusion F1 median /
    worst, 0.1 -> 0.15 -> 0.2): tune half 0.923 / 0.889 -> 0.889 / 0.857 -> 0.894 / 0.824, held-out 0.888 / 0.844
    -> 0.878 / 0.789 -> 0.828 / 0.722."""
    depth_smooth_frames: int = 3
    """The hidden fraction is a running median over this many frames before the threshold: the refit's position
    jitters from frame to frame, the structure's edge does not. Occlusion F1 with the tracks stage rerun on the
    first, sixth and seventh sweeps' builds, 3 -> 1 (no median) and 3 -> 5: tune half (even seeds) 5002 0.913 ->
    0.875 and 0.864, 5802 0.838 -> 0.824 and 0.819, 5800 0.894 -> 0.904 and 0.885, 5804, 5806, 5902, 5906 lower at both,
    the rest within 0.006; held-out half at 1: 5903 0.923 -> 0.955, 5805 0.891 -> 0.907, 5801 0.774 -> 0.757, the
    others within 0.01; at 5: 5807 0.847 -> 0.772, 5805 0.891 -> 0.847, 5907 0.879 -> 0.859; seq0 0.896 -> 0.896
    and 0.887 (docs/measurements.md, "Mapping from 100 keyframes ...")."""
    depth_fit_near_px: float = 24.0
    """When structure lies within this many pixels of a detected object, its position is refitted first: the
    detection box is the box of the visible part, so its edges away from the occluder pin the object."""
    min_gap_for_occlusion: int = 3
    """Gaps at least this long are occlusions; a shorter gap with no other evidence is a missed detection (the
    generated detector misses 3 % of visible boxes at random; 2 -> 3 removed 9 false flags on seq0)."""
    gap_min_inside: float = 0.6
    """A gap frame is occlusion evidence only when at least this fraction of the expected box is inside the image
    (AU-AIR-style detectors drop vehicles that are mostly outside the frame: that is not an occlusion) ..."""
    gap_min_box_px: float = 15.0
    """... and the interpolated box is at least this many pixels on its short side (the detector's limit, 12 px,
    plus a margin for the interpolation's error)."""
    use_overlap: bool = False
    """Use overlapping nearer boxes as evidence (off: the truth's rule does not count vehicle-on-vehicle occlusion)."""


def outputs(layout: Layout) -> list[Path]:
    return [layout.tracks, layout.tracks_report]


def inputs(layout: Layout, m: mf.Manifest, cfg: Config) -> list[Path]:
    return [Path(p) for p in (m.source.tracks, m.source.target) if p]


def target_rows(m: mf.Manifest, frames: dict) -> list[dict]:
    """A single-object annotation (``[source] target``, one x, y, w, h line a frame from frame 1) as import rows
    of track 1 for the selected frames; absent (NaN or empty) boxes give no row."""
    from aatrack_core.errors import InputError
    from aatrack_core.formats import read_sot_boxes

    from .sources import category_index

    boxes = read_sot_boxes(Path(m.source.target))
    cls = category_index(m.source.target, m.source.target_class)
    rows = []
    for f, number in enumerate(frames["video_frame"]):
        if number > len(boxes):
            raise InputError(m.source.target, f"{len(boxes)} boxes but the selection reaches frame {number}",
                             record=f"line {number}", field="box")
        b = boxes[number - 1].copy()
        W, H = frames["width"][f], frames["height"][f]
        if np.all(np.isfinite(b)):  # UAV123's boxes reach past the border where the target leaves the image
            x0, y0, x1, y1 = max(b[0], 0.0), max(b[1], 0.0), min(b[0] + b[2], W), min(b[1] + b[3], H)
            b = np.array([x0, y0, x1 - x0, y1 - y0])
        if np.all(np.isfinite(b)) and b[2] > 0 and b[3] > 0:
            rows.append({"line": number, "track_id": "1", "frame": str(f), "x": str(float(b[0])), "y": str(float(b[1])),
                         "w": str(float(b[2])), "h": str(float(b[3])), "occluded": "0", "class_id": str(cls)})
    return rows


def import_annotations(path: Path, frames: dict, cams: "Cameras", cfg: Config) -> dict:
    """Hand-made AU-AIR-Track style annotations -> tracks.parquet rows (same schema, source 'manual').

    CSV with a header: track_id, image_name or frame, x, y, w, h (pixels, top-left corner), occluded (0/1,
    true/false), and optionally class_id (AU-AIR class index, default 1 = Car). A row that cannot be used stops
    the import with the file, the row and the field.
    """
    import csv

    from aatrack_core.errors import InputError

    if not path.exists():
        raise InputError(path, "track annotation file not found")
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        cols = set(reader.fieldnames or [])
        need = {"track_id", "x", "y", "w", "h", "occluded"}
        if need - cols or not ({"frame", "image_name"} & cols):
            missing = sorted(need - cols) or ["frame or image_name"]
            raise InputError(path, f"header lacks {', '.join(missing)} (has: {', '.join(sorted(cols)) or 'nothing'})",
                             record="header")
        raw = [{**r, "line": n} for n, r in enumerate(reader, start=2)]  # line numbers as an editor shows them
    return import_rows(path, raw, frames, cams, cfg)


def import_rows(path: Path, raw: list[dict], frames: dict, cams: "Cameras", cfg: Config) -> dict:
    """Annotation rows (dicts of the CSV's columns and the ``line`` they came from) -> tracks.parquet rows."""
    from aatrack_core.errors import InputError

    W, H = frames["width"][0], frames["height"][0]
    by_name = {n: i for i, n in enumerate(frames["image_name"])}
    cols = set().union(*(r.keys() for r in raw)) if raw else set()
    rows = {k: [] for k in ("track_id", "frame", "x", "y", "w", "h", "source", "det_id", "occluded", "evidence",
                            "visible_fraction", "ground_xy", "class_id")}
    seen: dict[tuple[int, int], int] = {}
    for r in raw:
        n = r["line"]

        def num(k, cast=float):
            try:
                return cast(r[k])
            except (TypeError, ValueError):
                raise InputError(path, f"must be a number, got {r.get(k)!r}", record=f"line {n}", field=k) from None
        if "image_name" in cols and r.get("image_name"):
            if r["image_name"] not in by_name:
                raise InputError(path, f"{r['image_name']!r} is not a frame of this sequence", record=f"line {n}",
                                 field="image_name")
            f = by_name[r["image_name"]]
        else:
            f = num("frame", int)
            if not 0 <= f < len(frames["frame"]):
                raise InputError(path, f"frame {f} outside 0..{len(frames['frame']) - 1}", record=f"line {n}", field="frame")
        t = num("track_id", int)
        x, y, w, h = (num(k) for k in ("x", "y", "w", "h"))
        if w <= 0 or h <= 0 or x < -1 or y < -1 or x + w > W + 1 or y + h > H + 1:
            raise InputError(path, f"box {x:g},{y:g},{w:g},{h:g} is not inside the {W}x{H} image", record=f"line {n}",
                             field="x")
        occ = str(r["occluded"]).strip().lower()
        if occ not in ("0", "1", "true", "false", "yes", "no"):
            raise InputError(path, f"must be 0/1 or true/false, got {r['occluded']!r}", record=f"line {n}", field="occluded")
        if (t, f) in seen:
            raise InputError(path, f"track {t} has two rows for frame {f} (also line {seen[(t, f)]})", record=f"line {n}",
                             field="frame")
        seen[(t, f)] = n
        occluded = occ in ("1", "true", "yes")
        c = num("class_id", int) if r.get("class_id") not in (None, "") else 1
        xy = [np.nan, np.nan]
        if cams.ok[f]:
            xy = list(cams.to_ground(f, np.array([[x + w / 2, y + h / 2]]), centre_height(c, cfg))[0])
        x0, y0 = max(x, 0.0), max(y, 0.0)
        for k, v in (("track_id", t), ("frame", f), ("x", x0), ("y", y0), ("w", min(w, W - x0)), ("h", min(h, H - y0)),
                     ("source", "manual"), ("det_id", -1), ("occluded", occluded),
                     ("evidence", "manual" if occluded else ""), ("visible_fraction", np.nan), ("ground_xy", xy),
                     ("class_id", c)):
            rows[k].append(v)
    if not rows["frame"]:
        raise InputError(path, "no annotation rows")
    order = sorted(range(len(rows["frame"])), key=lambda i: (rows["track_id"][i], rows["frame"][i]))
    out = {k: [v[i] for i in order] for k, v in rows.items()}
    out["ground_xy"] = np.array(out["ground_xy"], float).reshape(-1, 2)
    return out


class Cameras:
    """The registered cameras over the ground (the plane and its local height field)."""

    def __init__(self, poses: dict, ground: Ground = FLAT):
        self.ground = ground
        self.ok = np.array(poses["registered"])
        self.R = [qvec_to_rotmat(q) if r else None for q, r in zip(poses["qvec"], poses["registered"])]
        self.t = [np.array(t) for t in poses["tvec"]]
        self.K = [intrinsics_matrix(fx, fy, cx, cy) for fx, fy, cx, cy in
                  zip(poses["fx"], poses["fy"], poses["cx"], poses["cy"])]

    def to_ground(self, f: int, uv: np.ndarray, height: float) -> np.ndarray:
        """Ground positions (N, 2) of pixels whose rays meet the surface ``height`` above the ground."""
        X, _ = self.ground.intersect(self.K[f], self.R[f], self.t[f], uv, height)
        return X[:, :2]

    def box_of(self, f: int, xy: np.ndarray, yaw: float, dims) -> tuple[np.ndarray, float]:
        """Projected box (x, y, w, h) of a cuboid on the ground and the z-depth of its centre."""
        corners = self.ground.cuboid(xy, yaw, dims)
        uv, _ = project(self.K[f], self.R[f], self.t[f], corners)
        z0 = corners[0, 2]  # the base's height: the ground's under xy
        _, zc = project(self.K[f], self.R[f], self.t[f], np.array([[xy[0], xy[1], z0 + dims[2] / 2]]))
        lo, hi = uv.min(0), uv.max(0)
        return np.r_[lo, hi - lo], float(zc[0])


def link(frames_n: int, cams: Cameras, det: dict, cfg: Config, fps: float,
         colour: np.ndarray | None = None) -> list[list[int]]:
    """Detection ids per track, in frame order."""
    growth = cfg.gate_growth_ms / fps  # metres per hidden frame
    max_gap = round(cfg.link_max_gap_s * fps)
    by_frame: dict[int, list[int]] = {}
    for i, f in enumerate(det["frame"]):
        by_frame.setdefault(f, []).append(i)
    xy = np.full((len(det["frame"]), 2), np.nan)
    centres = np.column_stack([np.asarray(det["x"], float) + np.asarray(det["w"], float) / 2,
                               np.asarray(det["y"], float) + np.asarray(det["h"], float) / 2])
    cls = np.asarray(det["class_id"], int)
    for f, ids in by_frame.items():
        if not cams.ok[f]:
            continue
        ids = np.asarray(ids)
        for c in np.unique(cls[ids]):
            of_c = ids[cls[ids] == c]
            xy[of_c] = cams.to_ground(f, centres[of_c], centre_height(c, cfg))
    det["_xy"] = xy
    tracks: list[dict] = []
    for f in range(frames_n):
        ids = [i for i in by_frame.get(f, []) if np.isfinite(xy[i, 0])]
        live = [t for t in tracks if t["alive"]]
        if live and ids:
            pred = np.array([t["pos"] + t["vel"] * (f - t["last"]) for t in live])
            D = np.linalg.norm(pred[:, None, :] - xy[ids][None, :, :], axis=2)
            gate = np.array([cfg.gate_m + growth * (f - t["last"] - 1) for t in live])
            ok = D <= gate[:, None]
            if colour is not None:
                dc = np.linalg.norm(np.array([t["col"] for t in live])[:, None, :] - colour[ids][None, :, :], axis=2)
                last = np.array([colour[t["ids"][-1]] for t in live])
                dl = np.linalg.norm(last[:, None, :] - colour[ids][None, :, :], axis=2)
                ok &= (dc <= cfg.link_max_colour) | (dl <= cfg.link_max_colour)
            cost = np.where(ok, D, 1e6)
            r, c = linear_sum_assignment(cost)
            used = set()
            for a, b in zip(r, c):
                if cost[a, b] >= 1e6:
                    continue
                t, i = live[a], ids[b]
                dt = f - t["last"]
                v = (xy[i] - t["pos"]) / dt
                t["vel"] = v if len(t["ids"]) == 1 else (1 - cfg.velocity_smoothing) * t["vel"] + cfg.velocity_smoothing * v
                t["pos"], t["last"] = xy[i], f
                if colour is not None:
                    t["col"] = 0.7 * t["col"] + 0.3 * colour[i]
                t["ids"].append(i)
                used.add(i)
            ids = [i for i in ids if i not in used]
        for i in ids:
            tracks.append({"ids": [i], "pos": xy[i], "vel": np.zeros(2), "last": f, "alive": True,
                           "col": None if colour is None else colour[i]})
        for t in tracks:
            if t["alive"] and f - t["last"] > max_gap:
                t["alive"] = False
    return [t["ids"] for t in tracks]


def centre_height(class_id: int, cfg: Config) -> float:
    """Height above the ground (m) a box of this class has its centre at (``centre_height_frac``)."""
    return cfg.centre_height_frac * CLASS_DIMS.get(int(class_id), CLASS_DIMS[1])[2]


def border_cut(boxes: np.ndarray, W: int, H: int, margin: float) -> np.ndarray:
    """Which sides (left, top, right, bottom) of each box (x, y, w, h) the image border cuts."""
    b = np.atleast_2d(boxes)
    return np.column_stack([b[:, 0] <= margin, b[:, 1] <= margin, b[:, 0] + b[:, 2] >= W - margin,
                            b[:, 1] + b[:, 3] >= H - margin])


def unclipped_positions(groups: list[list[int]], det: dict, cams: Cameras, cfg: Config, W: int, H: int) -> np.ndarray:
    """Ground positions of the detections, those of boxes cut by the image border recast from a whole box.

    A detector's box of a vehicle half out of the frame covers its visible part only, so its centre lies up to
    half a vehicle inside the true one: a parked car entering and leaving a forward flight's view drifted 2-3 m
    (smoothed; 0.2-0.4 m from its boxes inside the image), enough to pass for a slow mover. The cut box keeps its
    edge inside the image and takes the cut side's size from the track's nearest box clear of the border (the
    object's apparent size changes slowly); a track with no such box within ``unclip_max_frames`` keeps its cast.

    Stitching keeps the plain cast too. Stitched on these positions (each link group completed from its own clear
    boxes; the tracks stage of the first and fifth sweeps and seq0/seq1 rerun, code not kept): IDF1 seq1 0.977 ->
    0.988 and 5603 0.969 -> 0.990, but 5001 0.908 -> 0.760 and seq0 0.978 -> 0.961, seq0 moving recall 0.970 ->
    0.955."""
    xy = det["_xy"].copy()
    fr = np.asarray(det["frame"])
    B = np.column_stack([det["x"], det["y"], det["w"], det["h"]]).astype(float)
    cut = border_cut(B, W, H, cfg.border_px)
    for ids in groups:
        ids = np.asarray(ids)
        clear = ids[~cut[ids].any(1)]
        if not len(clear):
            if not cfg.unclip_class_size:
                continue
            whole = _class_boxes(ids, det, cams, cut)
        for i in ids[cut[ids].any(1)]:
            if not cams.ok[fr[i]]:
                continue
            if len(clear):
                j = clear[np.argmin(np.abs(fr[clear] - fr[i]))]
                if abs(fr[j] - fr[i]) > cfg.unclip_max_frames:
                    continue
                size = B[j, 2:]
            else:
                size = whole[i]
            x0, y0, w, h = B[i]
            x1, y1 = x0 + w, y0 + h
            l, t, r, b = cut[i]
            if l and not r:
                x0 = x1 - max(w, size[0])
            elif r and not l:
                x1 = x0 + max(w, size[0])
            if t and not b:
                y0 = y1 - max(h, size[1])
            elif b and not t:
                y1 = y0 + max(h, size[1])
            xy[i] = cams.to_ground(int(fr[i]), np.array([[(x0 + x1) / 2, (y0 + y1) / 2]]),
                                   centre_height(det["class_id"][i], cfg))[0]
    return xy


def _class_boxes(ids: np.ndarray, det: dict, cams: Cameras, cut: np.ndarray) -> dict[int, np.ndarray]:
    """The whole box's size (w, h) for each of a track's detections when every one of its boxes is cut by the
    border: its class cuboid's box at the cast position, along the track's drift where it drifts a metre or more
    (the cut casts move the right way, at up to half the speed), else at the heading whose boxes best match the
    sides the border does not cut. The metre was set, not varied: twice the median path of a parked car's track
    on the sweeps' builds (0.44-0.48 m), so a parked car's jitter gives no heading.

    Such a track was left at its cut casts, which move at half its speed: 5900's two cars entering in the last 6-8
    frames read 1.0 m of path for 2.5-2.8 m, under the moving rule's 2 m. Completed (the tracks stage of 45 sweep
    builds and seq0/seq1 rerun on their calibrated depth maps; ``unclip_class_size``): tune half 5900 moving recall
    0.846 -> 1.0 and IDF1 0.976 -> 0.996, 6104 occlusion F1 0.729 -> 0.755, bars missed 23 -> 22; held-out 6207
    moving recall 0.962 -> 1.0, 6007 occlusion F1 0.897 -> 0.904, bars missed 24 -> 23; but 5001 occlusion F1 0.915
    -> 0.905 and 5807 0.862 -> 0.853 (held out). seq0/seq1 unchanged."""
    xy, fr = det["_xy"], np.asarray(det["frame"])
    B = np.column_stack([det["w"], det["h"]]).astype(float)
    dims = CLASS_DIMS.get(int(np.bincount(np.asarray(det["class_id"])[ids]).argmax()), CLASS_DIMS[1])
    ok = [i for i in ids if cams.ok[fr[i]]]
    d = xy[ids[-1]] - xy[ids[0]]
    if np.linalg.norm(d) >= 1.0:
        yaws = [float(np.arctan2(d[1], d[0]))]
    else:
        yaws = list(np.deg2rad(np.arange(0.0, 180.0, 15.0)))
    sizes = {y: {i: cams.box_of(int(fr[i]), xy[i], y, dims)[0][2:] for i in ok} for y in yaws}

    def miss(y):  # relative mismatch on the uncut sides
        e = [abs(sizes[y][i][k] - B[i, k]) / max(B[i, k], 1.0) for i in ok for k, (a, b) in
             enumerate(((0, 2), (1, 3))) if not cut[i, a] and not cut[i, b]]
        return float(np.median(e)) if e else 0.0

    return sizes[min(yaws, key=miss)] if ok else {}


def box_colours(frames: dict, det: dict, image_dir: Path) -> np.ndarray:
    """Mean CIELAB colour of the central half of every box (one decode per frame; only the boxes' pixels are
    scaled to L in 0-100 and a, b round 0: the conversion is per pixel, so the means are those of the whole frame
    converted; seq0's colours took 6.4 s against 16.7 s converting whole frames, timed side by side under load)."""
    import cv2

    out = np.zeros((len(det["frame"]), 3))
    by_frame: dict[int, list[int]] = {}
    for i, f in enumerate(det["frame"]):
        by_frame.setdefault(f, []).append(i)
    for f, ids in progress(sorted(by_frame.items()), "box colours"):
        lab8 = cv2.cvtColor(cv2.imread(str(image_dir / frames["image_name"][f])), cv2.COLOR_BGR2Lab)
        for i in ids:
            x, y, w, h = det["x"][i], det["y"][i], det["w"][i], det["h"][i]
            x0, y0 = int(x + w / 4), int(y + h / 4)
            x1, y1 = max(int(x + 3 * w / 4), x0 + 1), max(int(y + 3 * h / 4), y0 + 1)
            lab = lab8[y0:y1, x0:x1].astype(np.float32)
            lab[..., 0] *= 100 / 255
            lab[..., 1:] -= 128
            out[i] = lab.reshape(-1, 3).mean(0)
    return out


def _detectable(full: np.ndarray, drawn: np.ndarray, cfg: Config, W: int, H: int) -> bool:
    """Would a detector have reported this object? Enough of its full box inside the image, and the box it would
    draw big enough."""
    inside = _clip(full, W, H)
    return inside[2] * inside[3] >= cfg.gap_min_inside * full[2] * full[3] and min(drawn[2], drawn[3]) >= cfg.gap_min_box_px


def gap_poses(p1: np.ndarray, p0: np.ndarray, f1: int, f0: int, cls: int, cams: "Cameras", cfg: Config, W: int,
              H: int):
    """Each registered frame strictly between f1 and f0 in which an object moving straight from p1 to p0 lies in
    front of the camera: (frame, its ground position, yaw, class dimensions, whether it was in view: well inside
    the image and big enough to detect). No ray is cast."""
    dims = CLASS_DIMS.get(cls, CLASS_DIMS[1])
    d = p0 - p1
    yaw = float(np.arctan2(d[1], d[0])) if np.linalg.norm(d) > 0.1 else 0.0
    for f in range(f1 + 1, f0):
        if not cams.ok[f]:
            continue
        xy = p1 + d * (f - f1) / (f0 - f1)
        box, zc = cams.box_of(f, xy, yaw, dims)
        if zc > 0:
            yield f, xy, yaw, dims, _detectable(box, _clip(box, W, H), cfg, W, H)


def unexplained_gap_frames(p1: np.ndarray, p0: np.ndarray, f1: int, f0: int, cls: int, cams: "Cameras",
                           depth: DepthMaps, cfg: Config, W: int, H: int, stop_over: float = np.inf) -> int:
    """Frames strictly between f1 and f0 where an object moving straight from p1 to p0 would have been in plain
    view (well inside the image, big enough to detect, no structure in front of it) and yet was not detected;
    counted only until they are more than ``stop_over``.

    A path that turns from one end's heading to the other's (a cubic Hermite curve, each tangent as long as the
    chord) in place of the chord was measured and not kept (the tracks stage of 45 sweep builds and seq0/seq1
    rerun): held-out 6007 IDF1 0.884 -> 1.000 (a car that turned out of the view and back), tune half 5800 0.932
    -> 0.973, but seq0 0.982 -> 0.946, held-out 5001 0.951 -> 0.864, tune half 5004 0.971 -> 0.927 and 6204 moving
    recall 0.941 -> 0.882: the curve bulges where the two ends' headings disagree and explains joins the chord
    does not."""
    n = 0
    for f, xy, yaw, dims, seen in gap_poses(p1, p0, f1, f0, cls, cams, cfg, W, H):
        # out of view or too small to be detected, or behind structure: the gap is explained
        if seen and occluded_fraction(depth, cams, f, xy, yaw, dims, cfg) < cfg.depth_min_fraction:
            n += 1
            if n > stop_over:
                break
    return n


def cut_centre_errors(groups: list[list[int]], det: dict, cams: Cameras, fps: float, cfg: Config) -> np.ndarray:
    """How far each tracklet end's cast may lie from its vehicle's centre, in metres (0 elsewhere). A box cut by a
    canopy or the image border covers the visible part only, and its centre lies up to half the hidden length from
    the whole vehicle's: the hidden part is the box's area short of the class cuboid's box, projected at the cast
    position along the tracklet's heading there (every heading's largest box where it is too slow to have one).

    A car that drives under a canopy and out of it is seen at each end of the gap through cut boxes, so its casts
    there lie up to half a car behind and ahead of it, and the gap reads faster than its ends: 9.3 m/s needed
    between 3.1 and 2.8 m/s on 6203, 10.6 between 3.7 and 3.9 on 5901, 7.9 between 2.8 and 1.7 on seq1. These
    were 12 of the 67 stitches the truth wanted and the stage missed on 45 sweep builds and seq0/seq1 (found reading
    those misses on both halves; nothing here is fitted). Stitching with these errors (the tracks stage rerun on
    the builds' calibrated depth maps; ``stitch_cut_error``): tune half IDF1 5806 0.949 -> 0.957, 6000 0.975 ->
    0.996, 6006 0.978 -> 0.994, 6206 moving recall 0.944 -> 1.0, bars missed 25 -> 23; held-out IDF1 5901 0.927 ->
    0.959, 6005 0.965 -> 0.976, 6203 0.920 -> 0.934, 6107 moving recall 0.875 -> 1.0 and occlusion F1 0.889 ->
    0.923, bars missed 27 -> 24; seq1 IDF1 0.995 -> 0.999. The largest loss: 6000 occlusion F1 0.861 -> 0.857."""
    err = np.zeros(len(det["frame"]))
    if not cfg.stitch_cut_error:
        return err
    xy, fr, cls = det["_xy"], np.asarray(det["frame"]), np.asarray(det["class_id"], int)
    for g in groups:
        k = min(4, len(g) - 1)
        for i, j in ((g[0], g[k]), (g[-1], g[-1 - k])):
            f = int(fr[i])
            if not cams.ok[f]:
                continue
            dims = CLASS_DIMS.get(int(cls[i]), CLASS_DIMS[1])
            d = xy[i] - xy[j]
            moving = k and np.linalg.norm(d) / max(abs(fr[i] - fr[j]), 1) * fps >= cfg.stitch_heading_min_speed_ms
            yaws = [float(np.arctan2(d[1], d[0]))] if moving else np.deg2rad([0.0, 45.0, 90.0, 135.0])
            full = max(float(np.prod(cams.box_of(f, xy[i], y, dims)[0][2:])) for y in yaws)
            seen = float(det["w"][i]) * float(det["h"][i])
            err[i] = max(0.0, 1.0 - seen / max(full, 1e-6)) * dims[0] / 2
    return err


def stitch(groups: list[list[int]], det: dict, xy: np.ndarray, colour: np.ndarray, cfg: Config, fps: float,
           plausible=None, centre_error: np.ndarray | None = None) -> list[list[int]]:
    """Join tracklets whose end and start are plausibly one object hidden in between (greedy by cost), or seen in
    consecutive frames: linking splits a vehicle whose box's colour changes as it comes out of a canopy's shade or in
    across the image border, and the two parts' speeds, headings and mean colours still agree. Joining those too
    (the tracks stage rerun on the first, sixth and seventh sweeps' builds and seq0/seq1): IDF1 tune half 5906 0.847
    -> 0.929, 5900 0.970 -> 0.975, 5000 and 5006 +0.001; held-out 5901 0.889 -> 0.927, 5805 0.970 -> 0.983; seq0
    0.9808 -> 0.9811; no figure of the 26 sequences lower.

    ``plausible(a_end_xy, b_start_xy, f_end, f_start, cls)`` may veto a join (a gap the object could not have
    been hidden in); ``centre_error`` (metres per detection, ``cut_centre_errors``) widens the position slack at
    each joined end."""
    return stitch_ends(groups, [tracklet_ends(g, det, xy, colour, cfg, fps, centre_error) for g in groups], cfg, fps,
                       plausible)


def stitch_ends(groups: list[list[int]], info_: list[dict], cfg: Config, fps: float, plausible=None) -> list[list[int]]:
    """``stitch`` on the tracklets' ``tracklet_ends``: every pair's ``join_cost``, then the cheapest joins first,
    each end joined once and no cycle."""
    cand = []
    for a, A in enumerate(info_):
        for b, B in enumerate(info_):
            cost = join_cost(A, B, cfg, fps, plausible)[0] if a != b else None
            if cost is not None:
                cand.append((cost, a, b))
    nxt, prv = {}, {}
    for _, a, b in sorted(cand):
        if a not in nxt and b not in prv:
            # no cycles
            x = a
            while x in prv:
                x = prv[x]
            if x == b:
                continue
            nxt[a], prv[b] = b, a
    out = []
    for a in range(len(groups)):
        if a in prv:
            continue
        chain, x = list(groups[a]), a
        while x in nxt:
            x = nxt[x]
            chain += groups[x]
        out.append(chain)
    return out


def tracklet_ends(g: list[int], det: dict, xy: np.ndarray, colour: np.ndarray, cfg: Config, fps: float,
                  centre_error: np.ndarray | None = None) -> dict:
    """What stitching weighs of a tracklet (detection ids ``g``): its first and last frames and casts, its speeds
    and directions over the last few detections at either end, its mean colour, class and median position, whether
    it stands still, and its ends' cut-box errors."""
    f = np.asarray(det["frame"])[g]
    P = xy[g]
    k = min(4, len(g) - 1)
    d_end, d_start = P[-1] - P[-1 - k], P[k] - P[0]  # zero for a single detection (k = 0)
    return {"f0": f[0], "f1": f[-1], "p0": P[0], "p1": P[-1],
            "v0": np.linalg.norm(d_start) / max(f[k] - f[0], 1) * fps,
            "v1": np.linalg.norm(d_end) / max(f[-1] - f[-1 - k], 1) * fps, "d0": d_start, "d1": d_end,
            "c": colour[g].mean(0), "cls": np.bincount(np.array(det["class_id"])[g]).argmax(),
            "still": ground_motion(f, P, fps, cfg)[0] < cfg.moving_min_extent_m, "at": np.median(P, 0),
            "e0": 0.0 if centre_error is None else centre_error[g[0]],
            "e1": 0.0 if centre_error is None else centre_error[g[-1]]}


def join_cost(A: dict, B: dict, cfg: Config, fps: float, plausible=None) -> tuple[float | None, str]:
    """The cost of joining tracklet ``A``'s end to ``B``'s start (``tracklet_ends``), or None and the rule that
    refuses it: "overlap", "gap" (hidden longer than ``stitch_max_s``, where ``stitch_hidden_any_gap`` does not
    allow it), "class", "heading" (``_forward``), "stands elsewhere" (``_stays``), "speed", "colour" or "in plain
    view" (``plausible``'s veto, ``gap_veto``, tested last: it ray-casts)."""
    dt = B["f0"] - A["f1"]
    parked = cfg.stitch_standing_any_gap and _standing_pair(A, B, cfg)
    if dt < 1:
        return None, "overlap"
    long_gap = dt > cfg.stitch_max_s * fps and not parked
    drove = min(A["v1"], B["v0"]) >= cfg.stitch_heading_min_speed_ms  # into the cover and out of it
    if long_gap and not (cfg.stitch_hidden_any_gap and plausible is not None and drove):
        return None, "gap"
    if A["cls"] != B["cls"]:
        return None, "class"
    need = np.linalg.norm(B["p0"] - A["p1"]) / dt * fps
    lo, hi = sorted((A["v1"], B["v0"]))
    dv_signed = need - float(np.clip(need, lo, hi))  # how far outside the ends' speeds
    dv = abs(dv_signed)
    slack = (cfg.stitch_position_error_m + A["e1"] + B["e0"]) / dt * fps  # the ends' position error, as a speed
    dv_signed = float(np.clip(0.0, dv_signed - slack, dv_signed + slack))  # the cost keeps the raw excess
    dc = float(np.linalg.norm(A["c"] - B["c"]))
    if not _forward(B["p0"] - A["p1"], A["d1"], A["v1"], cfg) or not _forward(B["p0"] - A["p1"], B["d0"], B["v0"], cfg):
        return None, "heading"
    if not _stays(A, B, cfg):
        return None, "stands elsewhere"
    if not -cfg.stitch_speed_drop_ms <= dv_signed <= cfg.stitch_speed_slack_ms:
        return None, "speed"
    if dc > cfg.stitch_max_colour:
        return None, "colour"
    if plausible is not None and not plausible(A["p1"], B["p0"], int(A["f1"]), int(B["f0"]), int(A["cls"]),
                                               long_gap):
        return None, "gap" if long_gap else "in plain view"
    wait = 0.0 if parked else dt / (cfg.stitch_max_s * fps)  # a standing car's wait is no evidence
    return dv / cfg.stitch_speed_slack_ms + dc / cfg.stitch_max_colour + wait, ""


def _stays(A: dict, B: dict, cfg: Config) -> bool:
    """May tracklet ``A``'s end and ``B``'s start be one vehicle? Not when both stand still there (slower than
    ``stitch_heading_min_speed_ms``) in places farther apart than a parked car's cast drifts
    (``moving_min_extent_m``): that vehicle would have driven off and stopped again while hidden, and two standing
    vehicles, a parked car and a car waiting, are what such a pair is. Measured on the tracks stage of the first
    and sixth sweeps' builds and seq0/seq1, rerun: tune half 5802 IDF1 0.872 -> 0.974 and moving recall 0.917 ->
    1.0 (a car waiting at a junction was joined to a car parked 15 m off, and the pair read as parked), 5804 IDF1
    0.743 -> 0.778 and moving precision 0.90 -> 1.0; held-out 5807 IDF1 0.787 -> 0.806, precision 0.895 -> 0.944;
    the other fifteen the same."""
    return (max(A["v1"], B["v0"]) >= cfg.stitch_heading_min_speed_ms
            or np.linalg.norm(B["p0"] - A["p1"]) <= cfg.moving_min_extent_m)


def _standing_pair(A: dict, B: dict, cfg: Config) -> bool:
    """Do tracklets ``A`` and ``B`` both stand still (their paths span less than the moving rule's
    ``moving_min_extent_m``, ``ground_motion``) in one place (their median positions that close;
    ``stitch_standing_any_gap``)? The whole tracklet, not its end: a box cut by a canopy's edge slides its cast as
    the car goes under, so a parked car's last detections can read as motion."""
    return A["still"] and B["still"] and np.linalg.norm(B["at"] - A["at"]) <= cfg.moving_min_extent_m


def _forward(chord: np.ndarray, heading: np.ndarray, speed: float, cfg: Config) -> bool:
    """Could a vehicle driving along ``heading`` at ``speed`` (m/s) reach the far end of ``chord``? Vehicles drive
    forwards: the chord across a hidden stretch lies within ``stitch_max_turn_deg`` of the heading at either
    end. Below ``stitch_heading_min_speed_ms`` the heading is the boxes' jitter and is not used."""
    if speed < cfg.stitch_heading_min_speed_ms or not np.any(chord) or not np.any(heading):
        return True
    c = float(chord @ heading / (np.linalg.norm(chord) * np.linalg.norm(heading)))
    return c >= np.cos(np.deg2rad(cfg.stitch_max_turn_deg))


def gap_veto(cams: Cameras, depth: DepthMaps, cfg: Config, W: int, H: int):
    """Stitching's veto: ``plausible(a_end_xy, b_start_xy, f_end, f_start, cls, in_view=False)`` is False where the
    object, moving straight across the gap, would have been in plain view in too many of its frames
    (``stitch_max_unexplained_frac``, ``unexplained_gap_frames``), or, with ``in_view``, out of the view in any of
    them (``gap_poses``)."""

    def plausible(p1, p0, f1, f0, c, in_view=False):
        if in_view and not all(seen for *_, seen in gap_poses(p1, p0, f1, f0, c, cams, cfg, W, H)):
            return False  # tested first: it casts no ray
        allowed = cfg.stitch_max_unexplained_frac * (f0 - f1 - 1) + 1
        return unexplained_gap_frames(p1, p0, f1, f0, c, cams, depth, cfg, W, H, allowed) <= allowed

    return plausible


def tracklet_pieces(cfg: Config, layout: Layout, m: mf.Manifest, frames: dict, det: dict, cams: Cameras,
                    depth: DepthMaps) -> tuple[list[list[int]], list[list[int]], list[dict], object]:
    """Linking's tracklets (detection ids; ``det["_xy"]`` gets each box's ground position), those of two or more
    detections that stitching joins, their ``tracklet_ends`` and the veto ``join_cost`` takes (``gap_veto``)."""
    W, H = frames["width"][0], frames["height"][0]
    _, image_dir = mf.input_paths(m, layout)
    colour = box_colours(frames, det, image_dir)
    groups = link(len(frames["frame"]), cams, det, cfg, m.sample_rate_hz, colour)
    plausible = gap_veto(cams, depth, cfg, W, H)
    pieces = [g for g in groups if len(g) >= 2]
    err = cut_centre_errors(pieces, det, cams, m.sample_rate_hz, cfg)
    ends = [tracklet_ends(g, det, det["_xy"], colour, cfg, m.sample_rate_hz, err) for g in pieces]
    return groups, pieces, ends, plausible


def tracklets(cfg: Config, layout: Layout, m: mf.Manifest, frames: dict, det: dict, cams: Cameras,
              depth: DepthMaps) -> tuple[list[list[int]], int]:
    """Detection ids per track after linking and stitching (``det["_xy"]`` gets each box's ground position), and
    how many tracklets linking made."""
    groups, pieces, ends, plausible = tracklet_pieces(cfg, layout, m, frames, det, cams, depth)
    return stitch_ends(pieces, ends, cfg, m.sample_rate_hz, plausible), len(groups)


def stage_inputs(layout: Layout) -> tuple[dict, dict, Cameras, DepthMaps]:
    """What the stage reads: the frames, the detections, the cameras over the ground and the depth maps."""
    frames = schema.read_parquet(layout.frames, "frames").to_pydict()
    det = schema.read_parquet(layout.detections, "detections").to_pydict()
    poses = schema.read_parquet(layout.poses, "poses").to_pydict()
    return frames, det, Cameras(poses, Ground.load(layout.ground_plane)), DepthMaps(layout.depth, cache_frames=4)


def run(cfg: Config, layout: Layout, m: mf.Manifest) -> Path:
    frames, det, cams, depth = stage_inputs(layout)
    W, H = frames["width"][0], frames["height"][0]
    if m.source.tracks or m.source.target:
        if m.source.tracks:
            src = Path(m.source.tracks)
            rows = import_annotations(src, frames, cams, cfg)
        else:
            src = Path(m.source.target)
            rows = import_rows(src, target_rows(m, frames), frames, cams, cfg)
        schema.write_parquet(rows, "tracks", layout.tracks)
        report = {"imported_from": str(src), "moving_tracks": len(set(rows["track_id"])),
                  "occluded_tracks": len({t for t, o in zip(rows["track_id"], rows["occluded"]) if o}),
                  "rows": len(rows["frame"]), "occluded_rows": int(sum(rows["occluded"]))}
        atomic_write_text(layout.tracks_report, json.dumps(report, indent=2))
        info(f"  imported {report['moving_tracks']} tracks ({report['occluded_tracks']} occluded at some point), "
             f"{report['rows']} rows from {src}")
        return layout.tracks
    groups, n_before = tracklets(cfg, layout, m, frames, det, cams, depth)
    n_stitched = len(groups)
    xy = det["_xy"]
    xy_whole = unclipped_positions(groups, det, cams, cfg, W, H)
    boxes = np.column_stack([det["x"], det["y"], det["w"], det["h"]]).astype(float)
    cls = np.array(det["class_id"])
    rows = {k: [] for k in ("track_id", "frame", "x", "y", "w", "h", "source", "det_id", "occluded", "evidence",
                            "visible_fraction", "ground_xy", "class_id")}
    groups = [ids for ids in groups if len(ids) >= cfg.min_detections]
    frs = [np.array([det["frame"][i] for i in ids]) for ids in groups]
    # smooth ground path (robust against boxes cut by occluders)
    xy_path = xy_whole if cfg.path_whole_boxes else xy
    smooth = [np.column_stack([_moving_median(fr, xy_path[ids][:, k], 2) for k in range(2)])
              for fr, ids in zip(frs, groups)]
    motion = [ground_motion(fr, xy_whole[ids], m.sample_rate_hz, cfg) for fr, ids in zip(frs, groups)]
    moved = [moves(fr, extent, sp, m.sample_rate_hz, cfg) for fr, (extent, sp) in zip(frs, motion)]
    passers = [(frs[k], smooth[k]) for k in range(len(groups)) if moved[k]]
    stationary, kept, waiting = [], 0, 0
    per_frame_rows: dict[int, list[int]] = {}
    plans: list[_Plan] = []
    for ids, fr, sm, (extent, sp), own in progress(list(zip(groups, frs, smooth, motion, moved)), "linking tracks"):
        c = int(np.bincount(cls[ids]).argmax())
        lane = None
        if not own:
            lane = in_traffic(np.median(sm, axis=0), int(fr[0]), int(fr[-1]), passers, cfg, m.sample_rate_hz)
            if lane is None:
                stationary.append({"detections": len(ids), "extent_m": extent, "median_speed_ms": float(np.median(sp)),
                                   "first_frame": int(fr[0]), "last_frame": int(fr[-1])})
                continue
            waiting += 1
        tid = kept
        kept += 1
        # the smoothed path interpolated over gaps
        allf = np.arange(fr[0], fr[-1] + 1)
        path = np.column_stack([np.interp(allf, fr, sm[:, k]) for k in range(2)])
        yaw = headings(path, max(1, round(cfg.heading_half_window_s * m.sample_rate_hz)), cfg.heading_chord_m)
        if lane is not None:  # it waits in the lane, facing along it: its own few metres give no heading
            yaw = np.full(len(path), lane)
        dims = CLASS_DIMS.get(c, CLASS_DIMS[1])
        det_at = dict(zip(fr.tolist(), ids))
        gap_len = np.zeros(len(allf), int)
        k = 0
        while k < len(allf):
            if allf[k] in det_at:
                k += 1
                continue
            j = k
            while j < len(allf) and allf[j] not in det_at:
                j += 1
            gap_len[k:j] = j - k
            k = j
        # typical box size relative to the expected box: the track's 75th percentile of area ratios
        exp = {}
        for k, f in enumerate(allf):
            if cams.ok[int(f)]:
                exp[int(f)] = cams.box_of(int(f), path[k], yaw[k], dims)
        ratio = {f: boxes[i][2] * boxes[i][3] / max(_clip(exp[f][0], W, H)[2] * _clip(exp[f][0], W, H)[3], 1e-6)
                 for f, i in det_at.items() if f in exp}
        usual = float(np.percentile(list(ratio.values()), 75)) if ratio else 1.0
        plans.append(_Plan(tid, c, ids, fr, allf, path, yaw, dims, det_at, gap_len, exp, ratio, usual))
    for (tid, c, ids, fr, allf, path, yaw, dims, det_at, gap_len, exp, ratio, usual), hidden in zip(
            plans, hidden_fractions(plans, depth, cams, boxes, cfg)):
        for k, f in enumerate(allf):
            f = int(f)
            if not cams.ok[f]:
                continue
            exp_box, _ = exp[f]
            ev = []
            if f in det_at:
                i = det_at[f]
                b = boxes[i]
                src, did = "detected", int(i)
            else:
                src, did = "interpolated", -1
                b = _interp_box(f, fr, boxes[ids], exp_box, cams, path, yaw, dims, allf, W, H)
                if gap_len[k] >= cfg.min_gap_for_occlusion and _detectable(exp_box, b, cfg, W, H):
                    ev.append("gap")
            if hidden[k] >= cfg.depth_min_fraction:
                ev.append("depth")
            seen = 1.0 - (hidden[k] if np.isfinite(hidden[k]) else 0.0)
            if src == "detected" and f in ratio:
                seen = min(seen, ratio[f] / max(usual, 1e-6))  # a box cut short by an occluder
            elif "gap" in ev:
                seen = 0.0  # detectable and not detected: hidden
            if b[2] <= 0.5 or b[3] <= 0.5:
                continue
            rows["track_id"].append(tid)
            rows["frame"].append(f)
            rows["x"].append(b[0]), rows["y"].append(b[1]), rows["w"].append(b[2]), rows["h"].append(b[3])
            rows["source"].append(src)
            rows["det_id"].append(did)
            rows["evidence"].append("+".join(ev))
            rows["occluded"].append(bool(ev))
            rows["visible_fraction"].append(float(np.clip(seen, 0.0, 1.0)))
            rows["ground_xy"].append(path[k])
            rows["class_id"].append(c)
            per_frame_rows.setdefault(f, []).append(len(rows["frame"]) - 1)
    if cfg.use_overlap:
        _overlap_evidence(rows, per_frame_rows, cams)
    rows["ground_xy"] = np.array(rows["ground_xy"], float).reshape(-1, 2)
    for k in ("x", "y"):
        rows[k] = np.clip(np.array(rows[k], float), 0, None)
    rows["w"] = np.minimum(np.array(rows["w"]), W - rows["x"])
    rows["h"] = np.minimum(np.array(rows["h"]), H - rows["y"])
    schema.write_parquet(rows, "tracks", layout.tracks)
    occ_tracks = len({t for t, o in zip(rows["track_id"], rows["occluded"]) if o})
    report = {"tracklets": n_before, "after_stitching": n_stitched, "moving_tracks": kept, "in_traffic_tracks": waiting,
              "occluded_tracks": occ_tracks, "stationary_tracks": stationary,
              "rows": len(rows["frame"]), "occluded_rows": int(sum(rows["occluded"])),
              "interpolated_rows": int(sum(s == "interpolated" for s in rows["source"]))}
    atomic_write_text(layout.tracks_report, json.dumps(report, indent=2))
    info(f"  {kept} moving tracks ({occ_tracks} occluded at some point; {waiting} still while seen, in a lane others "
         f"drove), "
         f"{len(stationary)} stationary dropped; "
         f"{report['rows']} rows, {report['interpolated_rows']} interpolated, {report['occluded_rows']} occluded")
    return layout.tracks


class _Plan(NamedTuple):
    """A kept track before its rows: its identity and class, detections, frames, ground path and headings, the
    boxes expected on that path and how the detected boxes compare with them."""
    tid: int
    c: int
    ids: list[int]
    fr: np.ndarray
    allf: np.ndarray
    path: np.ndarray
    yaw: np.ndarray
    dims: tuple
    det_at: dict
    gap_len: np.ndarray
    exp: dict
    ratio: dict
    usual: float


def hidden_fractions(plans: list[_Plan], depth: DepthMaps, cams: Cameras, boxes: np.ndarray,
                     cfg: Config) -> list[np.ndarray]:
    """Each track's hidden fraction per frame (structure in front of its cuboid, ``occluded_fraction``), smoothed
    over a few frames: occlusion by static structure comes and goes gradually, a one-frame blip is the refit's
    noise. Evaluated frame by frame across the tracks, so each frame's depth map is read once: track by track, the
    maps' 8-frame cache missed on nearly every one of seq0's 3,830 evaluations (887 maps); the fractions are the
    same."""
    out = [np.full(len(P.allf), np.nan) for P in plans]
    todo = sorted((int(f), n, k) for n, P in enumerate(plans) for k, f in enumerate(P.allf) if cams.ok[int(f)])
    for f, n, k in progress(todo, "hidden fractions"):
        P = plans[n]
        out[n][k] = occluded_fraction(depth, cams, f, P.path[k], P.yaw[k], P.dims, cfg,
                                      boxes[P.det_at[f]] if f in P.det_at else None)
    if cfg.depth_smooth_frames > 1:
        out = [_moving_median(P.allf, h, cfg.depth_smooth_frames // 2) for P, h in zip(plans, out)]
    return out


def moves(fr: np.ndarray, extent: float, sp: np.ndarray, fps: float, cfg: Config) -> bool:
    """Does a track move on its own (``ground_motion``'s extent and speeds)? Its path spans ``moving_min_extent_m``,
    and it is faster than ``moving_min_speed_ms`` in a quarter of its track or for ``moving_min_time_s`` in all."""
    if extent < cfg.moving_min_extent_m:
        return False
    fast = sp >= cfg.moving_min_speed_ms
    return bool(np.percentile(sp, 75) >= cfg.moving_min_speed_ms
                or fast.mean() * (fr[-1] - fr[0]) / fps >= cfg.moving_min_time_s)


def ground_motion(fr: np.ndarray, P: np.ndarray, fps: float, cfg: Config) -> tuple[float, np.ndarray]:
    """Extent (m) of a track's smoothed ground path and its speeds (m/s) over the moving-rule's baseline."""
    # a window of at most a quarter of the track: the median's truncated windows at the ends would otherwise
    # halve the extent of a short glimpse (5 detections of a car crossing 5 m read 1.2-2.2 m with windows of 5)
    half = min(max(int(round(cfg.moving_smooth_s * fps / 2)), 0), (len(fr) - 1) // 4)
    S = np.column_stack([_moving_median(fr, P[:, k], half) for k in range(2)])
    extent = float(np.max(np.linalg.norm(S[:, None] - S[None], axis=2)))
    base = min(max(int(round(cfg.moving_baseline_s * fps)), 1), int(fr[-1] - fr[0]))
    if base < 1:
        return extent, np.zeros(1)
    j = np.searchsorted(fr, fr + base)  # the first detection at least `base` frames later
    ok = j < len(fr)
    if not ok.any():
        j, ok = np.full(len(fr), len(fr) - 1), np.arange(len(fr)) == 0
    a, b = np.flatnonzero(ok), j[ok]
    sp = np.linalg.norm(S[b] - S[a], axis=1) / (fr[b] - fr[a]) * fps
    return extent, sp


def in_traffic(spot: np.ndarray, f0: int, f1: int, passers: list[tuple[np.ndarray, np.ndarray]],
               cfg: Config, fps: float) -> float | None:
    """Is a vehicle that stood still while seen (frames ``f0``-``f1``, median ground position ``spot``) standing in
    a lane? It is when one of the ``passers`` (frames and smoothed ground path of each track that moved on its own)
    drove through its place at another time: two vehicles cannot stand in one place at once, so a place another
    vehicle drove through is road, not a parking bay. Within ``traffic_spot_m``, with the passer's path running on
    ``traffic_through_m`` either side, or coming into (leaving) the view there at ``traffic_through_speed_ms``.
    Returns the lane's direction there (rad), the way the waiting vehicle faces, or None."""
    for fr, path in passers:
        if len(path) < 2:
            continue
        a, ab = path[:-1], np.diff(path, axis=0)
        seg = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
        t = np.clip(np.einsum("ij,ij->i", spot - a, ab) / seg, 0.0, 1.0)
        d = np.linalg.norm(a + t[:, None] * ab - spot, axis=1)
        k = int(np.argmin(d))
        run = np.r_[0.0, np.cumsum(np.sqrt(seg))]
        along = run[k] + t[k] * np.sqrt(seg[k])
        when = fr[k] + t[k] * (fr[k + 1] - fr[k])
        fast = cfg.traffic_through_speed_ms
        through = all(run_on >= cfg.traffic_through_m or fast > 0 and _end_speed(fr, path, end, fps) >= fast
                      for run_on, end in ((along, 0), (run[-1] - along, -1)))
        if d[k] <= cfg.traffic_spot_m and through and not f0 <= when <= f1:
            return float(np.arctan2(ab[k, 1], ab[k, 0]))
    return None


def _end_speed(fr: np.ndarray, path: np.ndarray, end: int, fps: float, seconds: float = 1.0) -> float:
    """A smoothed path's speed (m/s) over its first (``end`` 0) or last (-1) ``seconds`` (its whole length where
    shorter): 1 s, as the moving rule's ``moving_baseline_s``, over which a cast's jitter reads well under 1 m/s."""
    base = max(int(round(seconds * fps)), 1)
    if end == 0:
        a, b = 0, min(int(np.searchsorted(fr, fr[0] + base)), len(fr) - 1)
    else:
        a, b = max(int(np.searchsorted(fr, fr[-1] - base, side="right")) - 1, 0), len(fr) - 1
    return float(np.linalg.norm(path[b] - path[a]) / (fr[b] - fr[a]) * fps) if fr[b] > fr[a] else 0.0


def _moving_median(t: np.ndarray, v: np.ndarray, half: int) -> np.ndarray:
    """Running median over index windows of 2 half + 1 (NaN entries ignored; NaN where a window has none)."""
    out = np.full(len(v), np.nan)
    for i in range(len(v)):
        w = v[max(0, i - half): i + half + 1]
        w = w[np.isfinite(w)]
        if len(w):
            out[i] = np.median(w)
    return out


def headings(path: np.ndarray, h: int, chord_m: float) -> np.ndarray:
    """Heading (rad) at every point of a ground path (one row a frame): the direction of the chord from a point at
    least ``h`` frames before to one at least ``h`` after, each widened until it lies ``chord_m`` from the frame's
    point (or to the path's end). Where the chord is shorter than ``chord_m`` the last such heading is carried."""
    n = len(path)
    ahead, behind = np.empty(n, int), np.empty(n, int)
    for i in range(n):
        far = np.linalg.norm(path - path[i], axis=1) >= chord_m
        a = np.flatnonzero(far[min(i + h, n - 1):]) + min(i + h, n - 1)
        b = np.flatnonzero(far[:max(i - h, 0) + 1])
        ahead[i] = a[0] if len(a) else n - 1
        behind[i] = b[-1] if len(b) else 0
    vel = path[ahead] - path[behind]
    return _hold(np.arctan2(vel[:, 1], vel[:, 0]), np.linalg.norm(vel, axis=1) >= chord_m)


def _hold(yaw: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Carry the last reliable heading through stops."""
    out = yaw.copy()
    if not ok.any():
        return out
    last = yaw[np.argmax(ok)]
    for i in range(len(yaw)):
        if ok[i]:
            last = yaw[i]
        out[i] = last
    return out


def _clip(b, W, H):
    x0, y0 = max(b[0], 0), max(b[1], 0)
    x1, y1 = min(b[0] + b[2], W), min(b[1] + b[3], H)
    return np.array([x0, y0, max(x1 - x0, 0), max(y1 - y0, 0)])


def _interp_box(f, fr, bx, exp_box, cams, path, yaw, dims, allf, W, H):
    """Box across a gap: the expected box at the interpolated ground position, scaled like the neighbouring boxes."""
    k0 = np.searchsorted(fr, f) - 1
    k1 = k0 + 1
    ratios = []
    for k in (k0, k1):
        ff = int(fr[k])
        e, _ = cams.box_of(ff, path[ff - allf[0]], yaw[ff - allf[0]], dims)
        ratios.append((bx[k][2] / max(e[2], 1e-6), bx[k][3] / max(e[3], 1e-6)))
    a = (f - fr[k0]) / (fr[k1] - fr[k0])
    rw = (1 - a) * ratios[0][0] + a * ratios[1][0]
    rh = (1 - a) * ratios[0][1] + a * ratios[1][1]
    cx, cy = exp_box[0] + exp_box[2] / 2, exp_box[1] + exp_box[3] / 2
    w, h = exp_box[2] * min(max(rw, 0.5), 1.5), exp_box[3] * min(max(rh, 0.5), 1.5)
    return _clip(np.array([cx - w / 2, cy - h / 2, w, h]), W, H)


@lru_cache(maxsize=8)
def _structure_depth(depth: DepthMaps, f: int) -> tuple[np.ndarray, int]:
    """The frame's grid of structure z-depth (inf where the first hit is ground or unknown), and its stride."""
    g = depth.grid(f)
    return np.where(g["structure"] & g["valid"], g["depth"], np.inf).astype(np.float32), g["stride"]


def _cuboid_depth(cams: "Cameras", f: int, centres: np.ndarray, yaw: float, dims, uv: np.ndarray) -> np.ndarray:
    """z-depth at which each pixel's ray enters the cuboid (one row per centre; inf where it misses): the body of
    a vehicle of the class's size, from 0.25 m above the ground to its height (slab test)."""
    K, R, t = cams.K[f], cams.R[f], cams.t[f]
    d = np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))]) @ R
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # ground -> object axes
    d = d @ Rz.T
    L, Wd, Hh = dims
    lo, hi = np.array([-L / 2, -Wd / 2, 0.25]), np.array([L / 2, Wd / 2, Hh])
    d = np.where(np.abs(d) < 1e-12, 1e-12, d)
    C = -R.T @ t
    P = np.atleast_2d(centres)
    o = (C[None, :] - cams.ground.lift(P)) @ Rz.T  # camera centre in each object's axes
    inv = 1.0 / d
    t1 = (lo[None, None, :] - o[:, None, :]) * inv[None]
    t2 = (hi[None, None, :] - o[:, None, :]) * inv[None]
    tn = np.minimum(t1, t2).max(axis=2)
    tf = np.maximum(t1, t2).min(axis=2)
    return np.where((tn <= tf) & (tf > 0), tn, np.inf)  # rays have camera z = 1: t is z-depth


def occluded_fraction(depth: DepthMaps, cams: "Cameras", f: int, xy, yaw: float, dims, cfg: Config,
                      det_box=None) -> float:
    """Fraction of the object's pixels inside the image that scene structure hides (the truth's visible fraction,
    estimated): its cuboid is ray-cast through the depth grid's cells and compared with the structure's depth.

    With a detection box and structure nearby, the object is first moved (along its heading by up to half its
    length, then across it by a third of its width) to where the box of its visible pixels best matches the detection:
    a box cut by a tree is centred on the visible part, which would otherwise pull the cuboid out from behind it.
    """
    try:
        near, s = _structure_depth(depth, f)
    except KeyError:
        return 0.0
    gh, gw = near.shape
    xy = np.asarray(xy, float)
    box, zc = cams.box_of(f, xy, yaw, dims)
    lo, hi = box[:2], box[:2] + box[2:]
    if det_box is not None:
        pad = max(cfg.depth_fit_near_px, 0.5 * float(box[2:].max()))  # the candidates' boxes stay inside
        lo = np.minimum(lo, det_box[:2]) - pad
        hi = np.maximum(hi, det_box[:2] + det_box[2:]) + pad
    c0, r0 = max(int(lo[0] // s), 0), max(int(lo[1] // s), 0)
    c1, r1 = min(int(hi[0] // s) + 1, gw), min(int(hi[1] // s) + 1, gh)
    if c1 <= c0 or r1 <= r0 or zc <= 0:
        return 0.0
    step = max(1, int(np.ceil(np.sqrt((c1 - c0) * (r1 - r0) / 12000))))  # at most ~12000 rays per candidate
    region = near[r0:r1:step, c0:c1:step]
    if not np.any(region < zc - cfg.depth_margin_m):
        return 0.0  # no structure in front anywhere near
    cc, rr = np.meshgrid(np.arange(c0, c1, step), np.arange(r0, r1, step))
    uv = np.column_stack([cc.ravel() * s + s / 2, rr.ravel() * s + s / 2])
    sd = region.ravel()
    target = None if det_box is None else np.r_[det_box[:2], det_box[:2] + det_box[2:]]

    def score(centres):
        """(error of the visible pixels' box against the detection, hidden fraction) per centre."""
        out = []
        for z in _cuboid_depth(cams, f, np.array(centres), yaw, dims, uv):
            hit = np.isfinite(z)
            seen = hit & ~(sd < z - cfg.depth_margin_m)
            if not seen.any():
                out.append((np.inf, 1.0 if hit.any() else 0.0))
                continue
            frac = 1.0 - seen.sum() / hit.sum()
            if target is None:
                out.append((0.0, float(frac)))
                continue
            u = uv[seen]
            vb = np.r_[u.min(0) - step * s / 2, u.max(0) + step * s / 2]
            out.append((float(np.abs(vb - target).sum()), float(frac)))
        return out

    if det_box is None:
        return score([xy])[0][1]
    # coarse to fine: along the heading first, then across it
    L, Wd, _ = dims
    hd = np.array([np.cos(yaw), np.sin(yaw)])
    lat = np.array([-hd[1], hd[0]])
    along = [xy + a * hd for a in np.linspace(-0.5 * L, 0.5 * L, 11)]
    sc = score(along)
    k = int(np.argmin([e + 1e-3 * abs(i - 5) for i, (e, _) in enumerate(sc)]))  # ties: the unmoved position
    best = sc[k]
    across = [along[k] + b * lat for b in (-Wd / 3, Wd / 3)]
    for e, frac in score(across):
        if e < best[0] - 1e-6:
            best = (e, frac)
    return best[1] if np.isfinite(best[0]) else 0.0


def _overlap_evidence(rows, per_frame, cams) -> None:
    """A box overlapped by another track's box whose object is nearer the camera is (partly) occluded."""
    for f, idx in per_frame.items():
        if len(idx) < 2:
            continue
        C = -cams.R[f].T @ cams.t[f]
        for a in idx:
            for b in idx:
                if a == b:
                    continue
                ba = np.array([rows[k][a] for k in ("x", "y", "w", "h")])
                bb = np.array([rows[k][b] for k in ("x", "y", "w", "h")])
                ix = max(0, min(ba[0] + ba[2], bb[0] + bb[2]) - max(ba[0], bb[0]))
                iy = max(0, min(ba[1] + ba[3], bb[1] + bb[3]) - max(ba[1], bb[1]))
                if ix * iy > 0.15 * ba[2] * ba[3]:
                    da = np.linalg.norm(np.r_[rows["ground_xy"][a], 0] - C)
                    db = np.linalg.norm(np.r_[rows["ground_xy"][b], 0] - C)
                    if db < da:
                        rows["evidence"][a] = "+".join(x for x in (rows["evidence"][a], "overlap") if x)
                        rows["occluded"][a] = True
