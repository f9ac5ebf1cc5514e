"""Swung parts in the refinement's start: each frame's parts rotated in the image plane where the input views ask.

The network moves nearby parts together (vertex sticking), and the refinement's image terms hardly pull a limb
that should have swung far: the limb's true silhouette lies outside the basin of the gradients at the rendered
one's edges (docs/refinement.md, "Oracle runs"; "Swung parts in the start"). A search does not need the basin.
Before the first run, each frame of the start is searched part by part:

1. the parts: a tree over the deformation graph's nodes (the minimum spanning tree of their creased geodesic
   distances, :func:`refine.graph.edge_graph`, rooted at the node whose farthest node is nearest; a separate
   component hangs from the node of another nearest to it in space). Each node's
   subtree is a part, its vertices weighted by the share of their graph weights that the subtree's nodes hold
   (a soft part: a thigh turns with the leg, the body stays), kept when that weight is 1-35% of the mesh. A
   part turns about its joint: the mean of its half-weighted vertices (weights 0.25-0.75).
2. the search: for each part in turn, the rotations by :data:`ANGLES` about the first view's line of sight
   through its joint (in its image plane, where a silhouette sees a swing), each vertex by its weight times the angle. The
   rotation whose renders fit the frame best is kept where it lowers the frame's cost, then the next part
   starts from it. The cost of a render is 1 - soft IoU against the mask, plus :data:`COLOUR` times the mean
   absolute colour difference over the union of render and mask (the colours tell a near leg from a far one
   where the silhouettes of the two overlap), averaged over the views.

On the benchmark's stuck legs this is the first change that moved them: their refined trajectory error 0.0957 ->
0.0834 (raw 0.0960), the arms' 0.1798 -> 0.1399 (raw 0.1936). But the mean CD of twelve benchmark cases rises 4%
(the torus wave +14%, the folded wings +13%): swings that fit the one view are wrong in depth. An option
(``RefineConfig.start_swing``), not the default (docs/refinement.md, "Swung parts in the start").
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.sparse.csgraph import breadth_first_order, dijkstra, minimum_spanning_tree
from scipy.spatial.transform import Rotation

from render.camera import Camera

from .depth import soft_iou
from .graph import GraphWeights, edge_graph

ANGLES = np.radians([-40.0, -25.0, -10.0, 10.0, 25.0, 40.0])
"""The rotations tried for each part, radians (about the line of sight through its joint)."""
COLOUR = 0.5
"""Weight of the mean absolute colour difference (RGB summed, over the union of render and mask) in the cost."""
MIN_MASS, MAX_MASS = 0.01, 0.35
"""A part's summed vertex weight, as a share of the mesh's vertices: smaller is noise, larger is the body."""
SPP = 4
"""Samples per pixel of the search's renders."""
CHUNK = 64
"""Meshes per render call."""
MIN_GAIN = 0.002
"""Cost a rotation must save to be kept: above the renders' noise (on the tests' still mesh, against its own
renders at another sample count, no swing gained more than 0.0007)."""


@dataclass
class Part:
    """One part of :func:`kinematic_parts`: a node's subtree."""

    members: np.ndarray
    """[M] vertices with a weight above 1e-3."""
    weight: np.ndarray
    """[M] their weights in [0, 1]: the share of their graph weights held by the subtree's nodes."""
    joint: np.ndarray
    """Vertices whose mean is the joint it turns about."""


def kinematic_parts(rest: np.ndarray, faces: np.ndarray, graph: GraphWeights, crease: float = 0.0) -> list[Part]:
    """The parts (module docstring, 1) of the mesh ``rest`` [V, 3] with ``faces``, from its deformation ``graph``
    (the nodes and weights of :func:`refine.graph.graph_weights`); ``crease``: as the graph's distances."""
    rest = np.asarray(rest, np.float64)
    count = len(graph.nodes)
    if count < 2:
        return []
    distances = dijkstra(edge_graph(rest, faces, crease), directed=False, indices=graph.nodes)[:, graph.nodes]
    finite = np.isfinite(distances)
    # the root: in the component with the most nodes, the node whose farthest node there is nearest
    reach = np.where(finite, distances, -np.inf).max(1)
    root = int(np.lexsort((reach, -finite.sum(1)))[0])
    # separate components stay in one tree, each hanging from the node of another nearest to it in space
    apart = np.linalg.norm(rest[graph.nodes][:, None] - rest[graph.nodes][None], axis=-1)
    distances = np.where(finite, distances, 10.0 * (distances[finite].max() + 1.0) + apart)
    # a tiny constant: a zero distance (two nodes at one welded position) is still an edge of the tree
    tree = minimum_spanning_tree(distances + 1e-9 * (1.0 - np.eye(count)))
    order, parents = breadth_first_order(tree, root, directed=False)
    children: dict[int, list[int]] = {int(i): [] for i in order}
    for i in order[1:]:
        children[int(parents[i])].append(int(i))
    parts = []
    for i in order[1:]:
        inside = np.zeros(count, bool)
        stack = [int(i)]
        while stack:
            j = stack.pop()
            inside[j] = True
            stack += children[j]
        weight = (graph.weights * inside[graph.neighbors]).sum(1)
        if not MIN_MASS <= weight.sum() / len(rest) <= MAX_MASS:
            continue
        members = np.flatnonzero(weight > 1e-3)
        joint = np.flatnonzero((weight > 0.25) & (weight < 0.75))
        if len(joint) < 3:  # a hard boundary: the parent node
            joint = np.array([graph.nodes[parents[i]]])
        parts.append(Part(members, weight[members].astype(np.float64), joint))
    return parts


def swung(frame: np.ndarray, part: Part, angle: float, axis: np.ndarray) -> np.ndarray:
    """``frame`` [V, 3] with ``part`` turned by ``angle`` (radians) about ``axis`` (unit) through its joint, each
    vertex by its weight times the angle."""
    joint = frame[part.joint].mean(0)
    turns = Rotation.from_rotvec(np.outer(part.weight * angle, axis)).as_matrix()  # [M, 3, 3]
    out = np.array(frame, np.float64, copy=True)
    out[part.members] = np.einsum("mij,mj->mi", turns, out[part.members] - joint) + joint
    return out


def _costs(renderer, meshes: np.ndarray, frames: np.ndarray, cameras: list[Camera], videos: list[np.ndarray],
           masks: list[np.ndarray], seed: int, expand) -> np.ndarray:
    """The cost (module docstring, 2) of each of ``meshes`` [N, W, 3] against its frame ``frames`` [N] of every
    view. -> [N]."""
    costs = np.zeros(len(meshes))
    for start in range(0, len(meshes), CHUNK):
        chunk = expand(meshes[start:start + CHUNK]).astype(np.float32)
        at = frames[start:start + CHUNK]
        rgb, alpha = renderer.render_numpy(chunk, cameras, spp=SPP, seed=seed)  # [n, C, H, W, 3], [n, C, H, W]
        for c in range(len(cameras)):
            mask, video, a = masks[c][at], videos[c][at], alpha[:, c]
            union = np.maximum(a, mask)
            colour = (np.abs(rgb[:, c] - video).sum(-1) * union).sum((1, 2)) / np.maximum(union.sum((1, 2)), 1e-9)
            costs[start:start + len(chunk)] += ((1.0 - soft_iou(a, mask)) + COLOUR * colour) / len(cameras)
    return costs


def swing_start(renderer, frames: np.ndarray, parts: list[Part], cameras: list[Camera], videos: list[np.ndarray],
                masks: list[np.ndarray], ids: np.ndarray, seed: int = 0, expand=lambda x: x) -> tuple[np.ndarray, dict]:
    """``frames`` [T, W, 3] with the parts of the frames ``ids`` swung where the views ask (module docstring, 2),
    and a report. ``cameras``: one per view, at the size of its ``videos`` [T, H, W, 3] and ``masks`` [T, H, W];
    ``expand``: the welded vertices [..., W, 3] to the renderer's [..., V, 3]. Each frame is searched on its own;
    the frames' candidates for one part are rendered together."""
    began = time.perf_counter()
    ids = np.asarray(ids, np.int64)
    out = np.array(frames, np.float64, copy=True)
    turned = np.zeros(len(ids), np.int64)
    searched = parts if len(ids) else []  # nothing to search: no render at all
    best = _costs(renderer, out[ids], ids, cameras, videos, masks, seed, expand) if searched else None
    position = np.asarray(cameras[0].position, np.float64)
    for part in searched:
        candidates = []
        for t in ids:
            sight = out[t][part.joint].mean(0) - position  # turned in the first view's image plane
            axis = sight / max(float(np.linalg.norm(sight)), 1e-12)
            candidates += [swung(out[t], part, float(a), axis) for a in ANGLES]
        costs = _costs(renderer, np.stack(candidates), np.repeat(ids, len(ANGLES)), cameras, videos, masks, seed,
                       expand).reshape(len(ids), len(ANGLES))
        k = costs.argmin(1)
        for i, t in enumerate(ids):
            if costs[i, k[i]] < best[i] - MIN_GAIN:
                best[i], out[t] = costs[i, k[i]], candidates[i * len(ANGLES) + k[i]]
                turned[i] += 1
    report = {"parts": len(parts), "frames": int(len(ids)), "frames_moved": int((turned > 0).sum()),
              "swings": int(turned.sum()), "seconds": time.perf_counter() - began}
    return out.astype(np.float32), report
