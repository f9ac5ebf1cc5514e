"""The Khronos glTF validator (npm package ``gltf-validator``), run through Node.js when available.

``setup.sh`` installs it into ``.tools/`` when npm exists; ``MESH4D_GLTF_VALIDATOR`` may name another
folder that holds ``node_modules/gltf-validator``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

_SCRIPT = r"""
const v = require(process.argv[1] + '/node_modules/gltf-validator');
const data = new Uint8Array(require('fs').readFileSync(process.argv[2]));
v.validateBytes(data, {maxIssues: 200}).then(r => {
  console.log(JSON.stringify({errors: r.issues.numErrors, warnings: r.issues.numWarnings,
                              messages: r.issues.messages.map(m => `${m.severity}:${m.code}:${m.message}`)}));
}).catch(e => { console.log(JSON.stringify({errors: 1, warnings: 0, messages: [String(e)]})); });
"""


def validator_home() -> Path | None:
    """Folder holding ``node_modules/gltf-validator``, or None when it (or node) is missing."""
    if shutil.which("node") is None:
        return None
    candidates = [os.environ.get("MESH4D_GLTF_VALIDATOR"), Path(__file__).resolve().parents[2] / ".tools"]
    for folder in candidates:
        if folder and (Path(folder) / "node_modules" / "gltf-validator").is_dir():
            return Path(folder)
    return None


def validate_gltf(path: str | Path, timeout: float = 120.0) -> dict | None:
    """``{"errors": int, "warnings": int, "messages": [...]}``, or None when no validator is installed."""
    home = validator_home()
    if home is None:
        return None
    result = subprocess.run(["node", "-e", _SCRIPT, str(home), str(path)], capture_output=True, text=True,
                            timeout=timeout, check=False)
    if result.returncode != 0 or not result.stdout.strip():
        return {"errors": 1, "warnings": 0, "messages": [result.stderr.strip()[-500:]]}
    return json.loads(result.stdout.strip().splitlines()[-1])
