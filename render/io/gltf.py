"""glTF 2.0 reading: geometry (incl. KHR_draco_mesh_compression), colours, and animation evaluation.

Implements the parts of the glTF 2.0 specification needed to turn an animated asset into per-frame vertex
positions: accessors (strided, normalised, sparse), the node hierarchy, animation samplers (LINEAR with
quaternion slerp, STEP, CUBICSPLINE Hermite splines, spec section 3.11 and appendix C), morph targets and
linear-blend skinning (``sum_j w_j * world(joint_j) @ inverseBind_j``; the skinned node's own transform is
ignored, as the specification requires).
"""

from __future__ import annotations

import base64
import io
import json
import math
import struct
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import AnimationError, MeshError
from .mesh import Mesh, MeshSequence, linear_to_srgb

_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_NORM = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}

MAX_FRAMES = 100_000
"""Animation evaluations beyond this many frames are refused."""


@dataclass
class _Primitive:
    node: int
    positions: np.ndarray            # [V, 3] float64, in the mesh's own space
    faces: np.ndarray                # [F, 3] int64, local indices
    colors: np.ndarray               # [V, 3] display-referred
    targets: list[np.ndarray]        # morph-target POSITION offsets, each [V, 3]
    default_weights: np.ndarray      # [K]
    joints: np.ndarray | None        # [V, 4n] int
    weights: np.ndarray | None       # [V, 4n] float


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """glTF quaternions are (x, y, z, w). Shape: [..., 4] -> [..., 3, 3]."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - z * w)
    m[..., 0, 2] = 2 * (x * z + y * w)
    m[..., 1, 0] = 2 * (x * y + z * w)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - x * w)
    m[..., 2, 0] = 2 * (x * z - y * w)
    m[..., 2, 1] = 2 * (y * z + x * w)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def trs_matrix(t, r, s) -> np.ndarray:
    """4x4 matrix of translation ``t``, quaternion ``r`` (x, y, z, w) and scale ``s``: T * R * S."""
    m = np.eye(4)
    m[:3, :3] = _quat_to_matrix(np.asarray(r, np.float64)) * np.asarray(s, np.float64)[None, :]
    m[:3, 3] = t
    return m


def _slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    dot = float(np.dot(q0, q1))
    if dot < 0:  # shortest path
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + s * (q1 - q0)
    else:
        theta = math.acos(min(dot, 1.0))
        q = (math.sin((1 - s) * theta) * q0 + math.sin(s * theta) * q1) / math.sin(theta)
    return q / np.linalg.norm(q)


def sample_channel(times: np.ndarray, values: np.ndarray, interpolation: str, t: float, rotation: bool) -> np.ndarray:
    """Evaluate one glTF animation sampler at time ``t``.

    Shape: times [K]; values [K, C] (LINEAR/STEP) or [K, 3, C] (CUBICSPLINE: in-tangent, value,
    out-tangent) -> [C].
    """
    cubic = interpolation == "CUBICSPLINE"
    key = values[:, 1] if cubic else values
    if t <= times[0] or len(times) == 1:
        out = key[0]
    elif t >= times[-1]:
        out = key[-1]
    else:
        k = int(np.searchsorted(times, t, side="right") - 1)
        t0, t1 = times[k], times[k + 1]
        dt = t1 - t0
        s = (t - t0) / dt if dt > 0 else 0.0
        if interpolation == "STEP":
            out = key[k]
        elif cubic:
            p0, m0 = values[k, 1], values[k, 2] * dt
            p1, m1 = values[k + 1, 1], values[k + 1, 0] * dt
            s2, s3 = s * s, s * s * s
            out = (2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * m0 + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * m1
        elif rotation:
            out = _slerp(key[k], key[k + 1], s)
        else:
            out = (1 - s) * key[k] + s * key[k + 1]
    if rotation:
        out = out / np.linalg.norm(out)
    return np.asarray(out, np.float64)


class GltfAsset:
    """A parsed .glb/.gltf file: its primitives in scene order, ready to pose at any animation time."""

    def __init__(self, path: str | Path):
        import pygltflib

        self.path = Path(path)
        if not self.path.is_file():
            raise MeshError(f"mesh file not found: {self.path}")
        self._check_header()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # pygltflib warns on odd chunks; we report errors ourselves
                gltf = pygltflib.GLTF2().load(str(self.path))
        except Exception as exc:
            raise MeshError(f"cannot read glTF {self.path}: {type(exc).__name__}: {exc}") from None
        if gltf is None or not isinstance(gltf.asset, pygltflib.Asset):
            raise MeshError(f"cannot read glTF {self.path}: not a glTF 2.0 file")
        self.gltf = gltf
        self._buffers: dict[int, bytes] = {}
        try:
            self._parse()
        except (MeshError, AnimationError):
            raise
        except Exception as exc:  # truncated buffers, bad indices, ... in a file we did not write
            raise MeshError(f"cannot read glTF {self.path}: {type(exc).__name__}: {exc}") from None

    def _check_header(self) -> None:
        """Refuse files that are not glTF before pygltflib half-parses them."""
        size = self.path.stat().st_size
        with open(self.path, "rb") as fh:
            head = fh.read(20)
        if self.path.suffix.lower() == ".glb" or head[:4] == b"glTF":
            if len(head) < 20 or head[:4] != b"glTF":
                raise MeshError(f"cannot read glTF {self.path}: not a binary glTF file (bad magic)")
            version, length = struct.unpack("<II", head[4:12])
            chunk_length, chunk_type = struct.unpack("<II", head[12:20])
            if version != 2:
                raise MeshError(f"cannot read glTF {self.path}: glTF version {version}, expected 2")
            if length > size:
                raise MeshError(f"cannot read glTF {self.path}: truncated ({size} of {length} bytes)")
            if chunk_type != 0x4E4F534A or 20 + chunk_length > size:
                raise MeshError(f"cannot read glTF {self.path}: corrupt JSON chunk")
        else:
            try:
                json.loads(self.path.read_text(encoding="utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise MeshError(f"cannot read glTF {self.path}: invalid JSON ({exc})") from None

    # --- raw data --------------------------------------------------------------------------------
    def _buffer(self, index: int) -> bytes:
        if index not in self._buffers:
            buffer = self.gltf.buffers[index]
            uri = buffer.uri
            if uri is None:
                data = self.gltf.binary_blob()
                if data is None:
                    raise MeshError(f"cannot read glTF {self.path}: buffer {index} has no data")
            elif uri.startswith("data:"):
                data = base64.b64decode(uri.split(",", 1)[1])
            else:
                file = self.path.parent / uri
                if not file.is_file():
                    raise MeshError(f"cannot read glTF {self.path}: missing buffer file {uri}")
                data = file.read_bytes()
            if len(data) < buffer.byteLength:
                raise MeshError(f"cannot read glTF {self.path}: buffer {index} is truncated "
                                f"({len(data)} of {buffer.byteLength} bytes)")
            self._buffers[index] = bytes(data)
        return self._buffers[index]

    def _view_bytes(self, view_index: int) -> tuple[bytes, int | None]:
        view = self.gltf.bufferViews[view_index]
        data = self._buffer(view.buffer)
        start = view.byteOffset or 0
        if start + view.byteLength > len(data):
            raise MeshError(f"cannot read glTF {self.path}: bufferView {view_index} runs past its buffer")
        return data[start:start + view.byteLength], view.byteStride

    def accessor(self, index: int) -> np.ndarray:
        """Accessor data as float64 (normalised integers mapped to [0, 1] / [-1, 1]) or int64. Shape [N, C]."""
        acc = self.gltf.accessors[index]
        dtype = np.dtype(_COMPONENT[acc.componentType]).newbyteorder("<")
        width = _WIDTH[acc.type]
        if acc.bufferView is not None:
            data, stride = self._view_bytes(acc.bufferView)
            item = dtype.itemsize * width
            stride = stride or item
            offset = acc.byteOffset or 0
            need = offset + stride * (acc.count - 1) + item if acc.count else 0
            if need > len(data):
                raise MeshError(f"cannot read glTF {self.path}: accessor {index} runs past its bufferView")
            raw = np.frombuffer(data, dtype=np.uint8, count=need - offset, offset=offset) if acc.count else np.zeros(0, np.uint8)
            if stride == item:
                out = raw.view(dtype).reshape(acc.count, width).copy()
            else:
                rows = np.lib.stride_tricks.as_strided(raw, shape=(acc.count, item), strides=(stride, 1))
                out = np.ascontiguousarray(rows).view(dtype).reshape(acc.count, width)
        else:
            out = np.zeros((acc.count, width), dtype)
        if acc.sparse is not None and acc.sparse.count:
            sp = acc.sparse
            idx_dtype = np.dtype(_COMPONENT[sp.indices.componentType]).newbyteorder("<")
            idx_bytes, _ = self._view_bytes(sp.indices.bufferView)
            ids = np.frombuffer(idx_bytes, idx_dtype, count=sp.count, offset=sp.indices.byteOffset or 0)
            val_bytes, _ = self._view_bytes(sp.values.bufferView)
            vals = np.frombuffer(val_bytes, dtype, count=sp.count * width, offset=sp.values.byteOffset or 0)
            out = out.copy()
            out[ids.astype(np.int64)] = vals.reshape(sp.count, width)
        if acc.componentType == 5126:
            return out.astype(np.float64)
        if acc.normalized:
            return np.maximum(out.astype(np.float64) / _NORM[acc.componentType], -1.0)
        return out.astype(np.int64)

    def _image(self, image_index: int) -> np.ndarray:
        from PIL import Image

        image = self.gltf.images[image_index]
        if image.bufferView is not None:
            data, _ = self._view_bytes(image.bufferView)
        elif image.uri and image.uri.startswith("data:"):
            data = base64.b64decode(image.uri.split(",", 1)[1])
        elif image.uri:
            data = (self.path.parent / image.uri).read_bytes()
        else:
            raise MeshError(f"image {image_index} has no data")
        with Image.open(io.BytesIO(data)) as im:
            return np.asarray(im.convert("RGB"), np.float32) / 255.0

    # --- structure -------------------------------------------------------------------------------
    def _scene_nodes(self) -> list[int]:
        """Nodes in depth-first scene order, each once."""
        g = self.gltf
        if g.scenes:
            roots = g.scenes[g.scene or 0].nodes or []
        else:
            children = {c for n in g.nodes for c in (n.children or [])}
            roots = [i for i in range(len(g.nodes)) if i not in children]
        order, stack, seen = [], list(reversed(roots)), set()
        while stack:
            i = stack.pop()
            if i in seen:
                raise MeshError(f"cannot read glTF {self.path}: node hierarchy has a cycle")
            seen.add(i)
            order.append(i)
            stack.extend(reversed(self.gltf.nodes[i].children or []))
        return order

    def _parse(self) -> None:
        g = self.gltf
        self.parents = {c: i for i, n in enumerate(g.nodes) for c in (n.children or [])}
        self.node_order = self._scene_nodes()
        self.primitives: list[_Primitive] = []
        for node_index in self.node_order:
            node = g.nodes[node_index]
            if node.mesh is None:
                continue
            mesh = g.meshes[node.mesh]
            for prim in mesh.primitives:
                parsed = self._parse_primitive(node_index, mesh, prim)
                if parsed is not None:
                    self.primitives.append(parsed)
        if not self.primitives:
            raise MeshError(f"glTF {self.path} contains no triangle meshes")

    def _parse_primitive(self, node_index: int, mesh, prim) -> _Primitive | None:
        mode = 4 if prim.mode is None else prim.mode
        if mode not in (4, 5, 6):
            return None  # points and lines carry no surface
        attrs = prim.attributes
        draco = (prim.extensions or {}).get("KHR_draco_mesh_compression")
        decoded = None
        if draco is not None:
            import DracoPy

            data, _ = self._view_bytes(draco["bufferView"])
            try:
                decoded = DracoPy.decode(data)
            except Exception as exc:
                raise MeshError(f"cannot decode Draco geometry in {self.path}: {exc}") from None

        def attribute(name: str):
            if decoded is not None and name in draco["attributes"]:
                att = decoded.get_attribute_by_unique_id(draco["attributes"][name])
                if att is None:
                    raise MeshError(f"Draco attribute {name} missing in {self.path}")
                arr = np.asarray(att["data"])
                acc = self.gltf.accessors[getattr(attrs, name)]
                if acc.normalized and arr.dtype.kind in "iu":
                    return np.maximum(arr.astype(np.float64) / _NORM[acc.componentType], -1.0)
                return arr.astype(np.float64) if arr.dtype.kind == "f" else arr.astype(np.int64)
            index = getattr(attrs, name, None)
            return None if index is None else self.accessor(index)

        positions = attribute("POSITION")
        if positions is None:
            return None
        n = len(positions)
        if decoded is not None:
            indices = np.asarray(decoded.faces, np.int64).reshape(-1)
        elif prim.indices is not None:
            indices = self.accessor(prim.indices).reshape(-1)
        else:
            indices = np.arange(n)
        if mode == 4:
            faces = indices[: len(indices) // 3 * 3].reshape(-1, 3)
        elif mode == 5:  # strip: alternate winding
            faces = np.array([(indices[i], indices[i + 1], indices[i + 2]) if i % 2 == 0
                              else (indices[i + 1], indices[i], indices[i + 2]) for i in range(len(indices) - 2)],
                             np.int64).reshape(-1, 3)
        else:  # fan
            faces = np.array([(indices[0], indices[i], indices[i + 1]) for i in range(1, len(indices) - 1)],
                             np.int64).reshape(-1, 3)
        if len(faces) and (faces.min() < 0 or faces.max() >= n):
            raise MeshError(f"glTF {self.path}: face indices out of range in mesh {mesh.name or node_index}")

        colors = self._primitive_colors(prim, attribute, n)
        targets = []
        for target in prim.targets or []:
            if "POSITION" in target and target["POSITION"] is not None:
                offset = self.accessor(target["POSITION"])
                if offset.shape != positions.shape:
                    raise MeshError(f"glTF {self.path}: a morph target does not match its base positions")
                targets.append(offset)
            else:
                targets.append(np.zeros_like(positions))
        default_weights = np.zeros(len(targets))
        for source in (mesh.weights, getattr(self.gltf.nodes[node_index], "weights", None)):
            if source:
                default_weights = np.asarray(source, np.float64)[: len(targets)]
        joints = weights = None
        if self.gltf.nodes[node_index].skin is not None:
            sets = [(f"JOINTS_{k}", f"WEIGHTS_{k}") for k in range(4)]
            js, ws = [], []
            for jname, wname in sets:
                j = getattr(attrs, jname, None)
                w = getattr(attrs, wname, None)
                if j is not None and w is not None:
                    js.append(self.accessor(j))
                    ws.append(self.accessor(w))
            if js:
                joints, weights = np.concatenate(js, 1).astype(np.int64), np.concatenate(ws, 1)
        return _Primitive(node_index, positions, faces, colors, targets, default_weights, joints, weights)

    def _primitive_colors(self, prim, attribute, n: int) -> np.ndarray:
        color = np.ones((n, 3))
        vertex_color = attribute("COLOR_0")
        if vertex_color is not None:
            color = linear_to_srgb(vertex_color[:, :3]).astype(np.float64)
        if prim.material is None:
            return color * 0.7 if vertex_color is None else color
        material = self.gltf.materials[prim.material]
        pbr = material.pbrMetallicRoughness
        factor = np.asarray((pbr.baseColorFactor if pbr and pbr.baseColorFactor else [1, 1, 1, 1])[:3])
        color = color * linear_to_srgb(factor)
        info = pbr.baseColorTexture if pbr else None
        if info is not None:
            uv = attribute(f"TEXCOORD_{info.texCoord or 0}")
            texture = self.gltf.textures[info.index]
            if uv is not None and texture.source is not None:
                color = color * sample_texture(self._image(texture.source), uv)
        return color

    # --- posing ----------------------------------------------------------------------------------
    def _local_trs(self, node_index: int):
        node = self.gltf.nodes[node_index]
        if node.matrix is not None:
            return None
        return (np.asarray(node.translation or [0, 0, 0], np.float64),
                np.asarray(node.rotation or [0, 0, 0, 1], np.float64),
                np.asarray(node.scale or [1, 1, 1], np.float64))

    def world_matrices(self, overrides: dict | None = None) -> np.ndarray:
        """World matrix of every node. ``overrides[(node, path)]`` replaces translation/rotation/scale."""
        overrides = overrides or {}
        g = self.gltf
        local = np.empty((len(g.nodes), 4, 4))
        for i, node in enumerate(g.nodes):
            trs = self._local_trs(i)
            if trs is None:
                local[i] = np.asarray(node.matrix, np.float64).reshape(4, 4).T  # column-major in glTF
            else:
                t, r, s = trs
                t = overrides.get((i, "translation"), t)
                r = overrides.get((i, "rotation"), r)
                s = overrides.get((i, "scale"), s)
                local[i] = trs_matrix(t, r, s)
        world = np.empty_like(local)
        done = np.zeros(len(g.nodes), bool)

        def resolve(i):
            chain = []
            while not done[i]:
                chain.append(i)
                if i not in self.parents:
                    break
                i = self.parents[i]
            for j in reversed(chain):
                p = self.parents.get(j)
                world[j] = local[j] if p is None else world[p] @ local[j]
                done[j] = True

        for i in range(len(g.nodes)):
            resolve(i)
        return world

    def pose(self, overrides: dict | None = None, morph_weights: dict | None = None) -> np.ndarray:
        """All primitives' vertices, concatenated, for the given node/morph overrides. Shape [V, 3]."""
        world = self.world_matrices(overrides)
        parts = []
        for prim in self.primitives:
            w = (morph_weights or {}).get(prim.node, prim.default_weights)
            v = prim.positions.copy()
            for k, target in enumerate(prim.targets):
                if k < len(w) and w[k] != 0:
                    v += w[k] * target
            node = self.gltf.nodes[prim.node]
            if node.skin is not None and prim.joints is not None:
                skin = self.gltf.skins[node.skin]
                joint_nodes = np.asarray(skin.joints, np.int64)
                if skin.inverseBindMatrices is not None:
                    ibm = self.accessor(skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
                else:
                    ibm = np.tile(np.eye(4), (len(joint_nodes), 1, 1))
                joint_mats = world[joint_nodes] @ ibm  # [J, 4, 4]
                if prim.joints.max() >= len(joint_nodes):
                    raise AnimationError(f"glTF {self.path}: JOINTS_0 refers to a joint the skin lacks")
                total = prim.weights.sum(axis=1, keepdims=True)
                weights = prim.weights / np.where(total > 0, total, 1.0)
                blended = np.einsum("vk,vkij->vij", weights, joint_mats[prim.joints])
                vh = np.concatenate([v, np.ones((len(v), 1))], 1)
                v = np.einsum("vij,vj->vi", blended, vh)[:, :3]
            else:
                m = world[prim.node]
                v = v @ m[:3, :3].T + m[:3, 3]
            parts.append(v)
        return np.concatenate(parts, 0)

    def faces(self) -> np.ndarray:
        offset, out = 0, []
        for prim in self.primitives:
            out.append(prim.faces + offset)
            offset += len(prim.positions)
        return np.concatenate(out, 0)

    def colors(self) -> np.ndarray:
        return np.concatenate([p.colors for p in self.primitives], 0)

    def rest_mesh(self) -> Mesh:
        return Mesh(self.pose(), self.faces(), self.colors(), name=self.path.stem)

    # --- animation -------------------------------------------------------------------------------
    def clip_names(self) -> list[str]:
        return [a.name or f"animation_{i}" for i, a in enumerate(self.gltf.animations or [])]

    def _clip_index(self, clip) -> int:
        names = self.clip_names()
        if not names:
            raise AnimationError(f"glTF {self.path} has no animations")
        if clip is None:
            return 0
        if isinstance(clip, int) or (isinstance(clip, str) and clip.isdigit() and clip not in names):
            index = int(clip)
            if not 0 <= index < len(names):
                raise AnimationError(f"glTF {self.path} has {len(names)} clips; index {index} is out of range")
            return index
        if clip not in names:
            raise AnimationError(f"glTF {self.path} has no clip {clip!r}; clips: {', '.join(names)}")
        return names.index(clip)

    def _channels(self, clip_index: int):
        anim = self.gltf.animations[clip_index]
        channels = []
        for ch in anim.channels:
            if ch.target.node is None:
                continue
            sampler = anim.samplers[ch.sampler]
            times = self.accessor(sampler.input).reshape(-1)
            values = self.accessor(sampler.output)
            interpolation = sampler.interpolation or "LINEAR"
            if interpolation not in ("LINEAR", "STEP", "CUBICSPLINE"):
                raise AnimationError(f"glTF {self.path}: unknown interpolation {interpolation}")
            if len(times) == 0 or not np.isfinite(times).all() or np.any(np.diff(times) < 0):
                raise AnimationError(f"glTF {self.path}: animation times must be finite and increasing")
            path = ch.target.path
            per_key = len(values) // len(times)
            if interpolation == "CUBICSPLINE":
                per_key //= 3
                values = values.reshape(len(times), 3, per_key, -1)
                values = values.reshape(len(times), 3, -1) if path == "weights" else values[:, :, 0]
            else:
                values = values.reshape(len(times), -1)
            channels.append((ch.target.node, path, times, values, interpolation))
        if not channels:
            raise AnimationError(f"glTF {self.path}: clip {self.clip_names()[clip_index]} animates no node")
        return channels

    def clip_duration(self, clip=None) -> tuple[float, float]:
        """(start, end) time of a clip in seconds."""
        channels = self._channels(self._clip_index(clip))
        return min(c[2][0] for c in channels), max(c[2][-1] for c in channels)

    def pose_at(self, channels, t: float) -> np.ndarray:
        overrides, morph = {}, {}
        for node, path, times, values, interpolation in channels:
            value = sample_channel(times, values, interpolation, t, rotation=(path == "rotation"))
            if path == "weights":
                morph[node] = value
            else:
                overrides[(node, path)] = value
        return self.pose(overrides, morph)

    def animate(self, clip=None, fps: float = 30.0, max_frames: int = MAX_FRAMES) -> MeshSequence:
        """Per-frame vertex positions of a clip sampled at ``fps`` from its first to its last key."""
        if not (np.isfinite(fps) and fps > 0):
            raise AnimationError(f"fps must be positive, got {fps}")
        index = self._clip_index(clip)
        channels = self._channels(index)
        start = min(c[2][0] for c in channels)
        end = max(c[2][-1] for c in channels)
        # key times are float32: a clip of 300 frames may end a hair before its last frame time
        count = int(math.floor((end - start) * fps + 1e-3)) + 1
        if count > max_frames:
            raise AnimationError(f"clip would have {count} frames at {fps} fps, more than {max_frames}")
        times = start + np.arange(count) / fps
        frames = np.stack([self.pose_at(channels, t) for t in times])
        return MeshSequence(frames, self.faces(), fps, self.colors(), name=self.clip_names()[index], times=times)


def sample_texture(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup with REPEAT wrapping; glTF UV (0, 0) is the image's top-left corner.

    Shape: image [H, W, 3], uv [V, 2] -> [V, 3].
    """
    h, w = image.shape[:2]
    x = np.mod(uv[:, 0], 1.0) * w - 0.5
    y = np.mod(uv[:, 1], 1.0) * h - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, x1 = np.mod(x0, w), np.mod(x0 + 1, w)
    y0, y1 = np.mod(y0, h), np.mod(y0 + 1, h)
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float64)


def load_animation(path: str | Path, clip=None, fps: float = 30.0) -> MeshSequence:
    """Evaluate a glTF clip (by name or index; default the first) to per-frame vertex positions."""
    return GltfAsset(path).animate(clip, fps)


def list_clips(path: str | Path) -> list[str]:
    return GltfAsset(path).clip_names()
