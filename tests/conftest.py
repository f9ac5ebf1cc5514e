from __future__ import annotations

from pathlib import Path

import pytest
import torch

# as the commands do (render.console.run_cli): denormal floats make the image losses about 10x slower
torch.set_flush_denormal(True)

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT.parent / "shared" / "assets"


@pytest.fixture
def assets() -> Path:
    if not (ASSETS / "Fox.glb").is_file():
        pytest.skip("../shared/assets is not present")
    return ASSETS
