"""Pinhole cameras in the JSON convention of DESIGN.md.

``{"position": [x, y, z], "target": [x, y, z], "up": [0, 1, 0], "fov_deg": 40.0, "width": 256, "height": 256}``,
``fov_deg`` being the horizontal field of view. Image rows grow downwards, columns to the right, and the
camera looks from ``position`` at ``target`` (Mitsuba's ``look_at``).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from .errors import CameraError

DEFAULT_DISTANCE = 2.2
"""Distance of the default camera from the centre of the normalised object."""
DEFAULT_FOV_DEG = 40.0
"""Horizontal field of view of the default camera; the [-0.5, 0.5] cube fills about 70% of the width."""
DEFAULT_SIZE = 256
"""Default image width and height in pixels."""
MAX_SIZE = 8192
"""Largest accepted image side."""
MAX_COORDINATE = 1e12
"""Largest accepted size of a camera coordinate (beyond it the camera's arithmetic loses its digits)."""
MIN_FILE_SIZE = 16
"""The least width and height of a camera read from a file (the input videos are read at its size)."""


@dataclass(frozen=True)
class Camera:
    position: tuple[float, float, float]
    """Centre of projection."""
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Point the optical axis passes through."""
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    """Approximate up direction (need not be orthogonal to the viewing direction)."""
    fov_deg: float = DEFAULT_FOV_DEG
    """Horizontal field of view in degrees."""
    width: int = DEFAULT_SIZE
    """Image width in pixels."""
    height: int = DEFAULT_SIZE
    """Image height in pixels."""

    def __post_init__(self):
        for name in ("position", "target", "up"):
            value = getattr(self, name)
            try:
                if any(isinstance(x, bool) for x in value):
                    raise TypeError  # JSON's true is not the number 1
                vec = tuple(float(x) for x in value)
            except (TypeError, ValueError):
                raise CameraError(f"camera {name} must be three numbers, got {value!r}") from None
            if len(vec) != 3 or not all(math.isfinite(x) for x in vec):
                raise CameraError(f"camera {name} must be three finite numbers, got {value!r}")
            if max(abs(x) for x in vec) > MAX_COORDINATE:
                raise CameraError(f"camera {name} must be three numbers of at most {MAX_COORDINATE:g} in size, got "
                                  f"{value!r}")
            object.__setattr__(self, name, vec)
        try:
            if any(isinstance(x, bool) for x in (self.fov_deg, self.width, self.height)):
                raise TypeError
            fov, width, height = float(self.fov_deg), int(self.width), int(self.height)
        except (TypeError, ValueError):
            raise CameraError("camera fov_deg, width and height must be numbers") from None
        if not (0.0 < fov < 180.0):
            raise CameraError(f"camera fov_deg must lie in (0, 180), got {self.fov_deg}")
        if not (1 <= width <= MAX_SIZE and 1 <= height <= MAX_SIZE) or width != self.width or height != self.height:
            raise CameraError(f"camera width and height must be integers in [1, {MAX_SIZE}], got {self.width}x{self.height}")
        object.__setattr__(self, "fov_deg", fov)
        forward = np.subtract(self.target, self.position)
        if np.linalg.norm(forward) < 1e-9:
            raise CameraError("camera position and target coincide")
        if np.linalg.norm(np.cross(forward, self.up)) < 1e-9 * np.linalg.norm(forward) * max(np.linalg.norm(self.up), 1e-30):
            raise CameraError("camera up is parallel to the viewing direction (or zero)")

    # --- frames and projection -------------------------------------------------------------------
    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(right, up, forward) unit vectors of the camera in world coordinates."""
        forward = np.subtract(self.target, self.position).astype(np.float64)
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, self.up)
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        return right, up, forward

    @property
    def focal_px(self) -> float:
        """Focal length in pixels (square pixels, horizontal field of view)."""
        return 0.5 * self.width / math.tan(math.radians(self.fov_deg) / 2)

    def project(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Project world points to continuous pixel coordinates.

        Shape:
            points: [..., 3] -> (uv [..., 2] with u = column and v = row, pixel centres at +0.5; depth [...]).
        """
        if points.shape[-1] != 3:
            raise CameraError(f"points must have a trailing dimension of 3, got shape {tuple(points.shape)}")
        import torch

        right, up, forward = (torch.as_tensor(b, dtype=points.dtype, device=points.device) for b in self.basis())
        rel = points - torch.as_tensor(self.position, dtype=points.dtype, device=points.device)
        depth = rel @ forward
        u = 0.5 * self.width + self.focal_px * (rel @ right) / depth
        v = 0.5 * self.height - self.focal_px * (rel @ up) / depth
        return torch.stack([u, v], dim=-1), depth

    # --- transforms ------------------------------------------------------------------------------
    def orbit(self, degrees: float) -> "Camera":
        """The camera turned by ``degrees`` about the up axis through its target (right-handed)."""
        axis = np.asarray(self.up, np.float64)
        axis /= np.linalg.norm(axis)
        angle = math.radians(degrees)
        rel = np.subtract(self.position, self.target)
        rotated = (rel * math.cos(angle) + np.cross(axis, rel) * math.sin(angle)
                   + axis * np.dot(axis, rel) * (1 - math.cos(angle)))
        return replace(self, position=tuple(np.add(self.target, rotated)))

    def transformed(self, scale: float, offset) -> "Camera":
        """The same view after mapping the world by ``x -> scale * x + offset`` (e.g. mesh normalisation)."""
        offset = np.asarray(offset, np.float64)
        return replace(self, position=tuple(scale * np.asarray(self.position) + offset),
                       target=tuple(scale * np.asarray(self.target) + offset))

    def resized(self, width: int, height: int) -> "Camera":
        return replace(self, width=width, height=height)

    # --- JSON ----------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = asdict(self)
        for key in ("position", "target", "up"):
            d[key] = list(d[key])
        return d

    @classmethod
    def from_dict(cls, data) -> "Camera":
        if not isinstance(data, dict):
            raise CameraError(f"a camera must be a JSON object, got {type(data).__name__}")
        unknown = set(data) - {"position", "target", "up", "fov_deg", "width", "height"}
        if unknown:
            raise CameraError(f"unknown camera field(s): {', '.join(sorted(unknown))}")
        if "position" not in data:
            raise CameraError("camera needs a position")
        return cls(**data)


def default_camera(width: int = DEFAULT_SIZE, height: int = DEFAULT_SIZE) -> Camera:
    """The documented default: looking at the normalised object from +Z, +Y up, 40 degrees horizontal."""
    return Camera(position=(0.0, 0.0, DEFAULT_DISTANCE), width=width, height=height)


def visible_vertices(points: np.ndarray, normals: np.ndarray, uv: np.ndarray, depth: np.ndarray, position,
                     width: int, height: int, margin: float = 0.0, facing: float = 0.0, slack: float = 0.03,
                     cell: int = 2) -> np.ndarray:
    """Which ``points`` [V, 3] a camera at ``position`` sees, from their projections ``uv`` [V, 2] (pixels) and
    ``depth`` [V] in a ``width`` x ``height`` image: facing it (normal . direction to the camera above ``facing``
    times that distance), at least ``margin`` pixels inside the image, in front of it, and within ``slack`` of the
    nearest projected point's depth in their ``cell`` x ``cell``-pixel cell (a z-buffer of the points themselves:
    a point far behind the surface nearest the camera is hidden). -> bool [V]."""
    to_cam = np.asarray(position) - points
    front = (normals * to_cam).sum(1) > facing * np.linalg.norm(to_cam, axis=1)
    uv = np.nan_to_num(uv, nan=-1.0, posinf=-1.0, neginf=-1.0)  # a point that projects nowhere is outside
    inside = ((uv[:, 0] >= margin) & (uv[:, 0] < width - margin) & (uv[:, 1] >= margin) & (uv[:, 1] < height - margin)
              & (depth > 0))
    cw, ch = (width + cell - 1) // cell, (height + cell - 1) // cell
    cells = (np.clip(np.floor(uv[:, 1] / cell), 0, ch - 1).astype(np.int64) * cw
             + np.clip(np.floor(uv[:, 0] / cell), 0, cw - 1).astype(np.int64))
    nearest = np.full(cw * ch, np.inf)
    np.minimum.at(nearest, cells[inside], depth[inside])
    return front & inside & (depth < nearest[cells] + slack)


def orthogonal_views(camera: Camera) -> list[Camera]:
    """The input camera followed by the three other orthogonal views about its up axis.

    Order: input (front), +90 degrees, +180 degrees (back), +270 degrees, the Motion-80 evaluation family.
    """
    return [camera] + [camera.orbit(a) for a in (90.0, 180.0, 270.0)]


def load_cameras(path: str | Path) -> list[Camera]:
    """Read one camera or a list of cameras from a JSON file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise CameraError(f"camera file not found: {path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CameraError(f"cannot read camera file {path}: {exc}") from None
    items = data if isinstance(data, list) else [data]
    if not items:
        raise CameraError(f"camera file {path} holds an empty list")
    cameras = [Camera.from_dict(item) for item in items]
    for i, cam in enumerate(cameras):
        if min(cam.width, cam.height) < MIN_FILE_SIZE:
            raise CameraError(f"camera {i} of {path} is {cam.width}x{cam.height} pixels; a camera must be at least "
                              f"{MIN_FILE_SIZE} pixels a side")
    return cameras


def save_cameras(path: str | Path, cameras: list[Camera]) -> None:
    data = [c.to_dict() for c in cameras]
    Path(path).write_text(json.dumps(data[0] if len(data) == 1 else data, indent=2))
