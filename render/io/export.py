"""Writing animated meshes: npz sequences and glTF 2.0 morph-target animations.

trimesh cannot write morph targets, so the glTF is assembled with pygltflib: one mesh whose morph
targets hold offsets from frame 0 and one animation channel on its weights. Up to ``max_targets`` frames
get a target each (one-hot weights, LINEAR interpolation, exact at every frame time); longer clips are
compressed into that many PCA targets whose per-frame coefficients are the weights (linear interpolation
of coefficients equals linear interpolation of the reconstructed shapes).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import MeshError
from .atomic import atomic_path
from .mesh import MeshSequence

DEFAULT_MAX_TARGETS = 256
"""Most morph targets written per clip; Blender and three.js play this many comfortably."""


def save_npz(path: str | Path, sequence: MeshSequence, overwrite: bool = True) -> None:
    """``vertices`` float32 [T, V, 3], ``faces`` int32 [F, 3], ``fps`` float, ``colors`` float32 [V, 3]."""
    with atomic_path(path, overwrite=overwrite) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, vertices=sequence.vertices.astype(np.float32),
                                faces=sequence.faces.astype(np.int32), fps=np.float64(sequence.fps),
                                colors=sequence.colors.astype(np.float32))


def load_npz(path: str | Path) -> MeshSequence:
    """Read a sequence written by :func:`save_npz` (or any npz with ``vertices``, ``faces``, ``fps``)."""
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"sequence file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = {"vertices", "faces"} - set(data.files)
            if missing:
                raise MeshError(f"{path} lacks {', '.join(sorted(missing))}")
            vertices, faces = data["vertices"], data["faces"]
            fps = float(data["fps"]) if "fps" in data.files else 30.0
            colors = data["colors"] if "colors" in data.files else None
    except MeshError:
        raise
    except Exception as exc:
        raise MeshError(f"cannot read sequence {path}: {type(exc).__name__}: {exc}") from None
    return MeshSequence(vertices, faces, fps, colors, name=path.stem)


@dataclass
class MorphTargets:
    """Shape: base [V, 3], targets [K, V, 3], weights [T, K]; frame t = base + weights[t] @ targets."""

    base: np.ndarray
    targets: np.ndarray
    weights: np.ndarray

    def reconstruct(self) -> np.ndarray:
        return self.base[None] + np.einsum("tk,kvc->tvc", self.weights, self.targets)


def morph_targets(vertices: np.ndarray, max_targets: int = DEFAULT_MAX_TARGETS) -> MorphTargets:
    """Targets for a [T, V, 3] sequence: one per frame after the first, or PCA beyond ``max_targets``."""
    t, v, _ = vertices.shape
    base = vertices[0].astype(np.float64)
    offsets = vertices.astype(np.float64) - base[None]
    if t - 1 <= max_targets:
        k = max(t - 1, 1)
        targets = offsets[1:] if t > 1 else np.zeros((1, v, 3))
        weights = np.zeros((t, k))
        weights[np.arange(1, t), np.arange(t - 1)] = 1.0
        return MorphTargets(base, targets, weights)
    flat = offsets.reshape(t, -1)
    _, _, vt = np.linalg.svd(flat, full_matrices=False)
    components = vt[:max_targets]                       # [K, 3V], orthonormal rows
    weights = flat @ components.T                       # frame 0 offsets are zero -> weights zero
    return MorphTargets(base, components.reshape(-1, v, 3), weights)


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def write_morph_glb(path: str | Path, sequence: MeshSequence, max_targets: int = DEFAULT_MAX_TARGETS,
                    overwrite: bool = True) -> MorphTargets:
    """Write ``sequence`` as a binary glTF with a morph-target animation at its frame rate."""
    import pygltflib as gl

    morph = morph_targets(sequence.vertices, max_targets)
    t = sequence.num_frames
    k = morph.targets.shape[0]
    blob = bytearray()
    views, accessors = [], []

    def add(array: np.ndarray, component: int, kind: str, target: int | None = None, minmax: bool = False) -> int:
        while len(blob) % 4:
            blob.append(0)
        data = np.ascontiguousarray(array).tobytes()
        views.append(gl.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data), target=target))
        blob.extend(data)
        flat = array.reshape(len(array), -1)
        acc = gl.Accessor(bufferView=len(views) - 1, componentType=component, count=len(array), type=kind)
        if minmax:
            acc.min = [float(x) for x in flat.min(axis=0)]
            acc.max = [float(x) for x in flat.max(axis=0)]
        accessors.append(acc)
        return len(accessors) - 1

    position = add(morph.base.astype(np.float32), gl.FLOAT, gl.VEC3, gl.ARRAY_BUFFER, minmax=True)
    color = add(_srgb_to_linear(sequence.colors).astype(np.float32), gl.FLOAT, gl.VEC3, gl.ARRAY_BUFFER)
    indices = add(sequence.faces.astype(np.uint32).reshape(-1), gl.UNSIGNED_INT, gl.SCALAR,
                  gl.ELEMENT_ARRAY_BUFFER, minmax=True)
    accessors[indices].min = [int(accessors[indices].min[0])]
    accessors[indices].max = [int(accessors[indices].max[0])]
    targets = [{"POSITION": add(morph.targets[i].astype(np.float32), gl.FLOAT, gl.VEC3, gl.ARRAY_BUFFER,
                                minmax=True)} for i in range(k)]
    times = add((np.arange(t, dtype=np.float64) / sequence.fps).astype(np.float32), gl.FLOAT, gl.SCALAR,
                minmax=True)
    weights = add(morph.weights.astype(np.float32).reshape(-1), gl.FLOAT, gl.SCALAR)

    primitive = gl.Primitive(attributes=gl.Attributes(POSITION=position, COLOR_0=color), indices=indices,
                             material=0, mode=gl.TRIANGLES, targets=targets)
    gltf = gl.GLTF2(
        asset=gl.Asset(version="2.0", generator="mesh4d"),
        scene=0,
        scenes=[gl.Scene(nodes=[0])],
        nodes=[gl.Node(mesh=0, name=sequence.name or "mesh")],
        meshes=[gl.Mesh(primitives=[primitive], weights=[0.0] * k, name=sequence.name or "mesh",
                        extras={"targetNames": [f"frame_{i + 1}" if t - 1 <= max_targets else f"pca_{i}"
                                                for i in range(k)]})],
        materials=[gl.Material(pbrMetallicRoughness=gl.PbrMetallicRoughness(baseColorFactor=[1, 1, 1, 1],
                                                                            metallicFactor=0.0, roughnessFactor=0.8),
                               doubleSided=True, name="vertex_colors")],
        animations=[gl.Animation(name=sequence.name or "animation",
                                 samplers=[gl.AnimationSampler(input=times, output=weights, interpolation="LINEAR")],
                                 channels=[gl.AnimationChannel(sampler=0, target=gl.AnimationChannelTarget(
                                     node=0, path="weights"))])],
        accessors=accessors,
        bufferViews=views,
        buffers=[gl.Buffer(byteLength=len(blob))],
    )
    gltf.set_binary_blob(bytes(blob))
    with atomic_path(path, overwrite=overwrite) as tmp:
        gltf.save_binary(str(tmp))
    return morph
