"""Typed exceptions shared by every stage.

Library code raises these; command-line entry points turn them into one line on stderr and exit code 2.
"""

from __future__ import annotations

import numbers
from typing import Callable


class Mesh4DError(Exception):
    """Base class of every error this project raises on purpose."""


class InputError(Mesh4DError, ValueError):
    """A user-supplied file, option or array is unusable."""


class MeshError(InputError):
    """A mesh file is missing, unreadable or degenerate."""


class AnimationError(InputError):
    """An animated asset cannot be evaluated."""


class VideoError(InputError):
    """A video or image folder is missing, unreadable, empty or has unusable masks."""


class CameraError(InputError):
    """A camera description is malformed."""


class OutputError(Mesh4DError):
    """An output cannot be written (exists already, or the target is unwritable)."""


class BackendError(Mesh4DError, RuntimeError):
    """The rendering backend (Dr.Jit / Mitsuba) cannot be set up on this machine."""


def check_integer_fields(obj, bounds: dict[str, tuple[int, int]], label: Callable[[str], str]) -> None:
    """Raise :class:`InputError` unless each field ``name`` of ``obj`` is an integer (not a bool; numpy
    integers count) in ``bounds[name]`` (inclusive); ``label(name)`` names it in the message."""
    for name, (lo, hi) in bounds.items():
        value = getattr(obj, name)
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not lo <= value <= hi:
            raise InputError(f"{label(name)} must be an integer in [{lo}, {hi}], got {value!r}")
