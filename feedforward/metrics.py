"""The project's metrics, defined once (DESIGN.md, "Metrics") and used by training, benchmark and reports.

- Vertex trajectory error: mean per-vertex L2 distance to ground truth over all frames, and Rec MSE, the
  mean over frames and vertices of the squared L2 distance (Motion 3-to-4, supplementary Table 4), both
  in the [-0.5, 0.5] cube of the ground truth's frame 0.
- Chamfer distance and F-score with the Motion 3-to-4 protocol (after Shape2VecSet): meshes normalised to
  extent 2 ([-1, 1]) by the ground truth's frame 0, 50,000 seeded surface samples each, unsquared
  nearest-neighbour distances, CD = sum of the two directional means, F-score at threshold 0.02. Without
  the ground-truth mesh ("w/o mesh"), frame 0 is first aligned by similarity ICP and the transform is
  applied to every frame.
- Image metrics on views the input never saw: silhouette IoU, PSNR, and the perceptual distance of
  :mod:`regularizers.perceptual`.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from render.io.mesh import Normalization

from .surface import interpolate, sample_surface

CHAMFER_SAMPLES = 50_000
FSCORE_THRESHOLD = 0.02


def _check_pair(pred: np.ndarray, gt: np.ndarray) -> None:
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[-1] != 3:
        raise ValueError(f"prediction and ground truth must share a [T, V, 3] shape, got {pred.shape} and {gt.shape}")


def trajectory_errors(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """``traj_l2`` and ``rec_mse`` in the ground truth's frame-0 [-0.5, 0.5] cube. Shape: [T, V, 3] each."""
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    _check_pair(pred, gt)
    norm = Normalization.fit(gt[0])
    squared = (((pred - gt) * norm.scale) ** 2).sum(axis=-1)
    return {"traj_l2": float(np.sqrt(squared).mean()), "rec_mse": float(squared.mean())}


def edge_length_distortion(rest: np.ndarray, deformed: np.ndarray, faces: np.ndarray) -> float:
    """Mean relative edge-length change | |e'| / |e| - 1 | over all mesh edges and frames (0: every edge
    keeps its rest length). Shape: rest [V, 3], deformed [T, V, 3]."""
    from regularizers.arap import mesh_edges

    e = mesh_edges(faces)
    rest_len = np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=-1)
    def_len = np.linalg.norm(deformed[:, e[:, 0]] - deformed[:, e[:, 1]], axis=-1)
    ok = rest_len > 1e-12
    return float(np.abs(def_len[:, ok] / rest_len[ok] - 1).mean())


def sample_points(vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Area-weighted uniform surface samples. Shape: [V, 3], [F, 3] -> [count, 3]."""
    face_ids, bary = sample_surface(vertices, faces, count, rng)
    return interpolate(np.asarray(vertices, np.float64), faces, face_ids, bary)


def chamfer_fscore(a: np.ndarray, b: np.ndarray, threshold: float = FSCORE_THRESHOLD) -> tuple[float, float]:
    """(CD, F-score) of two point sets: CD = mean_a min_b |a-b| + mean_b min_a |a-b| (unsquared);
    F = 2PR / (P + R) with precision P of ``a`` against ``b`` and recall R of ``b`` against ``a`` (0 if both 0)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if len(a) == 0 or len(b) == 0:
        raise ValueError("chamfer_fscore needs two non-empty point sets")
    d_ab = cKDTree(b).query(a, workers=-1)[0]
    d_ba = cKDTree(a).query(b, workers=-1)[0]
    precision, recall = float((d_ab < threshold).mean()), float((d_ba < threshold).mean())
    fscore = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    return float(d_ab.mean() + d_ba.mean()), fscore


def similarity_icp(source: np.ndarray, target: np.ndarray, iterations: int = 30) -> tuple[float, np.ndarray, np.ndarray]:
    """Scale s, rotation R, translation t minimising |s R source + t - target| over nearest neighbours
    (Umeyama's closed form per iteration). Shape: [N, 3], [M, 3]."""
    src, tgt = np.asarray(source, np.float64), np.asarray(target, np.float64)
    tree = cKDTree(tgt)
    s, rot, t = 1.0, np.eye(3), tgt.mean(0) - src.mean(0)
    for _ in range(iterations):
        moved = s * src @ rot.T + t
        match = tgt[tree.query(moved, workers=-1)[1]]
        mu_s, mu_t = src.mean(0), match.mean(0)
        xs, xt = src - mu_s, match - mu_t
        u, sig, vt = np.linalg.svd(xt.T @ xs / len(src))
        d = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])  # no reflections
        rot = u @ d @ vt
        s = float(np.trace(np.diag(sig) @ d) / (xs ** 2).sum(axis=1).mean())
        t = mu_t - s * rot @ mu_s
    return s, rot, t


def sequence_chamfer(pred: np.ndarray, pred_faces: np.ndarray, gt: np.ndarray, gt_faces: np.ndarray,
                     samples: int = CHAMFER_SAMPLES, seed: int = 0, align: bool = False,
                     frames: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per-frame CD and F-score of two sequences ([T, V, 3] each; vertex counts may differ).

    ``align``: similarity-ICP frame 0 of ``pred`` onto ``gt`` first ("w/o mesh"). ``frames``: evaluate a
    subset of frame indices (default all).
    """
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if len(pred) != len(gt):
        raise ValueError(f"sequences differ in length: {len(pred)} and {len(gt)}")
    norm = Normalization.fit(gt[0])
    to_unit = lambda x: (x - np.asarray(norm.center)) * (2.0 * norm.scale)  # extent 2: [-1, 1]
    frames = np.arange(len(gt)) if frames is None else np.asarray(frames)
    rng = np.random.default_rng(seed)
    transform = None
    if align:
        a0 = sample_points(to_unit(pred[0]), pred_faces, min(samples, 10_000), rng)
        b0 = sample_points(to_unit(gt[0]), gt_faces, min(samples, 10_000), rng)
        transform = similarity_icp(a0, b0)
    cds, fs = [], []
    for t in frames:
        p = to_unit(pred[t])
        if transform is not None:
            s, rot, tr = transform
            p = s * p @ rot.T + tr
        a = sample_points(p, pred_faces, samples, np.random.default_rng([seed, int(t), 0]))
        b = sample_points(to_unit(gt[t]), gt_faces, samples, np.random.default_rng([seed, int(t), 1]))
        cd, f = chamfer_fscore(a, b)
        cds.append(cd)
        fs.append(f)
    return {"cd": np.asarray(cds), "fscore": np.asarray(fs), "frames": frames}


def silhouette_iou(pred: torch.Tensor | np.ndarray, gt: torch.Tensor | np.ndarray, threshold: float = 0.5) -> float:
    """Intersection over union of masks thresholded at ``threshold``; 1.0 when both are empty."""
    p = np.asarray(pred) > threshold
    g = np.asarray(gt) > threshold
    union = np.logical_or(p, g).sum()
    return 1.0 if union == 0 else float(np.logical_and(p, g).sum() / union)


def psnr(pred: torch.Tensor | np.ndarray, gt: torch.Tensor | np.ndarray, max_db: float = 100.0) -> float:
    """Peak signal-to-noise ratio of images in [0, 1] over all pixels and channels, capped at ``max_db``."""
    mse = float(np.mean((np.asarray(pred, np.float64) - np.asarray(gt, np.float64)) ** 2))
    return max_db if mse <= 10 ** (-max_db / 10) else float(-10 * np.log10(mse))


def perceptual(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean perceptual distance of images [..., H, W, 3] in [0, 1] (regularizers.perceptual default)."""
    from regularizers.perceptual import perceptual_distance

    x = torch.as_tensor(np.asarray(pred, np.float32)).reshape(-1, *np.shape(pred)[-3:]).permute(0, 3, 1, 2)
    y = torch.as_tensor(np.asarray(gt, np.float32)).reshape(-1, *np.shape(gt)[-3:]).permute(0, 3, 1, 2)
    with torch.no_grad():
        return float(perceptual_distance(x, y).mean())
