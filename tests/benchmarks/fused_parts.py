"""How the sticking cases' meshes join their stuck parts to the body, and how much of a stuck part's graph
weight comes from nodes off it (docs/refinement.md, "Parts fused where they touch").

    .venv/bin/python tests/benchmarks/fused_parts.py [--creases 0,5,10,20] [--cases arms,legs,wings]

Per case: the mesh edges between a stuck-part vertex and another vertex, their extent (per axis) against
the stuck part's own, and per ``crease`` value the mean weight a stuck vertex takes from nodes off its
part (the refiner's graph: 32 nodes, 4 per vertex). Under a minute.
"""

import argparse

import numpy as np

from refine import benchmark as B
from refine.graph import graph_weights
from regularizers.arap import mesh_edges


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", default="arms_against,legs_together,folded_wings")
    parser.add_argument("--creases", default="0,5,10,20")
    parser.add_argument("--nodes", type=int, default=32)
    args = parser.parse_args()
    creases = [float(c) for c in args.creases.split(",")]
    for name, build in B.cases(256, None, only=args.cases.split(",")):
        case = build()
        v, f, stuck = case.gt.vertices[0].astype(np.float64), case.gt.faces, case.stuck
        if not stuck.any():
            print(name, "has no stuck part")
            continue
        e = mesh_edges(f)
        joined = e[stuck[e[:, 0]] != stuck[e[:, 1]]]
        ends = np.unique(joined)
        print(f"{name}: {len(joined)} edges join the stuck part to the rest; extent of their ends "
              f"{np.round(np.ptp(v[ends], axis=0), 3).tolist()} against the stuck part's "
              f"{np.round(np.ptp(v[stuck], axis=0), 3).tolist()} (x, y, z)")
        for crease in creases:
            w = graph_weights(v, f, args.nodes, 4, crease=crease)
            off = (w.weights * (stuck[w.nodes][w.neighbors] != stuck[:, None])).sum(1)
            print(f"  crease {crease:g}: a stuck vertex takes {off[stuck].mean():.3f} of its weight from nodes off "
                  f"its part ({len(w.nodes)} nodes)")


if __name__ == "__main__":
    main()
