"""Rendering and media I/O: the only package that imports Mitsuba / Dr.Jit (lazily, see backend.py).

- :mod:`render.renderer`: differentiable RGB + silhouette rendering of vertex-coloured animated meshes.
- :mod:`render.camera`: the JSON camera convention, the default camera and the orthogonal view family.
- :mod:`render.io`: meshes, animated glTF, videos, npz sequences and morph-target glTF export.
"""

from .errors import (AnimationError, BackendError, CameraError, InputError, Mesh4DError, MeshError,
                     OutputError, VideoError)

_CAMERA = ("Camera", "default_camera", "load_cameras", "orthogonal_views")

__all__ = [*_CAMERA, "AnimationError", "BackendError", "CameraError", "InputError", "Mesh4DError", "MeshError",
           "OutputError", "VideoError"]


def __getattr__(name: str):
    # the camera's names on first use: importing render (for its errors, or render.console) loads no numpy, so that a
    # command can set up its handling of Ctrl-C first (render.interrupts)
    if name in _CAMERA:
        from . import camera

        return getattr(camera, name)
    raise AttributeError(f"module 'render' has no attribute {name!r}")
