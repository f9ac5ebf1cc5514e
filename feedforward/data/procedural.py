"""Procedural animated assets with exact vertex correspondence over time (the project's own 4D data).

An asset is a function of its :class:`AssetConfig` (seed included): frame 0 is the rest pose, the whole
sequence is normalised by frame 0 to the [-0.5, 0.5] cube, the object faces +Z with +Y up.

- Articulated creatures: a random skeleton tree (torso, legs, arms, neck and head, tail, wings; 2 to 20
  bones) wrapped in one smooth surface: the zero level set of a union of tapered capsules, smoothly
  blended only between bones that share a joint (so separate parts that nearly touch stay separate),
  meshed by marching cubes (libigl). Linear-blend-skinning weights follow the skeleton: the nearest bone
  and its skeletal neighbours, never an unrelated bone that merely lies close.
- Non-rigid organic shapes: bend, twist, squash and stretch, travelling waves and ripples.
- Sticking cases: legs together, arms against the torso, folded wings, which separate in motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from render.io.mesh import MeshSequence, Normalization, vertex_normals

CREATURE_FAMILIES = ("quadruped", "biped", "serpent", "winged", "hexapod")
ORGANIC_FAMILIES = ("blob", "ellipsoid", "tentacle", "torus")
STICKING_FAMILIES = ("legs_together", "arms_against_torso", "folded_wings")
CREATURE_MOTIONS = ("walk", "swing", "flap", "random", "gallop")
ORGANIC_MOTIONS = ("bend", "twist", "squash", "wave", "ripple")
HELD_OUT_SHAPES = ("hexapod", "torus")
"""Shape families that only the benchmark uses."""
HELD_OUT_MOTIONS = ("gallop", "ripple")
"""Motion families that only the benchmark uses."""
TEXTURES = ("parts", "stripes", "checker", "noise")
MIN_RADIUS = 0.02
"""Thinnest limb (skeleton units, the creature being about 1 long): thinner ones alias in marching cubes."""


@dataclass(frozen=True)
class AssetConfig:
    seed: int
    """Everything random about the asset follows from this."""
    family: str = "quadruped"
    """A creature, organic or sticking family (see the module constants)."""
    motion: str = "walk"
    """A creature motion (walk, swing, flap, random, gallop) or organic one (bend, twist, squash, wave, ripple)."""
    frames: int = 48
    """Number of frames, frame 0 being the rest pose."""
    fps: float = 24.0
    """Frame rate."""
    resolution: int = 72
    """Marching-cubes grid cells along the longest side (creatures) or subdivision detail (organic)."""
    texture: str = "parts"
    """Appearance: per-part colours, stripes, checker or noise (modulating the part colours)."""
    amplitude: float = 1.0
    """Scale of every motion amplitude."""
    yaw_deg: float = 0.0
    """Turn of the whole asset about +Y before normalising (0: it faces the input camera at +Z)."""

    def __post_init__(self):
        if self.family not in CREATURE_FAMILIES + ORGANIC_FAMILIES + STICKING_FAMILIES:
            raise ValueError(f"unknown family {self.family!r}")
        motions = ORGANIC_MOTIONS if self.family in ORGANIC_FAMILIES else CREATURE_MOTIONS
        if self.motion not in motions:
            raise ValueError(f"motion {self.motion!r} does not suit family {self.family!r}; use one of {motions}")
        if not 1 <= self.frames <= 5000:
            raise ValueError("frames must lie in [1, 5000]")
        if self.texture not in TEXTURES:
            raise ValueError(f"unknown texture {self.texture!r}")


@dataclass
class ProceduralAsset:
    """A generated asset. ``sequence`` is normalised by its frame 0; ``parts`` [V] labels each vertex's part
    (its dominant bone for creatures); ``stuck`` [V] marks the parts that touch in the rest pose (sticking
    families), else all False."""

    config: AssetConfig
    sequence: MeshSequence
    parts: np.ndarray
    stuck: np.ndarray
    part_names: list[str] = field(default_factory=list)


# --- skeletons -----------------------------------------------------------------------------------

@dataclass
class Bone:
    parent: int
    head: np.ndarray
    tail: np.ndarray
    r_head: float
    r_tail: float
    part: str
    side: int = 0          # -1 left (-X), +1 right (+X), 0 centre
    chain: int = 0         # position along its limb (0 = attached to the body)
    group: int = 0         # limb index (front/back legs get phases by group)


class Skeleton:
    def __init__(self):
        self.bones: list[Bone] = []

    def add(self, parent, head, tail, r_head, r_tail, part, side=0, chain=0, group=0) -> int:
        r_head, r_tail = max(r_head, MIN_RADIUS), max(r_tail, MIN_RADIUS)
        self.bones.append(Bone(parent, np.asarray(head, float), np.asarray(tail, float), r_head, r_tail, part,
                               side, chain, group))
        return len(self.bones) - 1

    def limb(self, parent, start, direction, lengths, r0, r1, part, side=0, group=0) -> list[int]:
        ids, head = [], np.asarray(start, float)
        direction = np.asarray(direction, float)
        radii = np.linspace(r0, r1, len(lengths) + 1)
        for k, length in enumerate(lengths):
            d = direction[k] if direction.ndim == 2 else direction
            tail = head + length * d / np.linalg.norm(d)
            parent = self.add(parent, head, tail, radii[k], radii[k + 1], part, side, k, group)
            ids.append(parent)
            head = tail
        return ids

    def children(self, j: int) -> list[int]:
        return [i for i, b in enumerate(self.bones) if b.parent == j]


def _creature_skeleton(family: str, rng: np.random.Generator) -> Skeleton:
    sk = Skeleton()
    u = rng.uniform
    if family in ("quadruped", "hexapod", "legs_together"):
        length = u(0.5, 0.8)
        segments = 3 if family == "hexapod" else int(rng.integers(2, 4))
        r = u(0.09, 0.14)
        zs = np.linspace(length / 2, -length / 2, segments + 1)
        torso = sk.limb(-1, [0, 0, zs[0]], [0, 0, -1], [length / segments] * segments, r, r * u(0.8, 1.0), "torso")
        attach = [torso[0], torso[-1]] if family != "hexapod" else [torso[0], torso[1], torso[2]]
        leg_len = u(0.25, 0.4)
        spread = r * (0.55 if family == "legs_together" else u(0.6, 0.9))
        segments_per_leg = 2 if family == "hexapod" else 3
        directions = [[0.08, -1, 0.1], [0, -1, -0.15], [0, -1, 0.05]][:segments_per_leg]
        for g, bone in enumerate(attach):
            z = sk.bones[bone].head[2] if g < len(attach) - 1 or family == "hexapod" else sk.bones[bone].tail[2]
            for side in (-1, 1):
                dirs = [[side * d[0], d[1], d[2]] for d in directions]
                sk.limb(bone, [side * spread, -0.3 * r, z], dirs, [leg_len / segments_per_leg] * segments_per_leg,
                        r * 0.45, r * 0.3, "leg", side, g)
        neck = sk.limb(torso[0], sk.bones[torso[0]].head, [0, u(0.6, 1.2), 1], [u(0.12, 0.22)], r * 0.6, r * 0.5, "neck")
        sk.limb(neck[-1], sk.bones[neck[-1]].tail, [0, u(-0.3, 0.3), 1], [u(0.12, 0.2)], r * 0.75, r * 0.4, "head")
        if rng.random() < 0.8 and len(sk.bones) < 18:
            n = int(rng.integers(1, 4))
            sk.limb(torso[-1], sk.bones[torso[-1]].tail, [0, u(-0.2, 0.6), -1], [u(0.08, 0.15)] * n,
                    r * 0.35, r * 0.12, "tail")
    elif family in ("biped", "arms_against_torso"):
        height = u(0.35, 0.5)
        r = u(0.08, 0.12)
        torso = sk.limb(-1, [0, 0, 0], [0, 1, 0], [height / 2] * 2, r, r * u(1.0, 1.3), "torso")
        gap = 0.5 * r if family != "arms_against_torso" else 0.0
        for side in (-1, 1):
            sk.limb(torso[0], [side * r * 0.6, 0, 0], [0, -1, 0], [u(0.2, 0.3)] * 2, r * 0.55, r * 0.35, "leg", side, 0)
            shoulder = sk.bones[torso[-1]].tail + [side * (r * 1.3 + gap), -0.05, 0]
            direction = [0, -1, 0] if family == "arms_against_torso" else [side * u(0.3, 1.0), -1, 0]
            sk.limb(torso[-1], shoulder, direction, [u(0.15, 0.22)] * 2, r * 0.4, r * 0.28, "arm", side, 1)
        sk.limb(torso[-1], sk.bones[torso[-1]].tail, [0, 1, u(-0.2, 0.3)], [u(0.06, 0.1), u(0.14, 0.2)],
                r * 0.5, r * 1.0, "head")
    elif family == "serpent":
        n = int(rng.integers(5, 12))
        r = u(0.05, 0.09)
        sk.limb(-1, [0, 0, 0.5], [0, 0, -1], [1.0 / n] * n, r * 1.2, r * 0.3, "body")
    elif family in ("winged", "folded_wings"):
        r = u(0.07, 0.1)
        torso = sk.limb(-1, [0, 0, 0.15], [0, 0, -1], [0.15, 0.15], r, r * 0.8, "torso")
        for side in (-1, 1):
            if family == "folded_wings":
                direction = [[side * 0.25, 0, -1], [side * 0.05, 0, -1]]
                start = sk.bones[torso[0]].head + [side * r * 1.25, 0.2 * r, 0]
            else:
                direction = [[side, u(0, 0.3), -0.2], [side, 0, -0.4]]
                start = sk.bones[torso[0]].head + [side * r * 0.8, 0.3 * r, 0]
            sk.limb(torso[0], start, direction, [u(0.18, 0.25), u(0.15, 0.22)], r * 0.45, r * 0.15, "wing", side, 0)
            sk.limb(torso[-1], [side * r * 0.4, -0.6 * r, sk.bones[torso[-1]].head[2]], [0, -1, 0.2], [0.08, 0.07],
                    r * 0.3, r * 0.2, "leg", side, 1)
        neck = sk.limb(torso[0], sk.bones[torso[0]].head, [0, 1, 0.6], [0.1], r * 0.6, r * 0.5, "neck")
        sk.limb(neck[-1], sk.bones[neck[-1]].tail, [0, 0, 1], [0.1], r * 0.7, r * 0.2, "head")
        sk.limb(torso[-1], sk.bones[torso[-1]].tail, [0, 0.2, -1], [0.12], r * 0.4, r * 0.1, "tail")
    else:
        raise ValueError(family)
    assert 2 <= len(sk.bones) <= 20, len(sk.bones)
    return sk


def _capsule_distances(points: np.ndarray, sk: Skeleton) -> np.ndarray:
    """Signed distance to each tapered capsule. Shape: points [N, 3] -> [N, B]."""
    out = np.empty((len(points), len(sk.bones)))
    for j, b in enumerate(sk.bones):
        seg = b.tail - b.head
        t = np.clip(((points - b.head) @ seg) / max(seg @ seg, 1e-12), 0.0, 1.0)
        closest = b.head + t[:, None] * seg
        out[:, j] = np.linalg.norm(points - closest, axis=1) - (b.r_head + t * (b.r_tail - b.r_head))
    return out


def _smin(a, b, k):
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def _skeleton_sdf(points: np.ndarray, sk: Skeleton, blend: float) -> np.ndarray:
    d = _capsule_distances(points, sk)
    out = d.min(axis=1)
    for j, b in enumerate(sk.bones):
        if b.parent >= 0:  # smooth only across shared joints: nearly touching parts stay apart
            out = np.minimum(out, _smin(d[:, j], d[:, b.parent], blend))
    return out


def _mesh_skeleton(sk: Skeleton, resolution: int, blend: float) -> tuple[np.ndarray, np.ndarray]:
    import igl

    heads = np.array([b.head for b in sk.bones] + [b.tail for b in sk.bones])
    rmax = max(max(b.r_head, b.r_tail) for b in sk.bones)
    lo, hi = heads.min(0) - rmax - 0.05, heads.max(0) + rmax + 0.05
    # at least ~1.2 cells across the thinnest limb's radius, whatever the requested resolution
    rmin = min(min(b.r_head, b.r_tail) for b in sk.bones)
    cell = min((hi - lo).max() / resolution, rmin / 1.2)
    n = np.ceil((hi - lo) / cell).astype(int) + 1
    xs, ys, zs = (lo[i] + cell * np.arange(n[i]) for i in range(3))
    gz, gy, gx = np.meshgrid(zs, ys, xs, indexing="ij")  # x fastest, as igl expects
    grid = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
    sdf = _skeleton_sdf(grid, sk, blend)
    v, f, _ = igl.marching_cubes(sdf, grid, int(n[0]), int(n[1]), int(n[2]), 0.0)
    v, f = clean_mesh(v, f)
    return v, f


def clean_mesh(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge duplicate vertices, drop degenerate faces and unreferenced vertices, keep the largest part."""
    import trimesh

    mesh = trimesh.Trimesh(v, f, process=False)
    mesh.merge_vertices(digits_vertex=6)  # marching cubes repeats vertices on grid corners at the level set
    tri = mesh.vertices[mesh.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    mesh.update_faces(area > 1e-10 * max(area.max(), 1e-30))
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        mesh = max(parts, key=lambda m: len(m.faces))
    mesh.remove_unreferenced_vertices()
    # marching cubes winds faces inward for an SDF negative inside; glTF wants counter-clockwise outside
    if mesh.volume < 0:
        mesh.invert()
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def _skin_weights(v: np.ndarray, sk: Skeleton, tau: float) -> np.ndarray:
    d = _capsule_distances(v, sk)
    winner = d.argmin(axis=1)
    weights = np.zeros_like(d)
    for j in range(len(sk.bones)):
        rows = winner == j
        if not rows.any():
            continue
        family = [j] + sk.children(j) + ([sk.bones[j].parent] if sk.bones[j].parent >= 0 else [])
        local = d[np.ix_(rows, family)]
        w = np.exp(-(local - local.min(axis=1, keepdims=True)) / tau)
        weights[np.ix_(rows, family)] = w
    return weights / weights.sum(axis=1, keepdims=True)


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def _zeroed(t, freq, phase):
    """A sinusoid that is zero at t = 0 (frame 0 is the rest pose)."""
    return math.sin(2 * math.pi * freq * t + phase) - math.sin(phase)


def _joint_rotations(sk: Skeleton, motion: str, t: float, params: dict) -> list[np.ndarray]:
    X, Y, Z = np.eye(3)
    a, f = params["amplitude"], params["freq"]
    rots = []
    for j, b in enumerate(sk.bones):
        angle_x = angle_y = angle_z = 0.0
        if motion in ("walk", "gallop") and b.part in ("leg", "arm"):
            if motion == "walk":
                phase = math.pi * ((b.side > 0) ^ (b.group % 2))
            else:
                phase = 0.9 * b.group + 0.25 * (b.side > 0)
            swing = 0.5 * a * _zeroed(t, f, phase)
            angle_x = swing if b.chain == 0 else 0.3 * a * (1 - math.cos(2 * math.pi * f * t)) * (1 if b.part == "leg" else -1)
            if b.part == "arm" and b.chain == 0:
                angle_z = b.side * 0.35 * a * (1 - math.cos(2 * math.pi * f * t)) * params["abduct"]
        elif motion in ("walk", "gallop") and b.part in ("tail", "neck", "torso"):
            angle_y = 0.15 * a * _zeroed(t, f, 0.7 * b.chain)
            if motion == "gallop" and b.part == "torso":
                angle_x = 0.12 * a * _zeroed(t, f, 0.0)
        elif motion == "swing" and b.part in ("tail", "neck", "body", "arm", "head", "leg"):
            lag = 0.8 * b.chain
            angle_y = 0.45 * a * _zeroed(t, f, -lag) * (1.0 if b.part != "leg" else 0.3)
            if b.part == "arm":
                angle_z = b.side * 0.4 * a * (1 - math.cos(2 * math.pi * f * t))
        elif motion == "flap" and b.part in ("wing", "arm"):
            angle_z = -b.side * 0.8 * a * _zeroed(t, f, 0.0) * (1.0 if b.chain == 0 else 0.5)
            if params["unfold"]:
                angle_y = -b.side * 0.6 * a * (1 - math.cos(2 * math.pi * 0.5 * f * t)) * (b.chain == 0)
        elif motion == "flap" and b.part in ("tail", "neck", "leg"):
            angle_x = 0.15 * a * _zeroed(t, f, 1.0)
        elif motion == "random":
            for k, axis_weight in enumerate(params["random"][j]):
                amp, freq, phase = axis_weight
                val = a * amp * _zeroed(t, freq, phase)
                if k == 0:
                    angle_x = val
                elif k == 1:
                    angle_y = val
                else:
                    angle_z = val
        rots.append(_axis_angle(Z, angle_z) @ _axis_angle(Y, angle_y) @ _axis_angle(X, angle_x))
    return rots


def _pose_creature(v: np.ndarray, weights: np.ndarray, sk: Skeleton, motion: str, t: float, params: dict) -> np.ndarray:
    rots = _joint_rotations(sk, motion, t, params)
    world = []
    for j, b in enumerate(sk.bones):
        local = np.eye(4)
        local[:3, :3] = rots[j]
        local[:3, 3] = b.head - rots[j] @ b.head  # rotate about the joint
        world.append(local if b.parent < 0 else world[b.parent] @ local)
    root = np.eye(4)
    a, f = params["amplitude"], params["freq"]
    root[:3, :3] = _axis_angle(np.array([0, 1.0, 0]), params["yaw"] * a * _zeroed(t, 0.5 * f, 0.0))
    root[:3, 3] = [params["drift"][0] * a * math.sin(2 * math.pi * 0.25 * f * t),
                   0.03 * a * abs(math.sin(2 * math.pi * f * t)),
                   params["drift"][1] * a * math.sin(2 * math.pi * 0.25 * f * t)]
    mats = np.stack([root @ w for w in world])  # [B, 4, 4]
    blended = np.einsum("vb,bij->vij", weights, mats)
    return np.einsum("vij,vj->vi", blended[:, :3, :3], v) + blended[:, :3, 3]


# --- organic shapes ------------------------------------------------------------------------------

def _organic_rest(family: str, rng: np.random.Generator, detail: int) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    level = int(np.clip(round(detail / 24), 3, 5))
    if family == "torus":
        mesh = trimesh.creation.torus(0.35, rng.uniform(0.08, 0.15), major_sections=8 * level * 2,
                                      minor_sections=4 * level * 2)
        v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
        v = v[:, [0, 2, 1]]  # ring in the XY plane, facing the camera
        f = f[:, [0, 2, 1]]
        return v, f
    mesh = trimesh.creation.icosphere(level)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if family == "ellipsoid":
        v = v * rng.uniform([0.25, 0.4, 0.2], [0.35, 0.6, 0.3])
    elif family == "tentacle":
        v = v * [0.12, 0.55, 0.12]
        v[:, 0] *= 1 + 0.8 * (0.55 - v[:, 1]) / 1.1
        v[:, 2] *= 1 + 0.8 * (0.55 - v[:, 1]) / 1.1
    else:  # blob: low-frequency bumps
        bumps = np.zeros(len(v))
        for _ in range(4):
            direction = rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            bumps += rng.uniform(0.05, 0.15) * np.exp(-((v @ direction - 1) ** 2) / 0.3)
        v = v * (0.35 + bumps)[:, None]
    return v, f


def _pose_organic(v: np.ndarray, normals: np.ndarray, motion: str, t: float, params: dict) -> np.ndarray:
    a, f = params["amplitude"], params["freq"]
    axis = params["axis"]            # the long axis (index)
    side = (axis + 1) % 3
    s = v[:, axis]
    out = v.copy()
    if motion == "bend":
        kappa = 1.5 * a * _zeroed(t, f, 0.0)
        if abs(kappa) > 1e-6:
            theta = kappa * s
            r = 1.0 / kappa - v[:, side]
            out[:, axis] = r * np.sin(theta)
            out[:, side] = 1.0 / kappa - r * np.cos(theta)
    elif motion == "twist":
        angle = 2.0 * a * _zeroed(t, f, 0.0) * s
        o1, o2 = (axis + 1) % 3, (axis + 2) % 3
        c, si = np.cos(angle), np.sin(angle)
        out[:, o1] = c * v[:, o1] - si * v[:, o2]
        out[:, o2] = si * v[:, o1] + c * v[:, o2]
    elif motion == "squash":
        stretch = 1.0 + 0.35 * a * _zeroed(t, f, 0.0)
        out = v / math.sqrt(stretch)
        out[:, axis] = v[:, axis] * stretch
    elif motion == "wave":
        k = params["wave_k"]
        phase = k * (v @ params["wave_dir"])
        w = np.sin(phase - 2 * math.pi * f * t) - np.sin(phase)
        out = v + 0.05 * a * w[:, None] * normals
    elif motion == "ripple":
        r = np.linalg.norm(v - params["ripple_center"], axis=1)
        w = np.sin(14 * r - 2 * math.pi * f * t) - np.sin(14 * r)
        out = v + 0.04 * a * w[:, None] * normals * np.exp(-2 * r)[:, None]
    return out


# --- appearance ----------------------------------------------------------------------------------

def _hsv(h, s, v):
    i = np.floor(h * 6).astype(int) % 6
    f = h * 6 - np.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    table = np.stack([np.stack([v, t, p], -1), np.stack([q, v, p], -1), np.stack([p, v, t], -1),
                      np.stack([p, q, v], -1), np.stack([t, p, v], -1), np.stack([v, p, q], -1)], 0)
    return table[i, np.arange(len(i))]


def _colors(v: np.ndarray, parts: np.ndarray, texture: str, rng: np.random.Generator) -> np.ndarray:
    n_parts = int(parts.max()) + 1
    hues = rng.uniform(0, 1, n_parts)
    base = _hsv(hues[parts], np.full(len(v), rng.uniform(0.4, 0.9)), np.full(len(v), rng.uniform(0.6, 1.0)))
    if texture == "stripes":
        d = rng.normal(size=3)
        pattern = 0.5 + 0.5 * np.sign(np.sin(v @ (d / np.linalg.norm(d)) * rng.uniform(15, 35)))
    elif texture == "checker":
        k = rng.uniform(6, 14)
        pattern = (np.floor(v[:, 0] * k) + np.floor(v[:, 1] * k) + np.floor(v[:, 2] * k)) % 2
    elif texture == "noise":
        pattern = np.zeros(len(v))
        for _ in range(5):
            d = rng.normal(size=3) * rng.uniform(4, 12)
            pattern += np.sin(v @ d + rng.uniform(0, 6.3))
        pattern = 0.5 + 0.5 * np.tanh(pattern)
    else:
        return np.clip(base, 0.05, 1.0)
    dark = 0.35 + 0.65 * pattern
    return np.clip(base * dark[:, None], 0.05, 1.0)


# --- entry point ---------------------------------------------------------------------------------

def generate(config: AssetConfig) -> ProceduralAsset:
    """Build the asset that ``config`` describes (deterministic in ``config``)."""
    rng = np.random.default_rng([config.seed, zlib_hash(config.family), zlib_hash(config.motion)])
    params = {"amplitude": config.amplitude * rng.uniform(0.7, 1.2), "freq": rng.uniform(0.6, 1.4)}
    times = np.arange(config.frames) / config.fps
    sticking = config.family in STICKING_FAMILIES
    if config.family in ORGANIC_FAMILIES:
        v, f = _organic_rest(config.family, rng, config.resolution)
        extent = np.ptp(v, axis=0)
        params["axis"] = int(np.argmax(extent))
        d = rng.normal(size=3)
        params.update(wave_dir=d / np.linalg.norm(d), wave_k=rng.uniform(6, 14),
                      ripple_center=v[rng.integers(len(v))])
        normals = vertex_normals(v, f).astype(np.float64)
        frames = np.stack([_pose_organic(v, normals, config.motion, t, params) for t in times])
        parts = (v[:, params["axis"]] > np.median(v[:, params["axis"]])).astype(np.int64)
        names = ["lower", "upper"]
    else:
        sk = _creature_skeleton(config.family, rng)
        v, f = _mesh_skeleton(sk, config.resolution, blend=rng.uniform(0.03, 0.06))
        weights = _skin_weights(v, sk, tau=rng.uniform(0.015, 0.03))
        params.update(yaw=rng.uniform(0, 0.4), drift=rng.uniform(-0.08, 0.08, 2), abduct=float(sticking or rng.random() < 0.5),
                      unfold=sticking,
                      random=[[(rng.uniform(0.1, 0.5), rng.uniform(0.3, 1.5), rng.uniform(0, 6.3)) for _ in range(3)]
                              for _ in sk.bones])
        frames = np.stack([_pose_creature(v, weights, sk, config.motion, t, params) for t in times])
        parts = weights.argmax(axis=1)
        names = [f"{b.part}{'' if b.side == 0 else ('_L' if b.side < 0 else '_R')}{b.chain}" for b in sk.bones]
    if config.yaw_deg:
        turn = _axis_angle(np.array([0.0, 1.0, 0.0]), math.radians(config.yaw_deg))
        frames = frames @ turn.T
    normalization = Normalization.fit(frames[0])
    frames = normalization.apply(frames)
    colors = _colors(frames[0], parts, config.texture, rng)
    if sticking:
        part_kind = {"legs_together": "leg", "arms_against_torso": "arm", "folded_wings": "wing"}[config.family]
        stuck_bones = [j for j, n in enumerate(names) if n.startswith(part_kind)]
        stuck = np.isin(parts, stuck_bones)
    else:
        stuck = np.zeros(len(v), bool)
    sequence = MeshSequence(frames.astype(np.float32), f, config.fps, colors.astype(np.float32),
                            name=f"{config.family}-{config.motion}-{config.seed}")
    return ProceduralAsset(config, sequence, parts, stuck, names)


def zlib_hash(text: str) -> int:
    import zlib

    return zlib.crc32(text.encode())
