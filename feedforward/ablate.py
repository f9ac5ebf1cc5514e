"""Ablations of the paper's supplementary Table 4: frame attention, global attention, reference token.

Each variant trains from the same seed on the same cached clips for the same number of steps and is
scored by Rec MSE on the held-out validation clips; the command prints the markdown table.

    mesh4d-ablate --out out/ablate --steps 600
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from .train import config_from_args, train

VARIANTS = {
    "full": {},
    "no frame attention": {"frame_attention": False},
    "no global attention": {"global_attention": False},
    "no reference token": {"reference_token": False},
}


def run(argv: list[str]) -> list[dict]:
    base = config_from_args(argv, prog="mesh4d-ablate", description=__doc__.split("\n\n")[0].replace("\n", " ")
                            + " Takes the training options.")
    rows = []
    for name, switches in VARIANTS.items():
        slug = name.replace(" ", "_")
        config = replace(base, out=str(Path(base.out) / slug), network=replace(base.network, **switches), resume=False)
        out = train(config, log=lambda *a: None)
        log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
        val = [r["val_rec_mse"] for r in log if "val_rec_mse" in r]
        rows.append({"variant": name, "frame_attention": config.network.frame_attention,
                     "global_attention": config.network.global_attention,
                     "reference_token": config.network.reference_token, "val_rec_mse": val[-1],
                     "steps": config.steps})
    return rows


def table(rows: list[dict]) -> str:
    yes = lambda b: "yes" if b else "no"
    lines = ["| variant | frame attn | global attn | ref token | val Rec MSE |", "|---|---|---|---|---|"]
    lines += [f"| {r['variant']} | {yes(r['frame_attention'])} | {yes(r['global_attention'])} | "
              f"{yes(r['reference_token'])} | {r['val_rec_mse']:.5f} |" for r in rows]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    rows = run(argv)
    print(table(rows))
    return 0


def entrypoint() -> None:
    from render.console import run_cli

    raise SystemExit(run_cli(main))


if __name__ == "__main__":
    entrypoint()
