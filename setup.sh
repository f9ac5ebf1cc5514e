#!/usr/bin/env bash
# Idempotent set-up for a fresh Debian/Ubuntu machine: libLLVM >= 16, the virtual environment at .venv/
# with torch==2.13.0 (CPU) and the pinned dependencies, and the Khronos glTF validator when npm exists.
set -euo pipefail
cd "$(dirname "$0")"

log() { echo "[setup] $*" >&2; }

have_llvm() {
  local f
  for f in /usr/lib/*/libLLVM-*.so* /usr/lib/llvm-*/lib/libLLVM*.so* /usr/lib64/libLLVM*.so* /usr/local/lib/libLLVM*.so*; do
    [ -e "$f" ] || continue
    local v
    v=$(echo "$f" | sed -nE 's#.*(libLLVM-|llvm-)([0-9]+).*#\2#p')
    [ -n "$v" ] && [ "$v" -ge 16 ] && return 0
  done
  return 1
}

if ! have_llvm; then
  if command -v apt-get >/dev/null 2>&1; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    log "installing libLLVM >= 16 (Dr.Jit 1.5 crashes with LLVM 14/15)"
    $SUDO apt-get update -qq
    for pkg in libllvm19 libllvm18 libllvm17 libllvm16; do
      if $SUDO apt-get install -y -qq "$pkg" >/dev/null; then break; fi
    done
  fi
  have_llvm || { echo "setup: no libLLVM >= 16; install it (Debian/Ubuntu: apt-get install libllvm19)" >&2; exit 1; }
fi

PY=""
for cand in python3.11 python3.12 python3; do
  if command -v "$cand" >/dev/null 2>&1 && "$cand" -c 'import sys; sys.exit(not ((3, 11) <= sys.version_info[:2] < (3, 13)))'; then
    PY="$cand"; break
  fi
done
[ -n "$PY" ] || { echo "setup: Python 3.11 or 3.12 is required" >&2; exit 1; }

if [ ! -x .venv/bin/python ]; then
  log "creating .venv with $PY"
  "$PY" -m venv .venv
fi

stamp=.venv/.mesh4d-installed
want="$(sha1sum pyproject.toml setup.sh | sha1sum | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  log "installing Python dependencies"
  .venv/bin/python -m pip install -q --upgrade pip
  # The CPU build first: with it present, the bounded torch requirement installs nothing more.
  .venv/bin/python -m pip install -q "torch==2.13.0"
  .venv/bin/python -m pip install -q -e ".[test]"
  echo "$want" > "$stamp"
fi

if command -v npm >/dev/null 2>&1 && [ ! -d .tools/node_modules/gltf-validator ]; then
  log "installing the Khronos glTF validator (npm: gltf-validator)"
  mkdir -p .tools
  npm install --prefix .tools --no-audit --no-fund --silent gltf-validator@2.0.0-dev.3.10 >/dev/null 2>&1 \
    || log "gltf-validator could not be installed; the validator test will be skipped"
fi
log "ready"
