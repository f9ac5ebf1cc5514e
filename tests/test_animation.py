"""glTF animation evaluator (render.io.gltf) checked against an independent, deliberately naive reference.

The reference below is written from the glTF 2.0 specification only (accessors, node TRS / matrix,
scene traversal, animation samplers, morph targets, skinning, KHR_draco_mesh_compression). It uses
pygltflib for the JSON, its own byte-level accessor reader, scipy's Rotation / Slerp for quaternions,
and an explicit per-joint loop for skinning. It shares no code with the evaluator under test.

Real assets come from ../shared/assets (Fox.glb: skinned, Parrot.glb: Draco + morph targets); the
tests that need them skip when that folder is absent. Everything else uses small glTF files built
here with pygltflib, with expected values computed by hand.
"""

from __future__ import annotations

import base64
import math
from pathlib import Path

import numpy as np
import pygltflib
import pytest
from scipy.spatial.transform import Rotation, Slerp

from render.errors import AnimationError, MeshError
from render.io.gltf import GltfAsset, load_animation, sample_channel

ASSETS = Path(__file__).resolve().parents[1].parent / "shared" / "assets"
FOX = ASSETS / "Fox.glb"
PARROT = ASSETS / "Parrot.glb"


# ---------------------------------------------------------------------------------------------------
# Reference implementation (glTF 2.0 spec, naive on purpose)
# ---------------------------------------------------------------------------------------------------

_COMPONENT_DTYPES = {
    5120: np.dtype("<i1"),  # BYTE
    5121: np.dtype("<u1"),  # UNSIGNED_BYTE
    5122: np.dtype("<i2"),  # SHORT
    5123: np.dtype("<u2"),  # UNSIGNED_SHORT
    5125: np.dtype("<u4"),  # UNSIGNED_INT
    5126: np.dtype("<f4"),  # FLOAT
}
_TYPE_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


def _normalize_int(values: np.ndarray, component_type: int) -> np.ndarray:
    """The spec's normalized-integer to float conversion (section 3.11, 'Animations' table)."""
    v = values.astype(np.float64)
    if component_type == 5120:
        return np.maximum(v / 127.0, -1.0)
    if component_type == 5121:
        return v / 255.0
    if component_type == 5122:
        return np.maximum(v / 32767.0, -1.0)
    if component_type == 5123:
        return v / 65535.0
    if component_type == 5125:
        return v / 4294967295.0
    return v


def _quat_matrix(q) -> np.ndarray:
    """3x3 rotation matrix of a glTF quaternion (x, y, z, w) -- scipy uses the same scalar-last order."""
    return Rotation.from_quat(np.asarray(q, np.float64)).as_matrix()


def _trs(t, r, s) -> np.ndarray:
    """M = T * R * S (glTF node local transform)."""
    T = np.eye(4)
    T[:3, 3] = t
    R = np.eye(4)
    R[:3, :3] = _quat_matrix(r)
    S = np.diag([s[0], s[1], s[2], 1.0])
    return T @ R @ S


def ref_sample(times, values, interpolation, t, rotation):
    """Sample one animation sampler at time t (clamped outside the key range).

    values: [K, C] for LINEAR / STEP; [K, 3, C] (in-tangent, value, out-tangent) for CUBICSPLINE.
    """
    times = np.asarray(times, np.float64)
    values = np.asarray(values, np.float64)
    cubic = interpolation == "CUBICSPLINE"

    def val(k):
        v = values[k, 1] if cubic else values[k]
        if rotation:
            v = v / np.linalg.norm(v)
        return v

    if t <= times[0]:
        return val(0)
    if t >= times[-1]:
        return val(len(times) - 1)
    k = int(np.searchsorted(times, t, side="right")) - 1  # times[k] <= t < times[k+1]
    t0, t1 = times[k], times[k + 1]
    td = t1 - t0
    s = (t - t0) / td
    if interpolation == "STEP":
        return val(k)
    if interpolation == "LINEAR":
        if rotation:
            slerp = Slerp([0.0, 1.0], Rotation.from_quat([val(k), val(k + 1)]))
            return slerp([s]).as_quat()[0]
        return (1.0 - s) * values[k] + s * values[k + 1]
    if interpolation == "CUBICSPLINE":
        p0, b0 = values[k, 1], values[k, 2]  # value and out-tangent of key k
        a1, p1 = values[k + 1, 0], values[k + 1, 1]  # in-tangent and value of key k+1
        s2, s3 = s * s, s * s * s
        p = ((2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * td * b0
             + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * td * a1)
        if rotation:
            p = p / np.linalg.norm(p)
        return p
    raise ValueError(interpolation)


def ref_frame_times(start: float, end: float, fps: float) -> np.ndarray:
    n = int(math.floor((end - start) * fps + 1e-3)) + 1  # tolerate float32 key times ending a hair early
    return start + np.arange(n, dtype=np.float64) / fps


class RefGltf:
    """A from-the-spec glTF evaluator: slow, simple, independent."""

    def __init__(self, path):
        self.path = Path(path)
        self.g = pygltflib.GLTF2().load(str(self.path))
        self._buffers: dict[int, bytes] = {}
        self._accessors: dict[int, np.ndarray] = {}
        self.parent: dict[int, int] = {}
        for i, node in enumerate(self.g.nodes):
            for c in node.children or []:
                self.parent[c] = i

    # --- buffers and accessors -------------------------------------------------------------------
    def buffer(self, index: int) -> bytes:
        if index not in self._buffers:
            buf = self.g.buffers[index]
            if buf.uri is None:
                data = self.g.binary_blob()
            elif buf.uri.startswith("data:"):
                data = base64.b64decode(buf.uri.split(",", 1)[1])
            else:
                data = (self.path.parent / buf.uri).read_bytes()
            self._buffers[index] = bytes(data)
        return self._buffers[index]

    def view_bytes(self, view_index: int) -> bytes:
        bv = self.g.bufferViews[view_index]
        off = bv.byteOffset or 0
        return self.buffer(bv.buffer)[off:off + bv.byteLength]

    def accessor(self, index: int) -> np.ndarray:
        """Accessor as float64 [count, components] (MAT4 as [count, 4, 4] row-major matrices); read-only."""
        if index not in self._accessors:
            arr = self._read_accessor(index)
            arr.setflags(write=False)
            self._accessors[index] = arr
        return self._accessors[index]

    def _read_accessor(self, index: int) -> np.ndarray:
        acc = self.g.accessors[index]
        n = _TYPE_COMPONENTS[acc.type]
        dt = _COMPONENT_DTYPES[acc.componentType]
        out = np.zeros((acc.count, n), dt)
        if acc.bufferView is not None:
            bv = self.g.bufferViews[acc.bufferView]
            data = self.buffer(bv.buffer)
            stride = bv.byteStride or n * dt.itemsize
            base = (bv.byteOffset or 0) + (acc.byteOffset or 0)
            for i in range(acc.count):  # element by element, honouring byteStride
                out[i] = np.frombuffer(data, dt, count=n, offset=base + i * stride)
        if acc.sparse is not None and acc.sparse.count:
            sp = acc.sparse
            idt = _COMPONENT_DTYPES[sp.indices.componentType]
            ibv = self.g.bufferViews[sp.indices.bufferView]
            idx = np.frombuffer(self.buffer(ibv.buffer), idt, count=sp.count,
                                offset=(ibv.byteOffset or 0) + (sp.indices.byteOffset or 0))
            vbv = self.g.bufferViews[sp.values.bufferView]
            vals = np.frombuffer(self.buffer(vbv.buffer), dt, count=sp.count * n,
                                 offset=(vbv.byteOffset or 0) + (sp.values.byteOffset or 0)).reshape(sp.count, n)
            for j in range(sp.count):
                out[int(idx[j])] = vals[j]
        if acc.normalized:
            res = _normalize_int(out, acc.componentType)
        else:
            res = out.astype(np.float64) if dt.kind == "f" else out.astype(np.int64)
        if acc.type == "MAT4":
            res = np.ascontiguousarray(res.reshape(acc.count, 4, 4).transpose(0, 2, 1))  # column-major storage
        return res

    # --- scene --------------------------------------------------------------------------------------
    def scene_roots(self) -> list[int]:
        scene = self.g.scene if self.g.scene is not None else 0
        return list(self.g.scenes[scene].nodes or [])

    def mesh_nodes(self) -> list[int]:
        """Nodes carrying a mesh, depth-first (pre-order) from the scene roots."""
        order = []

        def visit(i):
            if self.g.nodes[i].mesh is not None:
                order.append(i)
            for c in self.g.nodes[i].children or []:
                visit(c)

        for r in self.scene_roots():
            visit(r)
        return order

    def local_matrix(self, i: int, trs: dict) -> np.ndarray:
        node = self.g.nodes[i]
        if node.matrix is not None:
            return np.array(node.matrix, np.float64).reshape(4, 4).T  # column-major
        t = trs.get((i, "translation"), node.translation if node.translation is not None else [0, 0, 0])
        r = trs.get((i, "rotation"), node.rotation if node.rotation is not None else [0, 0, 0, 1])
        s = trs.get((i, "scale"), node.scale if node.scale is not None else [1, 1, 1])
        return _trs(t, r, s)

    def global_matrix(self, i: int, trs: dict) -> np.ndarray:
        m = self.local_matrix(i, trs)
        while i in self.parent:
            i = self.parent[i]
            m = self.local_matrix(i, trs) @ m
        return m

    def primitive_data(self, prim):
        """(positions [V,3], faces [F,3], morph target position deltas [N,V,3])."""
        draco = (prim.extensions or {}).get("KHR_draco_mesh_compression")
        if draco is not None:
            import DracoPy

            decoded = DracoPy.decode(self.view_bytes(draco["bufferView"]))
            pos = np.asarray(decoded.get_attribute_by_unique_id(draco["attributes"]["POSITION"])["data"],
                             np.float64).reshape(-1, 3)
            faces = np.asarray(decoded.faces, np.int64).reshape(-1, 3)
        else:
            pos = self.accessor(prim.attributes.POSITION)
            if prim.indices is not None:
                faces = self.accessor(prim.indices).reshape(-1, 3)
            else:
                faces = np.arange(len(pos)).reshape(-1, 3)
        targets = []
        for tgt in prim.targets or []:
            tp = tgt["POSITION"] if isinstance(tgt, dict) else tgt.POSITION
            targets.append(self.accessor(tp) if tp is not None else np.zeros_like(pos))
        return pos, faces, np.array(targets).reshape(len(targets), len(pos), 3)

    def faces(self) -> np.ndarray:
        out, offset = [], 0
        for ni in self.mesh_nodes():
            for prim in self.g.meshes[self.g.nodes[ni].mesh].primitives:
                pos, f, _ = self.primitive_data(prim)
                out.append(f + offset)
                offset += len(pos)
        return np.concatenate(out)

    def pose(self, trs: dict | None = None, weights: dict | None = None) -> np.ndarray:
        trs = trs or {}
        weights = weights or {}
        out = []
        for ni in self.mesh_nodes():
            node = self.g.nodes[ni]
            mesh = self.g.meshes[node.mesh]
            for prim in mesh.primitives:
                pos, _, targets = self.primitive_data(prim)
                if len(targets):
                    if ni in weights:
                        w = weights[ni]
                    elif getattr(node, "weights", None):
                        w = node.weights
                    elif mesh.weights:
                        w = mesh.weights
                    else:
                        w = np.zeros(len(targets))
                    pos = pos.copy()
                    for k in range(len(targets)):
                        pos = pos + float(w[k]) * targets[k]
                homog = np.concatenate([pos, np.ones((len(pos), 1))], axis=1)
                if node.skin is not None:
                    skin = self.g.skins[node.skin]
                    if skin.inverseBindMatrices is not None:
                        ibm = self.accessor(skin.inverseBindMatrices)
                    else:
                        ibm = np.tile(np.eye(4), (len(skin.joints), 1, 1))
                    joints = self.accessor(prim.attributes.JOINTS_0)
                    wts = self.accessor(prim.attributes.WEIGHTS_0)
                    skinned = np.zeros((len(pos), 4))
                    for j, joint_node in enumerate(skin.joints):  # explicit per-joint loop
                        jm = self.global_matrix(joint_node, trs) @ ibm[j]
                        wj = np.zeros(len(pos))
                        for c in range(4):
                            wj += np.where(joints[:, c] == j, wts[:, c], 0.0)
                        skinned += wj[:, None] * (homog @ jm.T)
                    out.append(skinned[:, :3])  # the mesh node's own transform is ignored
                else:
                    out.append((homog @ self.global_matrix(ni, trs).T)[:, :3])
        return np.concatenate(out)

    # --- animation --------------------------------------------------------------------------------
    def clip_names(self):
        return [a.name for a in self.g.animations]

    def channels(self, clip: int):
        anim = self.g.animations[clip]
        result = []
        for ch in anim.channels:
            sampler = anim.samplers[ch.sampler]
            interp = sampler.interpolation or "LINEAR"
            times = self.accessor(sampler.input)[:, 0]
            values = self.accessor(sampler.output)
            path = ch.target.path
            if path == "weights":
                values = values.reshape(len(times), -1) if interp != "CUBICSPLINE" \
                    else values.reshape(len(times), 3, -1)
            elif interp == "CUBICSPLINE":
                values = values.reshape(len(times), 3, values.shape[-1])
            result.append((ch.target.node, path, times, values, interp))
        return result

    def duration(self, clip: int):
        chans = self.channels(clip)
        return min(c[2][0] for c in chans), max(c[2][-1] for c in chans)

    def pose_at(self, clip: int, t: float) -> np.ndarray:
        trs, weights = {}, {}
        for node, path, times, values, interp in self.channels(clip):
            v = ref_sample(times, values, interp, t, rotation=(path == "rotation"))
            if path == "weights":
                weights[node] = v
            else:
                trs[(node, path)] = v
        return self.pose(trs, weights)

    def animate(self, clip: int, fps: float):
        start, end = self.duration(clip)
        times = ref_frame_times(start, end, fps)
        return times, np.stack([self.pose_at(clip, t) for t in times])


# ---------------------------------------------------------------------------------------------------
# Building small glTF files
# ---------------------------------------------------------------------------------------------------

_NP_OF = {pygltflib.FLOAT: "<f4", pygltflib.UNSIGNED_SHORT: "<u2", pygltflib.UNSIGNED_BYTE: "<u1",
          pygltflib.UNSIGNED_INT: "<u4"}


class Builder:
    def __init__(self):
        self.g = pygltflib.GLTF2(asset=pygltflib.Asset(version="2.0"), scene=0,
                                 scenes=[pygltflib.Scene(nodes=[])])
        self.blob = bytearray()

    def view(self, data: bytes, target=None) -> int:
        while len(self.blob) % 4:
            self.blob.append(0)
        self.g.bufferViews.append(pygltflib.BufferView(buffer=0, byteOffset=len(self.blob),
                                                       byteLength=len(data), target=target))
        self.blob += data
        return len(self.g.bufferViews) - 1

    def accessor(self, arr, type_, ctype=pygltflib.FLOAT, target=None, minmax=False, sparse=None,
                 no_view=False, count=None) -> int:
        a = np.ascontiguousarray(arr, dtype=_NP_OF[ctype])
        n = _TYPE_COMPONENTS[type_]
        a2 = a.reshape(-1, n)
        acc = pygltflib.Accessor(bufferView=None if no_view else self.view(a2.tobytes(), target),
                                 componentType=ctype, count=count if count is not None else len(a2), type=type_)
        if minmax:
            acc.min = a2.min(axis=0).astype(float).tolist()
            acc.max = a2.max(axis=0).astype(float).tolist()
        if sparse is not None:
            idx, vals = sparse
            idx = np.ascontiguousarray(idx, "<u2")
            vals = np.ascontiguousarray(vals, _NP_OF[ctype]).reshape(-1, n)
            acc.sparse = pygltflib.Sparse(
                count=len(idx),
                indices=pygltflib.AccessorSparseIndices(bufferView=self.view(idx.tobytes()), byteOffset=0,
                                                        componentType=pygltflib.UNSIGNED_SHORT),
                values=pygltflib.AccessorSparseValues(bufferView=self.view(vals.tobytes()), byteOffset=0))
        self.g.accessors.append(acc)
        return len(self.g.accessors) - 1

    def node(self, root=False, **kw) -> int:
        self.g.nodes.append(pygltflib.Node(**kw))
        i = len(self.g.nodes) - 1
        if root:
            self.g.scenes[0].nodes.append(i)
        return i

    def mesh(self, positions, indices=None, targets=None, weights=None, joints=None, joint_weights=None,
             position_sparse=None) -> int:
        pos = np.asarray(positions, np.float32)
        attrs = pygltflib.Attributes(POSITION=self.accessor(pos, "VEC3", minmax=True, sparse=position_sparse,
                                                            target=pygltflib.ARRAY_BUFFER))
        if joints is not None:
            attrs.JOINTS_0 = self.accessor(joints, "VEC4", ctype=pygltflib.UNSIGNED_BYTE)
            attrs.WEIGHTS_0 = self.accessor(joint_weights, "VEC4")
        prim = pygltflib.Primitive(attributes=attrs, mode=pygltflib.TRIANGLES)
        if indices is not None:
            prim.indices = self.accessor(np.asarray(indices).reshape(-1), "SCALAR", ctype=pygltflib.UNSIGNED_SHORT,
                                         target=pygltflib.ELEMENT_ARRAY_BUFFER)
        if targets is not None:
            prim.targets = [{"POSITION": t} for t in targets]
        self.g.meshes.append(pygltflib.Mesh(primitives=[prim], weights=weights))
        return len(self.g.meshes) - 1

    def animation(self, channels, name="clip") -> int:
        """channels: (node, path, times, values, interpolation); values flattened in glTF order."""
        anim = pygltflib.Animation(name=name, channels=[], samplers=[])
        for node, path, times, values, interp in channels:
            times = np.asarray(times, np.float32)
            values = np.asarray(values, np.float32)
            type_ = {"translation": "VEC3", "scale": "VEC3", "rotation": "VEC4", "weights": "SCALAR"}[path]
            inp = self.accessor(times, "SCALAR", minmax=True)
            out = self.accessor(values, type_)
            anim.samplers.append(pygltflib.AnimationSampler(input=inp, output=out, interpolation=interp))
            anim.channels.append(pygltflib.AnimationChannel(
                sampler=len(anim.samplers) - 1, target=pygltflib.AnimationChannelTarget(node=node, path=path)))
        self.g.animations.append(anim)
        return len(self.g.animations) - 1

    def save(self, path: Path, fmt: str = "glb") -> Path:
        path = Path(path)
        blob = bytes(self.blob) + b"\0" * (-len(self.blob) % 4)
        if fmt == "glb":
            self.g.buffers = [pygltflib.Buffer(byteLength=len(blob))]
            self.g.set_binary_blob(blob)
            self.g.save_binary(str(path))
        elif fmt == "gltf+bin":
            bin_name = path.stem + ".bin"
            (path.parent / bin_name).write_bytes(blob)
            self.g.buffers = [pygltflib.Buffer(byteLength=len(blob), uri=bin_name)]
            self.g.save_json(str(path))
        elif fmt == "gltf+datauri":
            uri = "data:application/octet-stream;base64," + base64.b64encode(blob).decode("ascii")
            self.g.buffers = [pygltflib.Buffer(byteLength=len(blob), uri=uri)]
            self.g.save_json(str(path))
        else:
            raise ValueError(fmt)
        return path


TRI = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]
QUARTER_Z = [0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)]  # +90 degrees about z
IDENTITY_Q = [0.0, 0.0, 0.0, 1.0]


def _frame(seq, t):
    """Index of the frame at time t (asserting it exists)."""
    k = int(np.argmin(np.abs(seq.times - t)))
    assert abs(seq.times[k] - t) < 1e-9, (t, seq.times)
    return k


def _need(path: Path):
    if not path.is_file():
        pytest.skip(f"{path} is not available (../shared/assets missing)")


# ---------------------------------------------------------------------------------------------------
# Real assets against the reference
# ---------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def fox():
    _need(FOX)
    return GltfAsset(FOX), RefGltf(FOX)


@pytest.mark.parametrize("clip", ["Survey", "Walk", "Run"])
def test_fox_clip_matches_reference(fox, clip):
    asset, ref = fox
    ci = ref.clip_names().index(clip)
    ref_times, ref_verts = ref.animate(ci, 30.0)
    seq = asset.animate(clip, fps=30.0)

    start, end = ref.duration(ci)
    got_start, got_end = asset.clip_duration(clip)
    assert abs(got_start - start) < 1e-6 and abs(got_end - end) < 1e-6, ((got_start, got_end), (start, end))
    assert seq.times.shape == ref_times.shape, (seq.times.shape, ref_times.shape)
    np.testing.assert_allclose(seq.times, ref_times, atol=1e-9)
    assert seq.vertices.shape == ref_verts.shape == (len(ref_times), 1728, 3)
    assert seq.vertices.dtype == np.float32
    np.testing.assert_array_equal(seq.faces, ref.faces())

    extent = float(np.ptp(ref_verts[0], axis=0).max())
    err = np.abs(seq.vertices.astype(np.float64) - ref_verts)
    worst = np.unravel_index(int(np.argmax(err)), err.shape)
    assert err.max() < 1e-4 * extent, (
        f"{clip}: max abs error {err.max():.6g} (extent {extent:.4g}) at frame {worst[0]} "
        f"(t={ref_times[worst[0]]:.4f}) vertex {worst[1]}: got {seq.vertices[worst[0], worst[1]]}, "
        f"reference {ref_verts[worst[0], worst[1]]}")


def test_fox_rest_pose_and_facts(fox):
    asset, ref = fox
    assert asset.clip_names() == ["Survey", "Walk", "Run"]

    rest = asset.rest_mesh()
    ref_rest = ref.pose()
    extent = float(np.ptp(ref_rest, axis=0).max())
    assert rest.vertices.shape == (1728, 3)
    assert np.abs(rest.vertices - ref_rest).max() < 1e-4 * extent

    durations = {c: asset.clip_duration(c) for c in asset.clip_names()}
    for clip, expected in {"Survey": 3.4, "Walk": 0.7, "Run": 1.2}.items():
        s, e = durations[clip]
        assert s == pytest.approx(0.0, abs=1e-6)
        assert abs((e - s) - expected) < 0.06, (clip, e - s)

    # mean displacement from frame 0 after normalising frame 0 to the [-0.5, 0.5] cube
    disp = {}
    for clip in asset.clip_names():
        v = asset.animate(clip, fps=30.0).vertices.astype(np.float64)
        lo, hi = v[0].min(axis=0), v[0].max(axis=0)
        centre, scale = (lo + hi) / 2, 1.0 / float((hi - lo).max())
        vn = (v - centre) * scale
        disp[clip] = float(np.linalg.norm(vn - vn[0], axis=-1).mean())
    assert 0.015 < disp["Survey"] < 0.05, disp
    assert 0.06 < disp["Run"] < 0.13, disp
    assert 0.015 < disp["Walk"] < 0.13, disp
    assert disp["Survey"] < disp["Run"], disp


def test_load_animation_defaults_to_first_clip(fox):
    asset, _ = fox
    by_name = asset.animate("Survey")
    by_index = asset.animate(0)
    default = load_animation(FOX)
    np.testing.assert_array_equal(by_name.vertices, by_index.vertices)
    np.testing.assert_array_equal(by_name.vertices, default.vertices)
    np.testing.assert_array_equal(asset.animate(2).vertices, asset.animate("Run").vertices)


def test_parrot_morph_targets_match_reference():
    _need(PARROT)
    asset, ref = GltfAsset(PARROT), RefGltf(PARROT)
    assert asset.clip_names() == ref.clip_names()
    prim = ref.g.meshes[0].primitives[0]
    assert "KHR_draco_mesh_compression" in (prim.extensions or {})
    assert len(prim.targets) == 12

    ref_times, ref_verts = ref.animate(0, 30.0)
    seq = asset.animate(0, fps=30.0)
    assert seq.times.shape == ref_times.shape, (seq.times.shape, ref_times.shape)
    np.testing.assert_allclose(seq.times, ref_times, atol=1e-9)
    assert seq.vertices.shape == ref_verts.shape == (len(ref_times), 1045, 3)
    np.testing.assert_array_equal(seq.faces, ref.faces())

    extent = float(np.ptp(ref_verts[0], axis=0).max())
    err = np.abs(seq.vertices.astype(np.float64) - ref_verts)
    worst = np.unravel_index(int(np.argmax(err)), err.shape)
    assert err.max() < 1e-4 * extent, (
        f"parrot: max abs error {err.max():.6g} (extent {extent:.4g}) at frame {worst[0]} vertex {worst[1]}: "
        f"got {seq.vertices[worst[0], worst[1]]}, reference {ref_verts[worst[0], worst[1]]}")
    # the animation really moves the mesh (the weights channel is not ignored)
    assert np.abs(ref_verts - ref_verts[0]).max() > 0.05 * extent

    rest = asset.rest_mesh()
    assert np.abs(rest.vertices - ref.pose()).max() < 1e-4 * extent


# ---------------------------------------------------------------------------------------------------
# Synthetic files with hand-computed values
# ---------------------------------------------------------------------------------------------------

def _step_file(tmp_path, fmt="glb"):
    b = Builder()
    n = b.node(root=True, mesh=b.mesh(TRI), translation=[0.0, 0.0, 7.0])
    b.animation([(n, "translation", [0.5, 1.5, 2.5], [[0, 0, 0], [1, 0, 0], [5, 0, 0]], "STEP")], name="steps")
    suffix = ".glb" if fmt == "glb" else ".gltf"
    return b.save(tmp_path / f"step{suffix}", fmt)


@pytest.mark.parametrize("fmt", ["glb", "gltf+bin", "gltf+datauri"])
def test_step_translation(tmp_path, fmt):
    path = _step_file(tmp_path, fmt)
    asset = GltfAsset(path)
    assert asset.clip_names() == ["steps"]
    assert asset.clip_duration(0) == pytest.approx((0.5, 2.5))
    seq = asset.animate(0, fps=4.0)
    np.testing.assert_allclose(seq.times, 0.5 + np.arange(9) / 4.0, atol=1e-9)
    tri = np.array(TRI, np.float64)
    expected = {0.5: 0.0, 0.75: 0.0, 1.25: 0.0, 1.5: 1.0, 2.0: 1.0, 2.25: 1.0, 2.5: 5.0}
    for t, x in expected.items():
        np.testing.assert_allclose(seq.vertices[_frame(seq, t)], tri + [x, 0, 0], atol=1e-6, err_msg=f"t={t}")
    # rest pose: the node's own translation, animation not applied
    np.testing.assert_allclose(asset.rest_mesh().vertices, tri + [0, 0, 7], atol=1e-6)
    np.testing.assert_array_equal(seq.faces, [[0, 1, 2]])
    # the reference agrees with the hand values too
    ref_t, ref_v = RefGltf(path).animate(0, 4.0)
    np.testing.assert_allclose(seq.vertices, ref_v, atol=1e-6)


def test_cubicspline_translation(tmp_path):
    p0, p1 = np.array([1.0, 2.0, 0.0]), np.array([3.0, -1.0, 4.0])
    a0, b0 = np.array([9.0, 9.0, 9.0]), np.array([0.5, 1.0, -2.0])  # a0 never matters
    a1, b1 = np.array([-1.0, 2.0, 0.25]), np.array([7.0, 7.0, 7.0])  # b1 never matters
    values = np.stack([a0, p0, b0, a1, p1, b1])
    b = Builder()
    n = b.node(root=True, mesh=b.mesh(TRI))
    b.animation([(n, "translation", [0.0, 2.0], values, "CUBICSPLINE")])
    path = b.save(tmp_path / "cubic.glb")
    seq = load_animation(path, fps=4.0)
    assert len(seq.vertices) == 9
    td = 2.0

    def hermite(s):
        return ((2 * s**3 - 3 * s**2 + 1) * p0 + (s**3 - 2 * s**2 + s) * td * b0
                + (-2 * s**3 + 3 * s**2) * p1 + (s**3 - s**2) * td * a1)

    # midpoint by hand: 0.5*p0 + 0.25*b0 + 0.5*p1 - 0.25*a1
    mid = np.array([0.5 + 0.125 + 1.5 + 0.25, 1.0 + 0.25 - 0.5 - 0.5, 0.0 - 0.5 + 2.0 - 0.0625])
    np.testing.assert_allclose(hermite(0.5), mid)
    tri = np.array(TRI, np.float64)
    np.testing.assert_allclose(seq.vertices[_frame(seq, 1.0)], tri + mid, atol=1e-5)
    for t in (0.25, 0.5, 1.5, 1.75):
        np.testing.assert_allclose(seq.vertices[_frame(seq, t)], tri + hermite(t / td), atol=1e-5, err_msg=f"t={t}")
    np.testing.assert_allclose(seq.vertices[0], tri + p0, atol=1e-6)  # key values, not tangents
    np.testing.assert_allclose(seq.vertices[-1], tri + p1, atol=1e-6)
    np.testing.assert_allclose(seq.vertices, RefGltf(path).animate(0, 4.0)[1], atol=1e-5)


def _rotated(v, angle_deg):
    a = math.radians(angle_deg)
    return np.array([v[0] * math.cos(a) - v[1] * math.sin(a), v[0] * math.sin(a) + v[1] * math.cos(a), v[2]])


@pytest.mark.parametrize("flip_sign", [False, True])
def test_linear_rotation_is_slerp(tmp_path, flip_sign):
    q1 = np.array(QUARTER_Z) * (-1.0 if flip_sign else 1.0)  # -q is the same rotation: take the short way
    b = Builder()
    verts = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    n = b.node(root=True, mesh=b.mesh(verts))
    b.animation([(n, "rotation", [0.0, 1.0], [IDENTITY_Q, q1], "LINEAR")])
    path = b.save(tmp_path / "rot.glb")
    seq = load_animation(path, fps=4.0)
    assert len(seq.vertices) == 5
    for t in (0.0, 0.25, 0.5, 0.75, 1.0):
        angle = 90.0 * t  # slerp: constant angular speed (nlerp would give 21.6 deg at t=0.25)
        got = seq.vertices[_frame(seq, t)]
        for i, v in enumerate(verts):
            np.testing.assert_allclose(got[i], _rotated(v, angle), atol=1e-5, err_msg=f"t={t} vertex {i}")
    np.testing.assert_allclose(seq.vertices[-1][0], [0.0, 1.0, 0.0], atol=1e-6)  # quarter turn lands on +y


def test_cubicspline_rotation_is_normalised(tmp_path):
    # zero tangents: the Hermite curve of two unit quaternions is not unit length mid-way
    zero = [0.0, 0.0, 0.0, 0.0]
    values = [zero, IDENTITY_Q, zero, zero, QUARTER_Z, zero]
    b = Builder()
    n = b.node(root=True, mesh=b.mesh([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))
    b.animation([(n, "rotation", [0.0, 1.0], values, "CUBICSPLINE")])
    path = b.save(tmp_path / "cubic_rot.glb")
    seq = load_animation(path, fps=4.0)
    # s = 0.5: h00 = h01 = 0.5 -> q ~ (identity + quarter)/2, normalised: exactly 45 degrees
    np.testing.assert_allclose(seq.vertices[_frame(seq, 0.5)][0], _rotated([1, 0, 0], 45.0), atol=1e-5)
    np.testing.assert_allclose(seq.vertices[_frame(seq, 0.5)][2], [0, 0, 1], atol=1e-5)  # no scaling
    np.testing.assert_allclose(seq.vertices, RefGltf(path).animate(0, 4.0)[1], atol=1e-5)


def test_node_hierarchy(tmp_path):
    b = Builder()
    # grandparent: a column-major matrix translating by (0, 10, 0)
    gp = b.node(root=True, matrix=[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 10, 0, 1])
    parent = b.node(translation=[0.0, 0.0, 5.0], scale=[2.0, 2.0, 2.0])
    child = b.node(mesh=b.mesh([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), translation=[1.0, 0.0, 0.0])
    b.g.nodes[gp].children = [parent]
    b.g.nodes[parent].children = [child]
    b.animation([
        (parent, "translation", [0.0, 1.0], [[0, 0, 0], [2, 0, 0]], "LINEAR"),
        (child, "rotation", [0.5, 1.5], [IDENTITY_Q, QUARTER_Z], "LINEAR"),
    ])
    path = b.save(tmp_path / "hier.glb")
    asset = GltfAsset(path)
    assert asset.clip_duration(0) == pytest.approx((0.0, 1.5))
    seq = asset.animate(0, fps=4.0)
    assert len(seq.vertices) == 7

    def world(v, parent_tx, child_deg):
        # world = M_gp @ T_parent(t) @ S(2) @ T_child @ R_child(t) @ v
        return np.array([0, 10, 0]) + np.array([parent_tx, 0, 0]) + 2 * (np.array([1, 0, 0]) + _rotated(v, child_deg))

    verts = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    # t: (parent translation x, child rotation degrees); child clamps to its first key before 0.5
    for t, (tx, deg) in {0.0: (0, 0), 0.25: (0.5, 0), 0.5: (1, 0), 1.0: (2, 45), 1.5: (2, 90)}.items():
        got = seq.vertices[_frame(seq, t)]
        for i, v in enumerate(verts):
            np.testing.assert_allclose(got[i], world(v, tx, deg), atol=1e-5, err_msg=f"t={t} vertex {i}")
    np.testing.assert_allclose(seq.vertices[-1][0], [4.0, 12.0, 0.0], atol=1e-5)
    # rest pose: parent translation (0, 0, 5), child unrotated
    rest = [np.array([0, 10, 5]) + 2 * (np.array([1, 0, 0]) + np.array(v)) for v in verts]
    np.testing.assert_allclose(asset.rest_mesh().vertices, rest, atol=1e-5)
    np.testing.assert_allclose(seq.vertices, RefGltf(path).animate(0, 4.0)[1], atol=1e-5)


def test_depth_first_concatenation(tmp_path):
    b = Builder()
    # node indices deliberately not in traversal order: scene [1, 0], node 1 -> child 2
    tri_y = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]]
    b.node(mesh=b.mesh(tri_y, indices=[0, 1, 2, 1, 3, 2]), translation=[100.0, 0.0, 0.0])  # node 0: 4 verts
    b.node(translation=[0.0, 50.0, 0.0], children=[2])  # node 1
    b.node(mesh=b.mesh(TRI))  # node 2: 3 verts
    b.g.scenes[0].nodes = [1, 0]
    b.animation([(0, "translation", [0.0, 1.0], [[100, 0, 0], [100, 0, 2]], "LINEAR")])
    path = b.save(tmp_path / "order.glb")
    asset = GltfAsset(path)
    seq = asset.animate(0, fps=2.0)
    expected_rest = np.concatenate([np.array(TRI) + [0, 50, 0], np.array(tri_y) + [100, 0, 0]])
    np.testing.assert_allclose(asset.rest_mesh().vertices, expected_rest, atol=1e-6)
    np.testing.assert_array_equal(seq.faces, [[0, 1, 2], [3, 4, 5], [4, 6, 5]])
    # t = 0.5: node 0 (the last four vertices) halfway to z = 2
    lift = np.concatenate([np.zeros((3, 3)), np.tile([0.0, 0.0, 1.0], (4, 1))])
    np.testing.assert_allclose(seq.vertices[1], expected_rest + lift, atol=1e-6)
    ref = RefGltf(path)
    np.testing.assert_array_equal(seq.faces, ref.faces())
    np.testing.assert_allclose(seq.vertices, ref.animate(0, 2.0)[1], atol=1e-6)


def _skinned_file(tmp_path):
    b = Builder()
    verts = [[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 2.0, 0.0], [1.0, 1.0, 0.0]]
    joints = [[0, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0], [0, 1, 0, 0]]
    weights = [[1, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0], [0.5, 0.5, 0, 0]]
    mesh = b.mesh(verts, indices=[0, 1, 3, 1, 2, 3], joints=joints, joint_weights=weights)
    j0 = b.node(root=True, name="j0")
    j1 = b.node(name="j1", translation=[0.0, 1.0, 0.0], rotation=QUARTER_Z)  # default pose: bent
    b.g.nodes[j0].children = [j1]
    ibm = np.stack([np.eye(4), np.array([[1, 0, 0, 0], [0, 1, 0, -1], [0, 0, 1, 0], [0, 0, 0, 1.0]])])
    ibm_acc = b.accessor(ibm.transpose(0, 2, 1).reshape(-1), "MAT4")  # column-major
    b.g.skins.append(pygltflib.Skin(joints=[j0, j1], inverseBindMatrices=ibm_acc, skeleton=j0))
    # the skinned mesh node's own transform must be ignored
    b.node(root=True, mesh=mesh, skin=0, translation=[10.0, 0.0, 0.0], scale=[3.0, 3.0, 3.0])
    b.animation([(j1, "rotation", [0.0, 1.0], [IDENTITY_Q, QUARTER_Z], "LINEAR"),
                 (j0, "translation", [0.0, 1.0], [[0, 0, 0], [0, 0, 1]], "LINEAR")])
    return b.save(tmp_path / "skin.glb")


def test_skinned_two_joints(tmp_path):
    path = _skinned_file(tmp_path)
    asset = GltfAsset(path)
    seq = asset.animate(0, fps=2.0)
    assert len(seq.vertices) == 3
    # t = 0: bind pose
    np.testing.assert_allclose(seq.vertices[0], [[0, 0, 0], [0, 1, 0], [0, 2, 0], [1, 1, 0]], atol=1e-6)
    # t = 1: joint 1 turned 90 degrees about z at (0, 1, 0), everything lifted by joint 0 to z = 1
    #   (0,2,0): (0,1,0) about the joint -> (-1,0,0) -> (-1,1,0);  (1,1,0): half (1,1,0), half (0,2,0)
    np.testing.assert_allclose(seq.vertices[2], [[0, 0, 1], [0, 1, 1], [-1, 1, 1], [0.5, 1.5, 1]], atol=1e-6)
    # t = 0.5: 45 degrees, z = 0.5
    c = math.sqrt(0.5)
    np.testing.assert_allclose(seq.vertices[1], [[0, 0, 0.5], [0, 1, 0.5], [-c, 1 + c, 0.5],
                                                 [0.5 * (1 + c), 0.5 * (1 + 1 + c), 0.5]], atol=1e-6)
    # rest pose: j1's default rotation (quarter turn), j0 at the origin
    np.testing.assert_allclose(asset.rest_mesh().vertices, [[0, 0, 0], [0, 1, 0], [-1, 1, 0], [0.5, 1.5, 0]],
                               atol=1e-6)
    ref = RefGltf(path)
    np.testing.assert_allclose(seq.vertices, ref.animate(0, 2.0)[1], atol=1e-6)
    np.testing.assert_allclose(asset.rest_mesh().vertices, ref.pose(), atol=1e-6)


def test_sparse_accessors_and_morph_weights(tmp_path):
    b = Builder()
    base = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    # a morph target given only by a sparse accessor without bufferView: zeros except vertex 1
    tgt_sparse = b.accessor(np.zeros((3, 3)), "VEC3", no_view=True, count=3,
                            sparse=([1], [[0.0, 0.0, 2.0]]))
    b.g.accessors[tgt_sparse].min, b.g.accessors[tgt_sparse].max = [0, 0, 0], [0, 0, 2]
    tgt_dense = b.accessor([[0, 0, 0], [0, 0, 0], [0, 0, -4.0]], "VEC3", minmax=True)
    # base positions with a sparse substitution: vertex 2 becomes (0, 3, 0)
    mesh = b.mesh(base, targets=[tgt_sparse, tgt_dense], weights=[0.25, 0.0],
                  position_sparse=([2], [[0.0, 3.0, 0.0]]))
    b.g.accessors[b.g.meshes[mesh].primitives[0].attributes.POSITION].max = [1, 3, 0]
    n = b.node(root=True, mesh=mesh)
    b.animation([(n, "weights", [0.0, 1.0], [0.0, 0.0, 1.0, 0.5], "LINEAR")])
    path = b.save(tmp_path / "sparse.glb")
    asset = GltfAsset(path)
    eff = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 3.0, 0.0]])
    # default weights (0.25, 0): vertex 1 up by 0.5
    np.testing.assert_allclose(asset.rest_mesh().vertices, eff + [[0, 0, 0], [0, 0, 0.5], [0, 0, 0]], atol=1e-6)
    seq = asset.animate(0, fps=2.0)
    np.testing.assert_allclose(seq.vertices[0], eff, atol=1e-6)
    # t = 0.5: weights (0.5, 0.25): vertex 1 z = 1, vertex 2 z = -1
    np.testing.assert_allclose(seq.vertices[1], eff + [[0, 0, 0], [0, 0, 1.0], [0, 0, -1.0]], atol=1e-6)
    np.testing.assert_allclose(seq.vertices[2], eff + [[0, 0, 0], [0, 0, 2.0], [0, 0, -2.0]], atol=1e-6)
    np.testing.assert_allclose(seq.vertices, RefGltf(path).animate(0, 2.0)[1], atol=1e-6)


def test_clip_selection(tmp_path):
    b = Builder()
    n = b.node(root=True, mesh=b.mesh(TRI))
    b.animation([(n, "translation", [0.0, 1.0], [[0, 0, 0], [1, 0, 0]], "LINEAR")], name="right")
    b.animation([(n, "translation", [0.0, 2.0], [[0, 0, 0], [0, 4, 0]], "LINEAR")], name="up")
    path = b.save(tmp_path / "clips.glb")
    asset = GltfAsset(path)
    assert asset.clip_names() == ["right", "up"]
    assert asset.clip_duration("up") == pytest.approx((0.0, 2.0))
    up = asset.animate("up", fps=2.0)
    assert len(up.vertices) == 5
    np.testing.assert_array_equal(up.vertices, asset.animate(1, fps=2.0).vertices)
    np.testing.assert_allclose(up.vertices[1], np.array(TRI) + [0, 1, 0], atol=1e-6)
    default = load_animation(path, fps=2.0)
    assert len(default.vertices) == 3
    np.testing.assert_allclose(default.vertices[1], np.array(TRI) + [0.5, 0, 0], atol=1e-6)
    # fps changes the sampling only
    assert len(asset.animate("up", fps=10.0).vertices) == 21


# ---------------------------------------------------------------------------------------------------
# sample_channel directly
# ---------------------------------------------------------------------------------------------------

def _same_rotation(q_got, q_ref):
    q_got = np.asarray(q_got, np.float64)
    assert q_got.shape == (4,)
    assert abs(abs(np.dot(q_got / np.linalg.norm(q_got), q_ref)) - 1.0) < 1e-6, (q_got, q_ref)


def test_sample_channel_linear_and_clamping():
    times = np.array([0.0, 1.0, 3.0])
    values = np.array([[0.0, 0.0, 0.0], [10.0, 1.0, -1.0], [16.0, 3.0, 1.0]])
    for interp in ("LINEAR", "STEP"):
        np.testing.assert_allclose(sample_channel(times, values, interp, -5.0, False), values[0])
        np.testing.assert_allclose(sample_channel(times, values, interp, 0.0, False), values[0])
        np.testing.assert_allclose(sample_channel(times, values, interp, 3.0, False), values[-1])
        np.testing.assert_allclose(sample_channel(times, values, interp, 99.0, False), values[-1])
        np.testing.assert_allclose(sample_channel(times, values, interp, 1.0, False), values[1])
    np.testing.assert_allclose(sample_channel(times, values, "LINEAR", 2.0, False), [13.0, 2.0, 0.0])
    np.testing.assert_allclose(sample_channel(times, values, "LINEAR", 0.25, False), [2.5, 0.25, -0.25])
    np.testing.assert_allclose(sample_channel(times, values, "STEP", 2.999, False), values[1])
    np.testing.assert_allclose(sample_channel(times, values, "STEP", 0.999, False), values[0])
    for t in (-1.0, 0.3, 1.7, 2.2, 4.0):
        for interp in ("LINEAR", "STEP"):
            np.testing.assert_allclose(sample_channel(times, values, interp, t, False),
                                       ref_sample(times, values, interp, t, False), atol=1e-12)


def test_sample_channel_scalar_weights():
    times = np.array([0.0, 2.0])
    values = np.array([[0.0, 1.0, 0.5], [1.0, 0.0, 0.5]])  # 3 morph weights per key
    np.testing.assert_allclose(sample_channel(times, values, "LINEAR", 0.5, False), [0.25, 0.75, 0.5])


def test_sample_channel_rotation():
    times = np.array([1.0, 2.0])
    values = np.array([IDENTITY_Q, QUARTER_Z])
    _same_rotation(sample_channel(times, values, "LINEAR", 0.0, True), values[0])
    _same_rotation(sample_channel(times, values, "LINEAR", 5.0, True), values[1])
    expected = Rotation.from_euler("z", 22.5, degrees=True).as_quat()
    _same_rotation(sample_channel(times, values, "LINEAR", 1.25, True), expected)
    # sign-flipped second key: same rotations, shortest path
    flipped = np.array([IDENTITY_Q, -np.array(QUARTER_Z)])
    _same_rotation(sample_channel(times, flipped, "LINEAR", 1.25, True), expected)
    _same_rotation(sample_channel(times, values, "STEP", 1.9, True), values[0])
    # a larger turn: 0 -> 170 degrees about x, at a third
    big = np.array([IDENTITY_Q, Rotation.from_euler("x", 170, degrees=True).as_quat()])
    _same_rotation(sample_channel(np.array([0.0, 3.0]), big, "LINEAR", 1.0, True),
                   Rotation.from_euler("x", 170 / 3, degrees=True).as_quat())


def test_sample_channel_cubicspline():
    times = np.array([0.0, 2.0, 3.0])
    values = np.array([
        [[9.0, 9.0], [1.0, 2.0], [0.5, 1.0]],
        [[-1.0, 2.0], [3.0, -1.0], [4.0, 0.0]],
        [[1.0, 1.0], [6.0, 6.0], [8.0, 8.0]],
    ])  # [K, 3, C]: in-tangent, value, out-tangent
    assert values.shape == (3, 3, 2)
    # before the first key / after the last key: the key value, not a tangent
    np.testing.assert_allclose(sample_channel(times, values, "CUBICSPLINE", -1.0, False), [1.0, 2.0])
    np.testing.assert_allclose(sample_channel(times, values, "CUBICSPLINE", 10.0, False), [6.0, 6.0])
    np.testing.assert_allclose(sample_channel(times, values, "CUBICSPLINE", 2.0, False), [3.0, -1.0], atol=1e-12)
    # midpoint of the first interval (s = 0.5, td = 2): 0.5 p0 + 0.25 b0 + 0.5 p1 - 0.25 a1
    np.testing.assert_allclose(sample_channel(times, values, "CUBICSPLINE", 1.0, False),
                               [0.5 + 0.125 + 1.5 + 0.25, 1.0 + 0.25 - 0.5 - 0.5])
    # second interval, td = 1, s = 0.25: uses b of key 1 and a of key 2
    s, td = 0.25, 1.0
    h = (2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2)
    exp = h[0] * values[1, 1] + h[1] * td * values[1, 2] + h[2] * values[2, 1] + h[3] * td * values[2, 0]
    np.testing.assert_allclose(sample_channel(times, values, "CUBICSPLINE", 2.25, False), exp, atol=1e-12)
    for t in (0.1, 0.7, 1.3, 1.99, 2.5, 2.9):
        np.testing.assert_allclose(sample_channel(times, values, "CUBICSPLINE", t, False),
                                   ref_sample(times, values, "CUBICSPLINE", t, False), atol=1e-12)


# ---------------------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------------------

def test_error_types_are_value_errors():
    assert issubclass(AnimationError, ValueError) and issubclass(MeshError, ValueError)


def test_unknown_clip_name_and_index(tmp_path):
    path = _step_file(tmp_path)
    asset = GltfAsset(path)
    with pytest.raises(AnimationError):
        asset.animate("no such clip")
    with pytest.raises(AnimationError):
        asset.clip_duration("no such clip")
    with pytest.raises(AnimationError):
        asset.animate(1)
    with pytest.raises(AnimationError):
        load_animation(path, clip="Walk")


def test_unknown_clip_name_fox(fox):
    asset, _ = fox
    with pytest.raises(AnimationError):
        asset.animate("Gallop")
    with pytest.raises(AnimationError):
        asset.animate(3)


def test_file_without_animations(tmp_path):
    b = Builder()
    b.node(root=True, mesh=b.mesh(TRI))
    path = b.save(tmp_path / "static.glb")
    with pytest.raises(AnimationError):
        load_animation(path)
    with pytest.raises(AnimationError):
        GltfAsset(path).animate()


def test_missing_file(tmp_path):
    with pytest.raises(MeshError):
        GltfAsset(tmp_path / "nope.glb")
    with pytest.raises(MeshError):
        load_animation(tmp_path / "nope.gltf")


def test_truncated_and_corrupt_glb(tmp_path):
    data = _skinned_file(tmp_path).read_bytes()
    half = tmp_path / "half.glb"
    half.write_bytes(data[: len(data) // 2])
    with pytest.raises(MeshError):
        load_animation(half)
    garbage = tmp_path / "garbage.glb"
    garbage.write_bytes(b"glTF" + bytes(range(256)) * 4)
    with pytest.raises(MeshError):
        load_animation(garbage)
    if FOX.is_file():
        fox_data = FOX.read_bytes()
        fox_half = tmp_path / "fox_half.glb"
        fox_half.write_bytes(fox_data[: len(fox_data) // 2])
        with pytest.raises(MeshError):
            load_animation(fox_half)
