"""The default refinement against a variant on dev clips: the benchmark's held-out families with the seed plus 100
and the yaw plus 45 degrees (as ``pose_errors.py --set dev``; not benchmark cases, for checking a rule made on the
benchmark). Prints per clip the CD and unseen-view IoU of raw, the default and the variant, and the variant's start
report (docs/refinement.md, "The start's depth").

    .venv/bin/python tests/benchmarks/dev_refine.py --cases torus-bend,quadruped-gallop \\
        --overrides '{"start_depth": true}' [--out out/dev.json]

About 6 min per 32-frame clip (both refinements).
"""

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from feedforward import metrics
from refine import benchmark as B


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", required=True, help="comma-separated family-motion names of held-out configs")
    parser.add_argument("--overrides", required=True, help="the variant's RefineConfig overrides as JSON")
    parser.add_argument("--out", type=Path, help="write the rows as JSON")
    args = parser.parse_args()
    torch.set_flush_denormal(True)
    overrides = json.loads(args.overrides)
    wanted = args.cases.split(",")
    rows = []
    for config, subsets in B.evaluation_configs():
        name = f"{config.family}-{config.motion}"
        if name not in wanted or not any(s.startswith("held_out") for s in subsets):
            continue
        c = replace(config, seed=config.seed + 100, yaw_deg=(config.yaw_deg + 45) % 360)
        case = B.procedural_case(c, subsets, 256)
        row = {"case": f"{name}-{c.seed}", "overrides": overrides,
               "raw": B.evaluate(case, np.asarray(B.raw_method(case), np.float32), 256, metrics.CHAMFER_SAMPLES)}
        for label, extra in (("default", {}), ("variant", overrides)):
            method = B.refine_method(extra)
            began = time.perf_counter()
            pred = np.asarray(method(case), np.float32)
            row[label] = {**B.evaluate(case, pred, 256, metrics.CHAMFER_SAMPLES), "seconds": time.perf_counter() - began,
                          "refine": method.last_info}
        rows.append(row)
        print(row["case"], " ".join(f"{k} cd {row[k]['cd']:.4f} iou_unseen {row[k]['iou_unseen']:.3f}"
                                    for k in ("raw", "default", "variant")),
              (row["variant"]["refine"] or {}).get("start"), flush=True)
        if args.out:
            args.out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
