"""Open3D, imported once, here.

Open3D's wheel links against the system library libusb-1.0, which a fresh
machine may lack; the ``libusb-package`` wheel ships it, so it is loaded first.
"""

from __future__ import annotations

import ctypes

try:
    import libusb_package

    _lib = libusb_package.get_library_path()
    if _lib:
        ctypes.CDLL(str(_lib), mode=ctypes.RTLD_GLOBAL)
except (ImportError, OSError):  # system libusb may be present instead
    pass

import numpy as np
import open3d as o3d  # noqa: E402

o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)


class RayScene:
    """A static set of triangle meshes that rays are cast against."""

    def __init__(self):
        self.scene = o3d.t.geometry.RaycastingScene()
        self.n = 0

    def add(self, vertices: np.ndarray, triangles: np.ndarray) -> int:
        gid = self.scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)),
        )
        self.n += 1
        return int(gid)

    def cast(self, rays: np.ndarray) -> dict[str, np.ndarray]:
        """rays: (..., 6) float32 [origin, direction]; returns t_hit, geometry_ids, primitive_ids, normals."""
        r = self.scene.cast_rays(o3d.core.Tensor.from_numpy(np.ascontiguousarray(rays, dtype=np.float32)))
        return {
            "t": r["t_hit"].numpy(),
            "geom": r["geometry_ids"].numpy(),
            "prim": r["primitive_ids"].numpy(),
            "normal": r["primitive_normals"].numpy(),
        }


INVALID_ID = int(o3d.t.geometry.RaycastingScene.INVALID_ID)
