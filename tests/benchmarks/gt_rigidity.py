"""How rigid is the ground truth of each benchmark case? Its ARAP energy against the rest pose (the
refinement's regulariser: cotangent weights, plain and robust; frames 1..T-1) and its mean edge-length
distortion (over all frames, frame 0 included, like the benchmark's edge metric). The ARAP energy is
taken on the welded surface, as the refinement takes it (render.io.mesh.weld: the real assets' files
split every vertex at seams).

    python tests/benchmarks/gt_rigidity.py [--cases NAME,...] [--json OUT]

No refinement; about a minute per case on 2 cores (building the case renders its video). Figures in
docs/refinement.md, "How rigid is the truth?"."""

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from feedforward.metrics import edge_length_distortion
from refine.benchmark import DEFAULT_ASSETS_DIR, cases
from regularizers.arap import ARAPLoss
from render.io.mesh import weld

ROBUST = (0.02, 0.1)


def rigidity(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Shape: vertices [T, V, 3] (frame 0 the rest pose) -> GT ARAP (plain and robust) and edge distortion."""
    row = {"edge_distortion": float(edge_length_distortion(vertices[0], vertices, faces))}
    welded = weld(vertices[0], faces)
    vertices = vertices[:, welded.first]
    rest, frames = vertices[0], torch.as_tensor(vertices[1:])
    with torch.no_grad():
        for c in (0.0,) + ROBUST:
            row["arap" if c == 0 else f"arap_robust_{c:g}"] = float(ARAPLoss(rest, welded.faces, robust=c)(frames))
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", default=None, help="comma-separated substrings of case names (default: all)")
    parser.add_argument("--json", default=None, help="also write the rows here")
    args = parser.parse_args()
    rows = []
    print("| case | GT ARAP | " + " | ".join(f"robust c = {c:g}" for c in ROBUST) + " | GT edge distortion |")
    print("|---|---|" + "---|" * len(ROBUST) + "---|")
    for _, build in cases(256, DEFAULT_ASSETS_DIR, only=args.cases.split(",") if args.cases else None):
        case = build()
        row = {"asset": case.name, **rigidity(np.asarray(case.gt.vertices, np.float32), case.gt.faces)}
        rows.append(row)
        robust = " | ".join(f"{row[f'arap_robust_{c:g}']:.4f}" for c in ROBUST)
        print(f"| {row['asset']} | {row['arap']:.4f} | {robust} | {row['edge_distortion']:.3f} |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
