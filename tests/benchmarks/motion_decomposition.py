"""How much of the static baseline's error is per-frame rigid motion (docs/network.md, "What the network
had to learn"), and how much of the translation the foreground moments explain linearly.

On the training run's validation windows (the 16 validation clips, one fixed 12-frame window each, as
``feedforward.train.validate``): Rec MSE of the rest pose moved by the best per-frame translation and the
best per-frame rigid motion (Procrustes), fitted to the ground truth; and of the rest pose moved by a
translation regressed linearly on ``moment_features`` (least squares on windows of training clips). Also
prints the spread of the moment features on those training windows (``MOMENT_SCALE``).

    .venv/bin/python tests/benchmarks/motion_decomposition.py --cache out/cache --clip-size 96
"""

import argparse

import numpy as np
import torch

from feedforward.data.clips import ClipCache, ClipConfig, WindowDataset, training_config
from feedforward.model import moment_features
from feedforward.train import VALIDATION_SEED_OFFSET
from regularizers.arap import rotation_from_covariance


def rigid(ref: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``ref`` moved by the rotation and translation that best fit ``target`` (the ARAP regulariser's
    Procrustes). [N, 3] each."""
    a, b = ref - ref.mean(0), target - target.mean(0)
    rot = rotation_from_covariance(torch.from_numpy((a.T @ b).astype(np.float64)), 1e-12).numpy()
    return a @ rot.T + target.mean(0)


def rec(pred: np.ndarray, gt: np.ndarray) -> float:
    return float(((pred - gt) ** 2).sum(-1).mean())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cache", default="out/cache")
    p.add_argument("--clip-size", type=int, default=96)
    p.add_argument("--validation-clips", type=int, default=16)
    p.add_argument("--training-clips", type=int, default=240, help="regression on every third of these")
    args = p.parse_args()
    cache = ClipCache(args.cache, ClipConfig(size=args.clip_size, views=1))

    train = WindowDataset([cache.get(training_config(i)) for i in range(0, args.training_clips, 3)],
                          points=512, length=12, seed=1)
    feats, shifts = [], []
    for i in range(len(train)):
        s = train[i]
        feats.append(moment_features(s.video[None])[0, 1:].numpy())
        pts = s.points.numpy()
        shifts.append((pts.mean(1) - pts[0].mean(0))[1:])
    feats, shifts = np.concatenate(feats), np.concatenate(shifts)
    design = np.c_[feats, np.ones(len(feats))]
    weights = np.linalg.lstsq(design, shifts, rcond=None)[0]
    np.set_printoptions(precision=4, suppress=True)
    print(f"moment feature spread on {len(train)} training windows: {feats.std(0)}")
    print(f"translation R^2 of the linear fit (x, y, z): {1 - ((design @ weights - shifts) ** 2).mean(0) / shifts.var(0)}")

    val = WindowDataset([cache.get(training_config(i, offset=VALIDATION_SEED_OFFSET))
                         for i in range(args.validation_clips)], points=512, length=12, seed=12345)
    errors = {"static": [], "translation": [], "rigid": [], "moments_linear": []}
    for i in range(len(val)):
        s = val[i]
        pts = s.points.numpy()
        ref = pts[0]
        errors["static"].append(rec(np.broadcast_to(ref, pts.shape), pts))
        errors["translation"].append(rec(ref[None] + (pts.mean(1) - ref.mean(0))[:, None], pts))
        errors["rigid"].append(rec(np.stack([rigid(ref, q) for q in pts]), pts))
        with torch.no_grad():
            f = moment_features(s.video[None])[0].numpy()
        shift = np.c_[f, np.ones(len(f))] @ weights
        shift[0] = 0
        errors["moments_linear"].append(rec(ref[None] + shift[:, None], pts))
    static = np.mean(errors["static"])
    for name, values in errors.items():
        print(f"{name:15s} validation Rec MSE {np.mean(values):.5f} ({100 * np.mean(values) / static:.0f}% of static)")


if __name__ == "__main__":
    main()
