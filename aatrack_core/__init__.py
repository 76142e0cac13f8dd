"""Pieces shared by the dataset builder and the tracker.

``aatrack_track`` never imports ``aatrack_build``; whatever both need (errors,
artifact layout, schemas and readers, camera and plane math) lives here.
"""

__version__ = "0.1.0"
