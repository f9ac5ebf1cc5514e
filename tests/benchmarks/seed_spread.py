"""The default refinement of benchmark cases with several seeds: how far its result depends on the seed
(docs/refinement.md, "Escalation attempts").

    .venv/bin/python tests/benchmarks/seed_spread.py --cases Parrot --seeds 1,2,3 --out out/seeds.json \
        [--overrides '{"escalate_trial_slack": 1.0}']

Prints one line per case and seed: CD, unseen-view IoU, edge distortion, seconds, and per refinement
stage the input-view IoU, whether it was kept and the trial-check IoU. About 3 min per seed on Parrot.
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from feedforward import metrics
from refine import benchmark as B


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", required=True, help="comma-separated case name parts (as mesh4d-benchmark)")
    parser.add_argument("--seeds", default="0,1,2", help="comma-separated RefineConfig seeds")
    parser.add_argument("--overrides", default="{}", help="RefineConfig overrides as JSON")
    parser.add_argument("--out", type=Path, help="write the rows as JSON")
    args = parser.parse_args()
    torch.set_flush_denormal(True)
    overrides = json.loads(args.overrides)
    rows = []
    for name, build in B.cases(256, B.DEFAULT_ASSETS_DIR, only=args.cases.split(",")):
        case = build()
        for seed in (int(s) for s in args.seeds.split(",")):
            method = B.refine_method({**overrides, "seed": seed})
            start = time.perf_counter()
            pred = np.asarray(method(case), np.float32)
            seconds = time.perf_counter() - start
            m = B.evaluate(case, pred, 256, metrics.CHAMFER_SAMPLES)
            rows.append({"asset": case.name, "seed": seed, "extra": overrides, "seconds": seconds, "metrics": m,
                         "refine": method.last_info})
            stages = [(round(s["input_iou"], 3), s["kept"], s.get("trial", {}).get("input_iou"))
                      for s in (method.last_info or {}).get("stages", [])]
            print(name, seed, f"cd {m['cd']:.4f} iou_unseen {m['iou_unseen']:.3f} edge {m['edge_distortion']:.3f}"
                  f" s {seconds:.0f}", stages, flush=True)
            if args.out:
                args.out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
