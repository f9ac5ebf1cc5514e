"""Static mesh loading: formats, vertex order, colours, normals, normalisation, bad files."""

from __future__ import annotations

import warnings

import numpy as np
import pygltflib as gl
import pytest
import trimesh

from render.errors import MeshError
from render.io.gltf import GltfAsset
from render.io.mesh import Mesh, Normalization, load_mesh, vertex_normals, weld


def _tetra():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0.3, 0.3, 0.3]], np.float32)  # last: unreferenced
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return v, f


def _shuffled_box():
    box = trimesh.creation.box()
    perm = np.random.default_rng(0).permutation(len(box.vertices))
    inverse = np.argsort(perm)
    return np.asarray(box.vertices)[perm], inverse[np.asarray(box.faces)]


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".glb"])
def test_vertex_order_and_count_are_kept(tmp_path, suffix):
    v, f = _shuffled_box()
    colors = np.random.default_rng(1).integers(0, 255, (len(v), 4)).astype(np.uint8)
    colors[:, 3] = 255
    mesh = trimesh.Trimesh(v, f, vertex_colors=colors, process=False)
    path = tmp_path / f"box{suffix}"
    mesh.export(path)
    loaded = load_mesh(path)
    np.testing.assert_allclose(loaded.vertices, v, atol=1e-6)
    np.testing.assert_array_equal(loaded.faces, f)
    if suffix == ".ply":
        np.testing.assert_allclose(loaded.colors, colors[:, :3] / 255.0, atol=1 / 255)


def test_obj_with_unreferenced_vertex_keeps_it(tmp_path):
    v, f = _tetra()
    lines = [f"v {x} {y} {z}" for x, y, z in v] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
    (tmp_path / "t.obj").write_text("\n".join(lines) + "\n")
    mesh = load_mesh(tmp_path / "t.obj")
    assert mesh.num_vertices == 5 and len(mesh.faces) == 4


def _write_glb(path, positions, faces, color0=None, draco=False, texture=None, uv=None):
    """A one-primitive glb written by hand (optionally Draco-compressed or textured)."""
    blob = bytearray()
    views, accessors = [], []

    def add(arr, component, kind, minmax=False, into_blob=True):
        arr = np.ascontiguousarray(arr)
        offset = len(blob)
        blob.extend(arr.tobytes())
        while len(blob) % 4:
            blob.append(0)
        views.append(gl.BufferView(buffer=0, byteOffset=offset, byteLength=arr.nbytes))
        acc = gl.Accessor(bufferView=len(views) - 1, componentType=component, count=len(arr), type=kind)
        if minmax:
            acc.min, acc.max = arr.min(0).tolist(), arr.max(0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    attributes = gl.Attributes()
    extensions = {}
    if draco:
        import DracoPy

        data = DracoPy.encode(positions.astype(np.float32), faces.astype(np.uint32), preserve_order=True)
        views.append(gl.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data)))
        blob.extend(data)
        while len(blob) % 4:
            blob.append(0)
        accessors.append(gl.Accessor(componentType=gl.FLOAT, count=len(positions), type=gl.VEC3,
                                     min=positions.min(0).tolist(), max=positions.max(0).tolist()))
        attributes.POSITION = len(accessors) - 1
        accessors.append(gl.Accessor(componentType=gl.UNSIGNED_INT, count=faces.size, type=gl.SCALAR))
        indices = len(accessors) - 1
        extensions = {"KHR_draco_mesh_compression": {"bufferView": len(views) - 1, "attributes": {"POSITION": 0}}}
    else:
        attributes.POSITION = add(positions.astype(np.float32), gl.FLOAT, gl.VEC3, minmax=True)
        indices = add(faces.astype(np.uint32).reshape(-1), gl.UNSIGNED_INT, gl.SCALAR)
    if color0 is not None:
        attributes.COLOR_0 = add(color0.astype(np.float32), gl.FLOAT, gl.VEC4 if color0.shape[1] == 4 else gl.VEC3)
    materials, textures, images, samplers = [], [], [], []
    material = None
    if texture is not None:
        import io

        from PIL import Image

        attributes.TEXCOORD_0 = add(uv.astype(np.float32), gl.FLOAT, gl.VEC2)
        buf = io.BytesIO()
        Image.fromarray(texture).save(buf, format="PNG")
        png = buf.getvalue()
        views.append(gl.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(png)))
        blob.extend(png)
        while len(blob) % 4:
            blob.append(0)
        images.append(gl.Image(bufferView=len(views) - 1, mimeType="image/png"))
        samplers.append(gl.Sampler())
        textures.append(gl.Texture(source=0, sampler=0))
        materials.append(gl.Material(pbrMetallicRoughness=gl.PbrMetallicRoughness(
            baseColorTexture=gl.TextureInfo(index=0))))
        material = 0
    prim = gl.Primitive(attributes=attributes, indices=indices, material=material, extensions=extensions)
    g = gl.GLTF2(scene=0, scenes=[gl.Scene(nodes=[0])], nodes=[gl.Node(mesh=0, translation=[0, 0, 1])],
                 meshes=[gl.Mesh(primitives=[prim])], accessors=accessors, bufferViews=views,
                 buffers=[gl.Buffer(byteLength=len(blob))], materials=materials, textures=textures,
                 images=images, samplers=samplers,
                 extensionsUsed=["KHR_draco_mesh_compression"] if draco else [],
                 extensionsRequired=["KHR_draco_mesh_compression"] if draco else [])
    g.set_binary_blob(bytes(blob))
    g.save_binary(str(path))


def test_glb_node_transform_and_linear_vertex_colours(tmp_path):
    v, f = _tetra()
    linear = np.array([[0, 0, 0, 1], [1, 1, 1, 1], [0.214, 0.214, 0.214, 1], [1, 0, 0, 1], [0, 1, 0, 1]])
    _write_glb(tmp_path / "t.glb", v, f, color0=linear)
    mesh = load_mesh(tmp_path / "t.glb")
    np.testing.assert_allclose(mesh.vertices, v + [0, 0, 1], atol=1e-6)  # node translation applied
    np.testing.assert_allclose(mesh.colors[:4, 0], [0, 1, 0.5, 1], atol=2e-3)  # linear -> sRGB


def test_draco_compressed_glb(tmp_path):
    s = trimesh.creation.icosphere(2)
    v, f = np.asarray(s.vertices), np.asarray(s.faces)
    _write_glb(tmp_path / "d.glb", v, f, draco=True)
    mesh = load_mesh(tmp_path / "d.glb")
    assert mesh.num_vertices == len(v) and len(mesh.faces) == len(f)
    np.testing.assert_allclose(mesh.vertices, v + [0, 0, 1], atol=2e-3)  # Draco quantises positions
    np.testing.assert_allclose(np.sort(mesh.vertex_normals() @ [0, 0, 1])[-1], 1, atol=0.05)


def test_texture_colours_are_sampled_at_vertex_uvs(tmp_path):
    v, f = _tetra()
    texture = np.zeros((4, 4, 3), np.uint8)
    texture[:2, :2] = [255, 0, 0]     # top-left: red
    texture[:2, 2:] = [0, 255, 0]     # top-right: green
    texture[2:, :] = [0, 0, 255]      # bottom: blue
    uv = np.array([[0.25, 0.25], [0.75, 0.25], [0.5, 0.75], [0.25, 0.25], [0.75, 0.8]])
    _write_glb(tmp_path / "tex.glb", v, f, texture=texture, uv=uv)
    colors = load_mesh(tmp_path / "tex.glb").colors
    np.testing.assert_allclose(colors[0], [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(colors[1], [0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(colors[2], [0, 0, 1], atol=1e-6)


def test_real_assets_load_with_exact_counts(assets):
    fox = load_mesh(assets / "Fox.glb")
    assert fox.num_vertices == 1728 and len(fox.faces) == 576
    parrot = load_mesh(assets / "Parrot.glb")
    assert parrot.num_vertices == 1045 and len(parrot.faces) == 626
    # Fox's texture against trimesh's independent sampling (visual.to_color) of the same file
    scene = trimesh.load(assets / "Fox.glb", process=False)
    geom = list(scene.geometry.values())[0]
    theirs = np.asarray(geom.visual.to_color().vertex_colors, np.float32)[:, :3] / 255
    assert len(theirs) == 1728
    diff = np.abs(fox.colors - theirs).max(axis=1)  # bilinear (ours) against nearest (trimesh) lookups
    assert np.median(diff) < 0.01 and np.mean(diff < 0.05) > 0.8
    assert fox.colors.std() > 0.05  # textured, not flat


def _soup(mesh):
    """Every face with its own three vertices (how flat-shaded or UV-seamed files store a mesh)."""
    v = np.asarray(mesh.vertices, np.float32)[mesh.faces].reshape(-1, 3)
    return v, np.arange(len(v), dtype=np.int32).reshape(-1, 3)


def test_weld_merges_seam_duplicates_and_keeps_the_file_order():
    box = trimesh.creation.box()
    v, f = _soup(box)
    w = weld(v, f)
    assert not w.identity and len(w.first) == 8 and len(w.faces) == 12
    np.testing.assert_array_equal(v[w.first][w.index], v)  # each vertex maps to its own position
    assert (w.first[w.index] <= np.arange(len(v))).all()  # the representative is the first duplicate
    welded = trimesh.Trimesh(v[w.first], w.faces, process=False)
    assert welded.is_watertight and len(trimesh.graph.connected_components(welded.edges)) == 1
    x = np.random.default_rng(0).random((2, 4, len(v), 3)).astype(np.float32)
    r = w.reduce(x)
    assert r.shape == (2, 4, 8, 3) and r.dtype == np.float32
    for j in range(8):
        np.testing.assert_allclose(r[..., j, :], x[..., w.index == j, :].mean(-2), atol=1e-6)
    np.testing.assert_array_equal(w.expand(r)[..., w.first, :], r)
    # a mesh without duplicates is untouched, and nearby but distinct vertices are not merged
    clean = weld(box.vertices, box.faces)
    y = x[0, 0, :8]
    assert clean.identity and (clean.faces == box.faces).all() and clean.reduce(y) is y and clean.expand(y) is y
    near = np.asarray(box.vertices, np.float64).copy()
    near[0] += 1e-4
    assert weld(np.concatenate([near, box.vertices[:1]]), box.faces).identity
    # the tolerance is a distance: float32 neighbours one ulp apart merge wherever they lie, 2 tolerances do not
    one = np.float32(0.5)
    ulp = np.array([[one, 0, 0], [np.nextafter(one, np.float32(1)), 0, 0], [0, 1, 0], [1, 0, 0]], np.float32)
    assert weld(ulp, np.array([[0, 2, 3], [1, 2, 3]])).index.tolist() == [0, 0, 1, 2]
    apart = ulp.copy()
    apart[1, 0] = 0.5 + 2e-7 * np.sqrt(2)  # diagonal sqrt(2): 2 tolerances apart
    assert weld(apart, np.array([[0, 2, 3], [1, 2, 3]])).identity
    with pytest.raises(ValueError):
        w.reduce(np.zeros(len(v)))  # [V] without a channel axis
    # a larger soup, with denormals flushed as the commands and the tests run (scipy's cKDTree crashed there)
    sphere = trimesh.creation.icosphere(2)
    sv, sf = _soup(sphere)
    assert (np.array([1e-300]) * 1e-10)[0] == 0.0  # flushed (tests/conftest.py)
    ws = weld(sv, sf)
    assert len(ws.first) == len(sphere.vertices) and (np.array([1e-300]) * 1e-10)[0] == 0.0  # mode restored
    np.testing.assert_array_equal(ws.reduce(np.stack([sv, sv])), np.stack([sv[ws.first]] * 2))  # exact mean
    # faces that collapse when welded are dropped from the welded topology
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0]], np.float32)
    assert len(weld(tri, np.array([[0, 1, 2], [0, 1, 3]])).faces) == 1


def test_normals_and_normalisation():
    s = trimesh.creation.icosphere(2, radius=2.0)
    v = np.asarray(s.vertices, np.float32) * [1, 1, 0.5] + [3, -1, 7]
    normals = vertex_normals(v, np.asarray(s.faces))
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-5)
    naive = np.zeros((len(v), 3))
    for a, b, c in s.faces:  # area-weighted: the cross product's length is twice the area
        n = np.cross(v[b] - v[a], v[c] - v[a])
        for i in (a, b, c):
            naive[i] += n
    np.testing.assert_allclose(normals, naive / np.linalg.norm(naive, axis=1, keepdims=True), atol=1e-5)
    n = Normalization.fit(v)
    out = n.apply(v)
    assert np.ptp(out, axis=0).max() == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose((out.max(0) + out.min(0)) / 2, 0, atol=1e-6)
    np.testing.assert_allclose(n.invert(out), v, atol=1e-5)


@pytest.mark.parametrize("case", ["missing", "directory", "suffix", "garbage_glb", "truncated_glb", "garbage_obj",
                                  "random_obj", "no_faces", "nan", "float32_overflow", "out_of_range", "empty_ply"])
def test_bad_mesh_files_raise_one_line_mesh_errors(tmp_path, case):
    v, f = _tetra()
    path = tmp_path / "m.glb"
    if case == "missing":
        path = tmp_path / "missing.obj"
    elif case == "directory":
        path = tmp_path
    elif case == "suffix":
        path = tmp_path / "m.fbx3"
        path.write_text("x")
    elif case == "garbage_glb":
        path.write_bytes(b"glTF\x02\x00\x00\x00garbage" * 3)
    elif case == "truncated_glb":
        _write_glb(path, v, f)
        data = path.read_bytes()
        path.write_bytes(data[: len(data) - 40])
    elif case == "garbage_obj":
        path = tmp_path / "m.obj"
        path.write_bytes(b"\x00\xff\xfe not an obj")
    elif case == "random_obj":  # not UTF-8: trimesh guesses its encoding (with charset-normalizer)
        path = tmp_path / "m.obj"
        path.write_bytes(np.random.default_rng(0).bytes(4000))
    elif case == "no_faces":
        path = tmp_path / "m.obj"
        path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    elif case == "nan":
        path = tmp_path / "m.obj"
        path.write_text("v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    elif case == "float32_overflow":  # finite in the file, infinite as float32: once warned on stderr first
        path = tmp_path / "m.ply"
        path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                        "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                        "0 0 0\n1e39 0 0\n0 1 0\n3 0 1 2\n")
    elif case == "out_of_range":
        bad = f.copy()
        bad[0, 0] = 40
        _write_glb(path, v, bad)
    elif case == "empty_ply":
        path = tmp_path / "m.ply"
        path.write_bytes(b"")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(MeshError) as info:
            load_mesh(path)
    assert "\n" not in str(info.value) and str(info.value)
    assert "ModuleNotFoundError" not in str(info.value)
    assert not [w for w in caught if issubclass(w.category, RuntimeWarning)]


def test_mesh_container_validates():
    v, f = _tetra()
    with pytest.raises(MeshError, match="no vertices"):
        Mesh(np.zeros((0, 3)), f)
    with pytest.raises(MeshError, match="zero extent"):
        Normalization.fit(np.zeros((3, 3)))
    with pytest.raises(MeshError, match="zero area"):  # every triangle on one line
        Mesh(np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]], np.float32), np.array([[0, 1, 2], [1, 2, 3]]))
    Mesh(np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2], [0, 1, 0]], np.float32), np.array([[0, 1, 2], [0, 1, 3]]))
    assert Mesh(v, f).colors.shape == (5, 3)
    assert isinstance(GltfAsset, type)


def test_a_file_without_faces_is_named_as_such(tmp_path):
    path = tmp_path / "points.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                    "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
    with pytest.raises(MeshError, match="no faces"):
        load_mesh(path)
