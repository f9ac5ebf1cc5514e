"""Raw against refined on the benchmark: the per-asset table and the aggregates of docs/refinement.md.

Reads the ``summary.json`` of ``mesh4d-benchmark`` runs (any number; later files win for the same asset
and method) and prints markdown. ``--static`` adds the static baseline's CD column from its summary.

    .venv/bin/python tests/benchmarks/refine_table.py out/benchmark-refined/summary.json \\
        --static docs/benchmark/static_summary.json [--base raw --method refined]
"""

import argparse
import json
from pathlib import Path

import numpy as np


def load(paths: list[Path]) -> dict[tuple[str, str], dict]:
    rows = {}
    for path in paths:
        for row in json.loads(path.read_text())["rows"]:
            rows[(row["asset"], row["method"])] = row
    return rows


def _pct(new: float, old: float) -> str:
    return f"{100 * (new - old) / old:+.0f}%"


def _stages(info: dict | None) -> str:
    stages = (info or {}).get("stages") or []
    if len(stages) < 2:
        return f"{stages[0]['input_iou']:.3f}, none" if stages else "-"
    parts = []
    for stage in stages[1:]:  # one per attempt (RefineConfig.escalate_attempts)
        if stage.get("stopped_at_trial"):
            parts.append(f"{stage['input_iou']:.3f} at step {stage['trial']['steps']}, stopped")
        else:
            parts.append(f"{stage['input_iou']:.3f}, {'kept' if stage['kept'] else 'not kept'}")
    return f"{stages[0]['input_iou']:.3f} -> " + "; ".join(parts)


def table(rows: dict, base: str, method: str, static: dict | None) -> str:
    assets = [a for a, m in rows if m == method and (a, base) in rows]
    head = ["asset", "subsets", "frames", "static CD", f"{base} CD", f"{method} CD", "CD change",
            f"{base} IoU (unseen)", f"{method} IoU (unseen)", f"{base} edge", f"{method} edge",
            f"{base} Rec MSE", f"{method} Rec MSE", f"{base} stuck L2", f"{method} stuck L2", "refine s"]
    escalated = any(rows[(a, method)].get("refine") for a in assets)
    if escalated:
        head.append("escalation: input IoU first -> second run")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    worse, cd_b, cd_m, iou_b, iou_m, edge_m, stuck = [], [], [], [], [], [], []
    for asset in assets:
        b, m = rows[(asset, base)], rows[(asset, method)]
        mb, mm = b["metrics"], m["metrics"]
        s = static.get(asset) if static else None
        stuck_b, stuck_m = mb.get("stuck_traj_l2"), mm.get("stuck_traj_l2")
        if stuck_b is not None:
            stuck.append((asset, stuck_b, stuck_m))
        if mm["cd"] > mb["cd"] or mm["iou_unseen"] < mb["iou_unseen"]:
            worse.append(asset)
        cd_b.append(mb["cd"]), cd_m.append(mm["cd"]), iou_b.append(mb["iou_unseen"]), iou_m.append(mm["iou_unseen"])
        edge_m.append(mm["edge_distortion"])
        cells = [asset, ", ".join(m["subsets"]), str(m["frames"]), f"{s:.4f}" if s is not None else "-",
                 f"{mb['cd']:.4f}", f"{mm['cd']:.4f}", _pct(mm["cd"], mb["cd"]),
                 f"{mb['iou_unseen']:.3f}", f"{mm['iou_unseen']:.3f}", f"{mb['edge_distortion']:.3f}",
                 f"{mm['edge_distortion']:.3f}", f"{mb['rec_mse']:.4f}", f"{mm['rec_mse']:.4f}",
                 f"{stuck_b:.4f}" if stuck_b is not None else "-", f"{stuck_m:.4f}" if stuck_m is not None else "-",
                 f"{m['method_seconds']:.0f}"]
        if escalated:
            cells.append(_stages(m.get("refine")))
        lines.append("| " + " | ".join(cells) + " |")
    n = len(assets)
    agg = ["", f"| aggregate ({n} cases) | {base} | {method} |", "|---|---|---|",
           f"| mean CD | {np.mean(cd_b):.4f} | {np.mean(cd_m):.4f} ({_pct(np.mean(cd_m), np.mean(cd_b))}) |",
           f"| mean silhouette IoU on unseen views | {np.mean(iou_b):.3f} | {np.mean(iou_m):.3f} |",
           f"| cases where {method} is worse than {base} on CD or unseen IoU | | {len(worse)} of {n}: {', '.join(worse) or '-'} |",
           f"| mean / largest edge-length distortion | | {np.mean(edge_m):.3f} / {np.max(edge_m):.3f} |"]
    for asset, sb, sm in stuck:
        agg.append(f"| stuck-part trajectory L2, {asset} | {sb:.4f} | {sm:.4f} ({_pct(sm, sb)}) |")
    return "\n".join(lines + agg)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("summaries", nargs="+", type=Path)
    parser.add_argument("--static", type=Path, help="summary.json of a static-baseline run")
    parser.add_argument("--base", default="raw")
    parser.add_argument("--method", default="refined")
    args = parser.parse_args()
    static = None
    if args.static:
        static = {a: r["metrics"]["cd"] for (a, m), r in load([args.static]).items() if m == "static"}
    print(table(load(args.summaries), args.base, args.method, static))


if __name__ == "__main__":
    main()
