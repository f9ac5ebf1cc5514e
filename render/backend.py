"""Dr.Jit / Mitsuba set-up: a usable libLLVM, the variant, the thread count.

Dr.Jit 1.5's LLVM backend aborts the whole process ("LLVM ERROR: Cannot select ... fmaximum") with
LLVM 14 and 15, so a libLLVM >= 16 must be found and announced through ``DRJIT_LIBLLVM_PATH`` *before*
``drjit`` is imported. This module is the only place that imports mitsuba or drjit; everything else asks
it for the configured modules with :func:`mitsuba`.
"""

from __future__ import annotations

import glob
import os
import platform
import re
from dataclasses import dataclass
from pathlib import Path

from .errors import BackendError

MIN_LLVM_VERSION = 16
"""Oldest libLLVM that Dr.Jit 1.5 compiles kernels with on this project's machines."""

VARIANT_ENV = "MESH4D_VARIANT"
"""Environment variable that overrides the automatic variant choice (``llvm_ad_rgb`` or ``cuda_ad_rgb``)."""

SUPPORTED_VARIANTS = ("llvm_ad_rgb", "cuda_ad_rgb")

INSTALL_HINT = (
    "install libLLVM >= 16 (Debian/Ubuntu: `apt-get install libllvm19`; macOS: `brew install llvm`) "
    "or point DRJIT_LIBLLVM_PATH at a libLLVM >= 16 shared library"
)

_SEARCH_PATTERNS = (
    "/usr/lib/x86_64-linux-gnu/libLLVM*.so*",
    "/usr/lib/aarch64-linux-gnu/libLLVM*.so*",
    "/usr/lib/*/libLLVM*.so*",
    "/usr/lib/llvm-*/lib/libLLVM*.so*",
    "/usr/lib64/libLLVM*.so*",
    "/usr/lib/libLLVM*.so*",
    "/usr/local/lib/libLLVM*.so*",
    "/opt/homebrew/opt/llvm/lib/libLLVM.dylib",
    "/usr/local/opt/llvm/lib/libLLVM.dylib",
)


@dataclass(frozen=True)
class LLVMLibrary:
    path: Path
    """The shared library file."""
    version: int | None
    """Major version read from the file or folder name; None when the name does not tell."""


def llvm_version_from_path(path: str | os.PathLike) -> int | None:
    """Major LLVM version encoded in a library path, e.g. ``libLLVM-19.so`` or ``llvm-17/lib/libLLVM.so.1``."""
    text = str(path)
    name = os.path.basename(text)
    for pattern in (r"libLLVM[-.](\d+)", r"libLLVM\.so\.(\d+)", r"llvm-(\d+)"):
        match = re.search(pattern, name if pattern != r"llvm-(\d+)" else text)
        if match:
            return int(match.group(1))
    return None


def find_libllvm(patterns: tuple[str, ...] = _SEARCH_PATTERNS) -> list[LLVMLibrary]:
    """All libLLVM shared libraries matching ``patterns``, newest version first, duplicates removed."""
    seen: dict[Path, LLVMLibrary] = {}
    for pattern in patterns:
        for candidate in glob.glob(pattern):
            path = Path(candidate)
            if not path.is_file():
                continue
            real = path.resolve()
            if real in seen:
                continue
            seen[real] = LLVMLibrary(path=path, version=llvm_version_from_path(candidate))
    return sorted(seen.values(), key=lambda lib: (lib.version or 0, str(lib.path)), reverse=True)


def ensure_libllvm(patterns: tuple[str, ...] = _SEARCH_PATTERNS, environ: dict | None = None) -> Path:
    """Make sure ``DRJIT_LIBLLVM_PATH`` names a libLLVM >= 16 and return it.

    A value the user set is respected when it exists and its version is not known to be too old.
    Raises :class:`BackendError` with an installation hint otherwise.
    """
    env = os.environ if environ is None else environ
    preset = env.get("DRJIT_LIBLLVM_PATH")
    if preset:
        version = llvm_version_from_path(preset)
        if not Path(preset).is_file():
            raise BackendError(f"DRJIT_LIBLLVM_PATH={preset} does not exist; {INSTALL_HINT}")
        if version is not None and version < MIN_LLVM_VERSION:
            raise BackendError(
                f"DRJIT_LIBLLVM_PATH={preset} is LLVM {version}, which crashes Dr.Jit 1.5; {INSTALL_HINT}"
            )
        return Path(preset)
    usable = [lib for lib in find_libllvm(patterns) if (lib.version or 0) >= MIN_LLVM_VERSION]
    if not usable:
        found = ", ".join(f"{lib.path} (LLVM {lib.version})" for lib in find_libllvm(patterns)) or "none"
        raise BackendError(f"no libLLVM >= {MIN_LLVM_VERSION} found (found: {found}); {INSTALL_HINT}")
    env["DRJIT_LIBLLVM_PATH"] = str(usable[0].path)
    return usable[0].path


_STATE: dict = {}


def mitsuba(variant: str | None = None, threads: int | None = None):
    """Return the ``mitsuba`` module with a variant set, importing Dr.Jit safely on first use.

    Args:
        variant: ``"llvm_ad_rgb"``, ``"cuda_ad_rgb"``, ``"auto"`` or None. None reads ``MESH4D_VARIANT``
            and falls back to ``"auto"``: CUDA when a GPU is usable, LLVM otherwise.
        threads: Dr.Jit worker threads for the LLVM backend (None: the count Dr.Jit started with, one per
            core, restored if a renderer had set another; see :func:`set_threads`).
    """
    requested = variant or os.environ.get(VARIANT_ENV) or "auto"
    if requested not in SUPPORTED_VARIANTS + ("auto",):
        raise BackendError(
            f"unknown render variant {requested!r}; choose one of {', '.join(SUPPORTED_VARIANTS)} or auto"
        )
    if "mi" not in _STATE:
        try:
            ensure_libllvm()
        except BackendError:
            # A CUDA-only set-up does not need LLVM; anything else does.
            if requested == "llvm_ad_rgb" or not _cuda_driver_present():
                raise
        try:
            import drjit as dr
            import mitsuba as mi
        except ImportError as exc:  # pragma: no cover - depends on the installation
            raise BackendError(f"mitsuba/drjit are not installed ({exc}); run `make setup`") from exc
        _STATE["mi"], _STATE["dr"] = mi, dr
        _STATE["default_threads"] = dr.thread_count()
    mi, dr = _STATE["mi"], _STATE["dr"]
    chosen = requested
    if requested == "auto":
        chosen = "cuda_ad_rgb" if _cuda_usable(dr) else "llvm_ad_rgb"
    if chosen == "cuda_ad_rgb" and not _cuda_usable(dr):
        raise BackendError("render variant cuda_ad_rgb requested but no usable CUDA GPU was found")
    if chosen not in mi.variants():
        raise BackendError(f"this Mitsuba build lacks the {chosen} variant")
    if mi.variant() != chosen:
        mi.set_variant(chosen)
    set_threads(threads)
    return mi


def set_threads(threads: int | None) -> None:
    """Dr.Jit worker threads of the LLVM backend: ``threads``, or with None the count Dr.Jit started
    with (one per core). The count is global to the process, so a renderer that needs its own (one
    thread: bitwise-reproducible gradients) sets it before each render."""
    dr = _STATE.get("dr")
    if dr is None or not (_STATE["mi"].variant() or "").startswith("llvm"):
        return
    target = _STATE["default_threads"] if threads is None else int(threads)
    if target < 1:
        raise BackendError(f"the render thread count must be >= 1, got {target}")
    if dr.thread_count() != target:
        dr.set_thread_count(target)


def drjit():
    """The ``drjit`` module, after :func:`mitsuba` has set things up."""
    if "dr" not in _STATE:
        mitsuba()
    return _STATE["dr"]


def _cuda_driver_present() -> bool:
    if platform.system() == "Darwin":
        return False
    return any(glob.glob(p) for p in ("/usr/lib/x86_64-linux-gnu/libcuda.so*", "/usr/lib64/libcuda.so*",
                                      "/usr/lib/aarch64-linux-gnu/libcuda.so*"))


def _cuda_usable(dr) -> bool:
    if not _cuda_driver_present():
        return False
    try:
        return bool(dr.has_backend(dr.JitBackend.CUDA))
    except Exception:  # pragma: no cover - driver specific
        return False
