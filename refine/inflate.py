"""A reference mesh from frame 0 alone, for ``refine VIDEO`` without ``--mesh``.

Offline default, :func:`inflate_silhouette`: silhouette inflation. The frame-0 mask's distance transform
d (in pixels) gives a depth profile h = sqrt(d (2R - d)) with R = max d, which is exactly a sphere for a
disc and a rounded slab for other shapes; the solid |z| <= h(x, y) is meshed by marching cubes (libigl),
smoothed (Taubin, volume-preserving) and coloured by projecting every vertex into frame 0. The mesh lives
in the coordinates of the camera it was built for (its silhouette matches frame 0 from that camera), so
the command hands that camera on with it.

External generators, :func:`generate_mesh`: a command template such as
``"python my_hunyuan.py --image {image} --out {output}"`` (run without a shell; ``{image}`` is frame 0 as
an RGBA PNG, ``{output}`` the .glb/.obj/.ply to write), or a Python entry point ``python:module:function``
called as ``function(image_path, output_path)``. Their meshes come in their own frame; the command's
frame-0 alignment step places them.
"""

from __future__ import annotations

import importlib
import math
import shlex
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from render.camera import Camera
from render.errors import InputError, MeshError
from render.io.mesh import Mesh, load_mesh


def inflate_silhouette(mask: np.ndarray, rgb: np.ndarray, camera: Camera, grid: int = 64,
                       depth_scale: float = 1.0, smooth_iters: int = 10) -> Mesh:
    """Watertight mesh whose silhouette from ``camera`` is ``mask`` [H, W] (frame 0), coloured from
    ``rgb`` [H, W, 3]. ``grid``: cells across the mask's bounding box's longer side."""
    import cv2
    import igl
    import trimesh

    from feedforward.data.procedural import clean_mesh

    m = (np.asarray(mask) > 0.5).astype(np.uint8)
    if m.sum() < 16:
        raise MeshError("frame 0's mask is (nearly) empty: no mesh can be inflated from it")
    ys, xs = np.nonzero(m)
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    side = max(x1 - x0, y1 - y0)
    cell_px = side / grid  # source pixels per cell
    pad = 3
    nx, ny = int(math.ceil((x1 - x0) / cell_px)) + 2 * pad, int(math.ceil((y1 - y0) / cell_px)) + 2 * pad
    # the mask resampled on the cell grid (cell centres), zero around
    gx = x0 + (np.arange(nx) - pad + 0.5) * cell_px
    gy = y0 + (np.arange(ny) - pad + 0.5) * cell_px
    map_x, map_y = np.meshgrid(gx.astype(np.float32), gy.astype(np.float32))
    small = cv2.remap(m.astype(np.float32), map_x - 0.5, map_y - 0.5, cv2.INTER_LINEAR, borderValue=0) > 0.5
    dist = cv2.distanceTransform(small.astype(np.uint8), cv2.DIST_L2, 5).astype(np.float64)
    radius = max(dist.max(), 1.0)
    height = np.sqrt(np.clip(dist * (2 * radius - dist), 0, None)) * depth_scale  # cells
    nz = int(math.ceil(height.max())) + pad
    zs = np.arange(-nz, nz + 1, dtype=np.float64)
    # implicit field, x fastest then y then z (igl's order): positive inside
    field = height[None, :, :] - np.abs(zs)[:, None, None]
    field[:, ~small] = -1.0
    gz, gyy, gxx = np.meshgrid(zs, np.arange(ny, dtype=np.float64), np.arange(nx, dtype=np.float64), indexing="ij")
    points = np.stack([gxx.ravel(), gyy.ravel(), gz.ravel()], axis=1)
    v, f, _ = igl.marching_cubes(-field.ravel(), points, nx, ny, 2 * nz + 1, 0.0)
    if len(f) == 0:
        raise MeshError("silhouette inflation produced no surface")
    v, f = clean_mesh(v, f)
    mesh = trimesh.Trimesh(v, f, process=False)
    if smooth_iters:
        trimesh.smoothing.filter_taubin(mesh, iterations=smooth_iters)
    v = np.asarray(mesh.vertices, np.float64)
    # cells -> source pixels -> world, on the plane through the camera's target
    u = x0 + (v[:, 0] - pad + 0.5) * cell_px
    w = y0 + (v[:, 1] - pad + 0.5) * cell_px
    right, up, forward = camera.basis()
    distance = float(np.linalg.norm(np.subtract(camera.target, camera.position)))
    px = distance / camera.focal_px  # world units per pixel on that plane
    # each vertex on the ray through its pixel, at depth distance - z (z: towards the camera)
    rays = (forward[None] + np.outer((u - camera.width / 2) / camera.focal_px, right)
            - np.outer((w - camera.height / 2) / camera.focal_px, up))
    depth = distance - v[:, 2] * cell_px * px
    world = np.asarray(camera.position, np.float64) + rays * depth[:, None]
    faces = np.asarray(mesh.faces, np.int64)
    if trimesh.Trimesh(world, faces, process=False).volume < 0:
        faces = faces[:, ::-1]  # the image's y axis points down: the cell-to-world map mirrors
    colors = _project_colors(world, rgb, camera)
    out = Mesh(world.astype(np.float32), faces.astype(np.int32), colors, name="inflated")
    if out.vertices.shape[0] < 4:
        raise MeshError("silhouette inflation produced a degenerate mesh")
    return out


def _project_colors(points: np.ndarray, rgb: np.ndarray, camera: Camera) -> np.ndarray:
    import torch

    uv, _ = camera.project(torch.as_tensor(points, dtype=torch.float64))
    uv = uv.numpy()
    h, w = rgb.shape[:2]
    x = np.clip(uv[:, 0] * w / camera.width - 0.5, 0, w - 1)
    y = np.clip(uv[:, 1] * h / camera.height - 0.5, 0, h - 1)
    xi, yi = np.floor(x).astype(int), np.floor(y).astype(int)
    xj, yj = np.minimum(xi + 1, w - 1), np.minimum(yi + 1, h - 1)
    fx, fy = (x - xi)[:, None], (y - yi)[:, None]
    c = (rgb[yi, xi] * (1 - fx) * (1 - fy) + rgb[yi, xj] * fx * (1 - fy) + rgb[yj, xi] * (1 - fx) * fy
         + rgb[yj, xj] * fx * fy)
    return np.clip(c, 0, 1).astype(np.float32)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def generate_mesh(generator: str, rgb: np.ndarray, mask: np.ndarray, timeout: float = 3600.0) -> Mesh:
    """Run an external image-to-3D generator on frame 0 (see the module docstring)."""
    from PIL import Image

    with tempfile.TemporaryDirectory(prefix="mesh4d-gen-") as tmp:
        image = Path(tmp) / "frame0.png"
        rgba = np.concatenate([np.clip(rgb, 0, 1), np.clip(mask, 0, 1)[..., None]], axis=-1)
        Image.fromarray((rgba * 255 + 0.5).astype(np.uint8), "RGBA").save(image)
        if generator.startswith("python:"):
            try:
                module, function = generator[len("python:"):].rsplit(":", 1)
                fn = getattr(importlib.import_module(module), function)
            except (ValueError, ImportError, AttributeError) as exc:
                raise InputError(f"cannot import the generator {generator!r}: {exc}") from None
            except Exception as exc:  # the module's own code failed while it was imported
                raise InputError(f"the generator {generator!r} failed to import: {type(exc).__name__}: {_one_line(exc)}") from None
            if not callable(fn):
                raise InputError(f"the generator {generator!r} is not a function")
            output = Path(tmp) / "mesh.glb"
            try:
                result = fn(str(image), str(output))
            except (Exception, SystemExit) as exc:  # someone else's code: its failure is one line (a sys.exit too)
                raise InputError(f"the generator {generator!r} failed: {type(exc).__name__}: {_one_line(exc)}") from None
            output = Path(result) if isinstance(result, (str, Path)) else output
        else:
            if "{image}" not in generator or "{output}" not in generator:
                raise InputError("a generator command needs the placeholders {image} and {output}")
            suffix = ".glb"
            for ext in (".obj", ".ply", ".gltf"):
                if f"{{output}}{ext}" in generator:
                    suffix = ""
            output = Path(tmp) / f"mesh{suffix}"
            try:
                words = shlex.split(generator)
            except ValueError as exc:  # an unclosed quote
                raise InputError(f"cannot read the generator command {generator!r}: {exc}") from None
            args = [a.replace("{image}", str(image)).replace("{output}", str(output)) for a in words]
            try:
                done = subprocess.run(args, capture_output=True, text=True, timeout=timeout)
            except FileNotFoundError:
                raise InputError(f"generator program not found: {args[0]}") from None
            except subprocess.TimeoutExpired:
                raise InputError(f"the generator did not finish within {timeout:.0f} s") from None
            if done.returncode != 0:
                last = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
                raise InputError(f"the generator failed with exit code {done.returncode}: {last}")
            if not output.exists():
                found = sorted(Path(tmp).glob("mesh*"))
                output = found[0] if found else output
        if not output.is_file():
            raise InputError(f"the generator wrote no mesh (expected {output.name})")
        return load_mesh(output)
