"""Rendering and media I/O: the only package that imports Mitsuba / Dr.Jit (lazily, see backend.py).

- :mod:`render.renderer`: differentiable RGB + silhouette rendering of vertex-coloured animated meshes.
- :mod:`render.camera`: the JSON camera convention, the default camera and the orthogonal view family.
- :mod:`render.io`: meshes, animated glTF, videos, npz sequences and morph-target glTF export.
"""

from .camera import Camera, default_camera, load_cameras, orthogonal_views
from .errors import (AnimationError, BackendError, CameraError, InputError, Mesh4DError, MeshError,
                     OutputError, VideoError)

__all__ = ["Camera", "default_camera", "load_cameras", "orthogonal_views", "AnimationError", "BackendError",
           "CameraError", "InputError", "Mesh4DError", "MeshError", "OutputError", "VideoError"]
