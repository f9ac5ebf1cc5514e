"""Differentiable rendering of vertex-coloured animated meshes with Mitsuba 3, as torch operations.

What is rendered: noise-free albedo on black. The mesh is an ``area`` emitter whose radiance is the
per-vertex colour (``mesh_attribute``) over a black BSDF, so a pixel shows the colour of the surface it
sees, antialiased, with no lighting. The silhouette (coverage in [0, 1]) is the same scene with white
vertex colours.

How gradients flow: :class:`render.autograd.MeshRenderFunction` is a ``torch.autograd.Function``. Its forward renders every
(frame, camera) pair without AD (the ``direct`` integrator, RGBA film: colour and coverage in one pass).
Its backward replays each pair through ``direct_projective.render_backward``, which adds the boundary
(visibility) term that plain ``prb`` lacks, with the incoming image gradient, and reads the vertex
gradient back; with one replay thread, helper processes replay a share of the frames, with the same bits
(:mod:`render.replay`). This avoids two measured pitfalls of wrapping several renders in ``dr.wrap`` (gradients
silently zeroed or crossed between frames when renders share one backward, or when frames mutate one
scene; see MITSUBA_NOTES.md): here each frame's geometry is set right before its own backward replay.
:func:`render_wrapped` shows the plain ``dr.wrap`` bridge for one frame and is tested to agree.

Mitsuba parameter names (``vertex_positions``, ``vertex_color``, ``to_world``) live only in this module.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from . import backend, replay
from .camera import Camera
from .errors import CameraError, InputError
from .io.mesh import validate_mesh

_MESH = "mesh"
_POSITIONS = f"{_MESH}.vertex_positions"
_COLORS = f"{_MESH}.vertex_color"


@dataclass(frozen=True)
class RenderConfig:
    spp: int = 4
    """Samples per pixel of the forward (primal) image."""
    sppc: int = 1
    """Backward samples per pixel for the interior (continuous) derivative of the colour image."""
    sppp: int = 1
    """Backward samples per pixel for the boundary (projective) derivative; the dominant cost."""
    sppi: int = 0
    """Indirect-visibility samples; 0 loses nothing in these purely emissive scenes."""
    silhouette_sppc: int = 0
    """Interior samples of the silhouette backward; its interior derivative is zero (constant white)."""
    color_boundary: bool = True
    """The colour image's boundary (projective) derivative, ``sppp`` samples. Off: the colour backward takes
    only the interior derivative (``sppc``) and costs about a third as much; the silhouette's boundary
    derivative is untouched. What is lost is the colour gradient at edges: the outline (which the
    silhouette also sees) and the occlusion edges inside it (a leg in front of the body)."""
    variant: str | None = None
    """Mitsuba variant: llvm_ad_rgb, cuda_ad_rgb or auto (None: MESH4D_VARIANT, else auto)."""
    threads: int | None = None
    """Dr.Jit worker threads of the gradient replays on the CPU (None: one per core). With 1, a render's
    gradient is bitwise the same on every run: with several, the threads' scatter-adds into the vertex
    gradient sum in a varying order (``tests/benchmarks/render_determinism.py``)."""
    forward_threads: int | None = None
    """Dr.Jit worker threads of forward renders and geometry updates (BVH rebuilds) on the CPU (None: one
    per core). Their results do not depend on the count: a pixel's samples are summed by one thread, in
    one order, and the rebuilt BVH gives the same hits (measured bitwise, images and the gradients that
    follow; tested). A geometry update on one thread took 31 ms against 15 ms on two (5.3k vertices)."""
    seed: int = 0
    """Base seed; every render call advances it, so runs are reproducible and frames decorrelated."""
    replay_helpers: int | None = None
    """Helper processes that replay a share of a backward's frames beside this one, each on one thread, when the
    replays are on one thread (``threads`` 1) on the CPU: the same bits, on more cores (:mod:`render.replay`).
    None: one per core but one, at most 3; 0: none."""

    def __post_init__(self):
        for name in ("spp", "sppc", "sppp", "sppi", "silhouette_sppc", "threads", "forward_threads", "seed",
                     "replay_helpers"):
            value = getattr(self, name)
            if isinstance(value, np.integer):  # numpy's integers as Python's: Mitsuba's calls take only these
                object.__setattr__(self, name, int(value))
        for name in ("spp", "sppp"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"render {name} must be >= 1, got {getattr(self, name)}")
        for name in ("sppc", "sppi", "silhouette_sppc"):
            if int(getattr(self, name)) < 0:
                raise InputError(f"render {name} must be >= 0, got {getattr(self, name)}")
        for name in ("threads", "forward_threads"):
            if getattr(self, name) is not None and int(getattr(self, name)) < 1:
                raise InputError(f"render {name} must be >= 1 (or None: one per core), got {getattr(self, name)}")
        if self.replay_helpers is not None and not 0 <= int(self.replay_helpers) <= 256:
            raise InputError(f"render replay_helpers must lie in [0, 256] (or None: one per core but one), got "
                             f"{self.replay_helpers}")


@dataclass
class RenderOutput:
    """Shape: rgb [T, C, H, W, 3] and alpha [T, C, H, W], in [0, 1] on black."""

    rgb: torch.Tensor
    alpha: torch.Tensor


@dataclass
class _State:
    scene: object
    params: object
    size: tuple[int, int]
    positions: np.ndarray | None = None
    """The vertex positions currently in the scene (a geometry update rebuilds the BVH: skip repeats)."""
    grad_handle: object = None
    """The grad-enabled Dr.Jit array behind ``positions``, when there is one."""


class Renderer:
    """Renders one mesh topology with fixed vertex colours for any vertex positions and cameras.

    Args:
        faces: [F, 3] integer triangle indices.
        colors: [V, 3] vertex colours in [0, 1].
        config: sampling and backend settings.
    """

    def __init__(self, faces: np.ndarray, colors: np.ndarray, config: RenderConfig | None = None):
        self.config = config or RenderConfig()
        self.faces = np.ascontiguousarray(faces, np.int32)
        self.colors = np.ascontiguousarray(colors, np.float32)
        if self.colors.ndim != 2 or self.colors.shape[1] != 3:
            raise InputError(f"colors must have shape [V, 3], got {self.colors.shape}")
        self.num_vertices = len(self.colors)
        # Mitsuba does not validate indices (stale faces corrupted memory in a measured case): check first.
        validate_mesh(np.zeros((self.num_vertices, 3), np.float32), self.faces)
        self.mi = backend.mitsuba(self.config.variant, self.config.threads)
        self.dr = backend.drjit()
        self._state: _State | None = None
        self._calls = 0
        self.key = replay.new_key()  # what a replay helper knows this renderer's scene by
        mi = self.mi
        self._forward_integrator = mi.load_dict({"type": "direct"})
        self._rgb_integrator = mi.load_dict({"type": "direct_projective", "sppc": int(self.config.sppc),
                                             "sppp": int(self.config.sppp) if self.config.color_boundary else 0,
                                             "sppi": int(self.config.sppi)})
        self._silhouette_integrator = mi.load_dict({"type": "direct_projective",
                                                    "sppc": int(self.config.silhouette_sppc),
                                                    "sppp": int(self.config.sppp), "sppi": int(self.config.sppi)})
        self._white = mi.Float(np.ones(self.num_vertices * 3, np.float32))
        self._color_values = mi.Float(self.colors.ravel())

    # --- scene management ------------------------------------------------------------------------
    def _build(self, width: int, height: int) -> _State:
        mi = self.mi
        props = mi.Properties()
        props["bsdf"] = mi.load_dict({"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}})
        props["emitter"] = mi.load_dict({"type": "area", "radiance": {"type": "mesh_attribute",
                                                                      "name": "vertex_color"}})
        mesh = mi.Mesh(_MESH, self.num_vertices, len(self.faces), props=props,
                       has_vertex_normals=False, has_vertex_texcoords=False)
        mesh.add_attribute("vertex_color", 3, self.colors.ravel())
        mp = mi.traverse(mesh)
        mp["faces"] = mi.UInt32(self.faces.astype(np.uint32).ravel())
        mp["vertex_positions"] = mi.Float(np.zeros(self.num_vertices * 3, np.float32))
        mp.update()
        scene = mi.load_dict({
            "type": "scene",
            "sensor": {"type": "perspective", "fov": 40.0, "fov_axis": "x", "near_clip": 1e-3, "far_clip": 1e4,
                       "film": {"type": "hdrfilm", "width": width, "height": height, "pixel_format": "rgba",
                                "sample_border": True, "rfilter": {"type": "box"}}},
            _MESH: mesh,
        })
        return _State(scene, mi.traverse(scene), (width, height))

    def _ensure(self, cameras: Sequence[Camera]) -> _State:
        sizes = {(c.width, c.height) for c in cameras}
        if len(sizes) != 1:
            raise CameraError(f"cameras of one render call must share a resolution, got {sorted(sizes)}")
        size = sizes.pop()
        if self._state is None or self._state.size != size:
            self._state = None  # live scenes slow every render down: keep one
            self._state = self._build(*size)
        return self._state

    def _set_camera(self, state: _State, camera: Camera) -> None:
        mi = self.mi
        state.params["sensor.to_world"] = mi.ScalarTransform4f().look_at(
            origin=list(camera.position), target=list(camera.target), up=list(camera.up))
        state.params["sensor.x_fov"] = float(camera.fov_deg)
        state.params.update()

    def _set_positions(self, state: _State, positions, grad: bool = False):
        positions = np.ascontiguousarray(positions, np.float32)
        if (state.positions is not None and (state.grad_handle is not None or not grad)
                and np.array_equal(state.positions, positions)):
            return state.grad_handle
        value = self.mi.Float(positions.ravel())
        if grad:
            self.dr.enable_grad(value)
        state.params[_POSITIONS] = value
        backend.set_threads(self.config.forward_threads)  # the BVH rebuild: the same result on any count
        state.params.update()
        state.positions, state.grad_handle = positions.copy(), (value if grad else None)
        return value

    def _set_colors(self, state: _State, white: bool) -> None:
        state.params[_COLORS] = self._white if white else self._color_values
        state.params.update()

    def next_seed(self) -> int:
        """The seed the next render draws when given none (one per call, from the config's seed): a caller
        that renders the same pixels twice (other colours, the same samples) passes it to both."""
        self._calls += 1
        return (self.config.seed * 1_000_003 + self._calls * 7919) % (2**31)

    # --- forward / backward ----------------------------------------------------------------------
    def _check(self, vertices: np.ndarray) -> None:
        if vertices.ndim != 3 or vertices.shape[1:] != (self.num_vertices, 3):
            raise InputError(f"vertices must have shape [T, {self.num_vertices}, 3], got {tuple(vertices.shape)}")
        if not np.isfinite(vertices).all():
            raise InputError("vertices contain NaN or infinite values")

    def render_numpy(self, vertices: np.ndarray, cameras: Camera | Sequence[Camera],
                     spp: int | None = None, seed: int | None = None,
                     _keep_last_for_backward: bool = False,
                     colors: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Forward-only fast path (data generation). Shape: vertices [T, V, 3] or [V, 3] ->
        (rgb [T, C, H, W, 3], alpha [T, C, H, W]) float32 numpy arrays. A fixed ``seed`` gives the
        same sample pattern on every call (finite differences need that). ``colors`` [T, V, 3] (or [V, 3] for
        one frame): vertex colours per frame for this call (non-negative; e.g. encoded normals), in place of the
        renderer's."""
        vertices = np.asarray(vertices, np.float32)
        if vertices.ndim == 2:
            vertices = vertices[None]
        cameras = [cameras] if isinstance(cameras, Camera) else list(cameras)
        self._check(vertices)
        if colors is not None:
            colors = np.asarray(colors, np.float32)
            colors = colors[None] if colors.ndim == 2 else colors
            if colors.shape != vertices.shape:
                raise InputError(f"colors must have the vertices' shape {tuple(vertices.shape)}, got {colors.shape}")
            if not (np.isfinite(colors).all() and (colors >= 0).all()):
                raise InputError("colors must be finite and non-negative")
        backend.set_threads(self.config.forward_threads)
        state = self._ensure(cameras)
        w, h = state.size
        out = np.empty((len(vertices), len(cameras), h, w, 4), np.float32)
        seed = self.next_seed() if seed is None else int(seed)
        self._set_colors(state, white=False)
        for t, frame in enumerate(vertices):
            # The backward replays frames last to first; leaving the last frame in the scene with
            # gradients enabled saves it one geometry update.
            self._set_positions(state, frame, grad=_keep_last_for_backward and t == len(vertices) - 1)
            if colors is not None:
                state.params[_COLORS] = self.mi.Float(np.ascontiguousarray(colors[t]).ravel())
                state.params.update()
            with self.dr.suspend_grad():
                for c, camera in enumerate(cameras):
                    self._set_camera(state, camera)
                    image = self.mi.render(state.scene, integrator=self._forward_integrator,
                                           spp=int(spp or self.config.spp), seed=seed + t * 131 + c)
                    out[t, c] = np.asarray(image)
        # Zero-area triangles (marching-cubes slivers, collapsed faces during optimisation) give NaN
        # shading frames inside Mitsuba; such samples carry no coverage, so they count as background.
        out = np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)
        return np.clip(out[..., :3], 0.0, None), np.clip(out[..., 3], 0.0, 1.0)

    def render(self, vertices: torch.Tensor, cameras: Camera | Sequence[Camera]) -> RenderOutput:
        """Differentiable render. Shape: vertices [T, V, 3] (or [V, 3], as T = 1) -> rgb [T, C, H, W, 3],
        alpha [T, C, H, W].

        Gradients reach ``vertices`` from both outputs. All cameras must share a resolution.
        """
        if vertices.ndim == 2:
            vertices = vertices[None]
        cameras = [cameras] if isinstance(cameras, Camera) else list(cameras)
        from .autograd import MeshRenderFunction  # torch, loaded only here: a replay helper needs none

        rgb, alpha = MeshRenderFunction.apply(vertices, self, tuple(cameras))
        return RenderOutput(rgb, alpha)

    def _backward(self, vertices: np.ndarray, cameras: Sequence[Camera], grad_rgb: np.ndarray | None,
                  grad_alpha: np.ndarray | None) -> np.ndarray:
        seed = self.next_seed()
        jobs = []  # the frames with a gradient, last to first (the forward left the last one in the scene)
        for t in reversed(range(len(vertices))):
            g_rgb = grad_rgb[t] if grad_rgb is not None and np.any(grad_rgb[t]) else None
            g_alpha = grad_alpha[t] if grad_alpha is not None and np.any(grad_alpha[t]) else None
            if g_rgb is not None or g_alpha is not None:
                jobs.append((t, vertices[t], g_rgb, g_alpha))
        grad = np.zeros_like(vertices, dtype=np.float32)
        for t, g in replay.run(self, jobs, list(cameras), seed):
            grad[t] = g
        return grad

    def _replay(self, jobs: Sequence[tuple], cameras: Sequence[Camera], seed: int) -> list[tuple[int, np.ndarray]]:
        """The backward replays of ``jobs`` (frame index t, its vertices [V, 3], and its image gradients
        [C, H, W, 3] and [C, H, W], either None) through ``cameras``, with the call's ``seed``: each frame's
        vertex gradient [V, 3], in the jobs' order. A frame's gradient depends only on its job, the cameras and
        the seed (not on the other jobs), so any process may replay it (:mod:`render.replay`)."""
        state = self._ensure(cameras)
        w, h = state.size
        zeros = np.zeros((h, w, 4), np.float32)
        out = []
        for t, frame, grad_rgb, grad_alpha in jobs:
            passes = [(white, integ, g) for white, integ, g in ((False, self._rgb_integrator, grad_rgb),
                                                                 (True, self._silhouette_integrator, grad_alpha))
                      if g is not None]
            # one geometry update (BVH rebuild) per frame, shared by the colour and silhouette passes; the
            # update runs on the forward threads, the replays on the gradient's
            x = self._set_positions(state, frame, grad=True)
            backend.set_threads(self.config.threads)
            for white, integrator, g in passes:
                self._set_colors(state, white=white)
                for c, camera in enumerate(cameras):
                    if not np.any(g[c]):
                        continue
                    self._set_camera(state, camera)
                    g_in = zeros.copy()
                    if white:
                        g_in[..., 0] = g[c]  # white emitter: every colour channel equals coverage
                    else:
                        g_in[..., :3] = g[c]
                    integrator.render_backward(state.scene, state.params, self.mi.TensorXf(g_in),
                                               sensor=0, seed=seed + t * 131 + c, spp=0)
            out.append((t, np.nan_to_num(np.asarray(self.dr.grad(x)).reshape(-1, 3), nan=0.0, posinf=0.0,
                                         neginf=0.0)))
            self.dr.disable_grad(x)
            state.grad_handle = None
        self._set_colors(state, white=False)
        return out


def render_wrapped(renderer: Renderer, vertices: torch.Tensor, camera: Camera, silhouette: bool = False,
                   spp: int | None = None) -> torch.Tensor:
    """One frame, one camera, through ``dr.wrap`` and ``mi.render`` with AD (the reference bridge).

    Shape: vertices [V, 3] -> image [H, W, 3] (RGB, or white coverage when ``silhouette``). Use at most one
    such call per torch ``backward()`` (MITSUBA_NOTES.md); :meth:`Renderer.render` has no such limit.
    """
    dr, mi = renderer.dr, renderer.mi
    state = renderer._ensure([camera])
    renderer._set_camera(state, camera)
    renderer._set_colors(state, white=silhouette)
    integrator = renderer._silhouette_integrator if silhouette else renderer._rgb_integrator
    seed = renderer.next_seed()

    @dr.wrap(source="torch", target="drjit")
    def _render(flat):
        state.params[_POSITIONS] = flat.array if hasattr(flat, "array") else flat
        state.params.update()
        image = mi.render(state.scene, state.params, integrator=integrator, spp=int(spp or renderer.config.spp),
                          seed=seed)
        return image[..., :3]

    return _render(vertices.reshape(-1))


def __getattr__(name: str):
    if name == "MeshRenderFunction":  # where it was defined before it moved to render.autograd
        from .autograd import MeshRenderFunction

        return MeshRenderFunction
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
