"""The process's thread pools."""

from __future__ import annotations

import os
from collections.abc import Mapping

from threadpoolctl import ThreadpoolController


class OneBlasThread:
    """``with OneBlasThread():`` runs its block with NumPy's BLAS (OpenBLAS) on one thread, then restores it.

    The renderer's matrix products are tall and thin (a frame's rays times a 3x3 rotation, the normals times the sun
    direction): splitting them saves little, and after each one OpenBLAS's idle worker spins for a while before it
    sleeps, taking a core from the threads that do the work (Open3D's ray caster, the noise thread, the build's other
    processes). Rendering 20 frames of 960x540 in one process on 2 cores, the second BLAS thread used 1.9 s of CPU
    in 2.5 s; with one BLAS thread a frame took 97 ms against 116-146 (``make bench`` synth_render has the figures
    side by side). The products do not change: with three terms to sum, each output element is one thread's dot
    product, whichever thread it is (the bench compares every file byte for byte).

    Made once (it lists the process's loaded BLAS libraries, about 1 ms), entered per frame (microseconds)."""

    def __init__(self):
        self._ctl = ThreadpoolController()
        self._limit = None

    def __enter__(self):
        self._limit = self._ctl.limit(limits=1, user_api="blas")
        return self

    def __exit__(self, *exc):
        self._limit.restore_original_limits()
        self._limit = None


def cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def shared_cores_env(jobs: int, environ: Mapping[str, str]) -> dict[str, str]:
    """What the environment of one of ``jobs`` processes sharing this machine's cores adds: OpenBLAS (NumPy's and
    SciPy's) gets the process's share, cores // jobs threads and at least one, unless the user has set it. More
    BLAS threads than that only spin: two sequences built side by side on 2 cores (``aatrack build seq0 seq1
    --jobs 2 --force depth --until tracks``) took 362 s with each process's two BLAS threads and 221 s with one
    (docs/measurements.md, "BLAS threads of parallel builds")."""
    if "OPENBLAS_NUM_THREADS" in environ:
        return {}
    return {"OPENBLAS_NUM_THREADS": str(max(1, cores() // max(1, jobs)))}
