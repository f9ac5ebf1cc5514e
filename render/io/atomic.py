"""Atomic writes: outputs appear whole or not at all, and never silently replace an existing one."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterable, Iterator

from ..errors import OutputError
from ..interrupts import raise_pending


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary file beside ``path``; rename it to ``path`` only if the block succeeds.

    The temporary name keeps the suffix, so writers that pick a format by extension still work.
    """
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"cannot write {path}: it is a folder")
    if path.exists() and not overwrite:
        raise OutputError(f"{path} exists; pass overwrite to replace it")
    if not path.parent.is_dir():
        raise OutputError(f"cannot write {path}: folder {path.parent} does not exist")
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600; outputs get the usual permissions
    try:
        yield tmp
        raise_pending()  # an interrupted command writes nothing
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


MARKER = ".mesh4d-output"
"""The file that :func:`atomic_dir` puts into every output folder it writes: ``overwrite`` replaces only a folder
that holds it (or an empty one). Without it, ``render-demo --out <the project's folder> --overwrite`` replaced the
whole source tree with its four files (a review found it, the hard way)."""


def check_output_dir(path: str | os.PathLike, overwrite: bool = False,
                     inputs: Iterable[str | os.PathLike | None] = (), own_only: bool = True) -> Path:
    """Refuse (:class:`OutputError`) an output folder that :func:`atomic_dir` could not or must not replace:
    one that exists without ``overwrite``, an existing file, a non-empty folder that no output of this project's
    wrote (no :data:`MARKER` in it; unless not ``own_only``), one that holds (or is) one of ``inputs``
    (replacing it would delete them), the working folder, the home folder or a folder that holds either, or one
    whose nearest existing parent is not a writable folder. Commands call it before their work starts. Returns the
    absolute path, with ``.`` and ``..`` resolved (``out/..`` names the folder that holds ``out``)."""
    if not str(path).strip():
        raise OutputError("the output folder's name is empty")
    path = Path(os.path.abspath(path))
    real = path.resolve()
    for name, protected in (("working folder", Path.cwd), ("home folder", Path.home)):
        try:
            protected = protected().resolve()
        except (OSError, RuntimeError):  # no working folder (deleted) or no home to be found
            continue
        if real == protected or real in protected.parents:
            what = f"is the {name}" if real == protected else f"holds the {name} {protected}"
            raise OutputError(f"output {path} {what}; replacing it would delete it (choose another --out)")
    if path.exists() and not overwrite:
        raise OutputError(f"output {path} exists; pass --overwrite to replace it")
    if path.exists() and not path.is_dir():
        raise OutputError(f"output {path} exists and is not a folder")
    for item in inputs:
        if not item:  # None or '' (not the current folder)
            continue
        source = Path(item).absolute().resolve()
        if source == real or real in source.parents:
            raise OutputError(f"output {path} holds the input {item}; replacing it would delete it (choose another --out)")
    if own_only and path.is_dir() and not (path / MARKER).is_file() and any(path.iterdir()):
        raise OutputError(f"output {path} is a folder that no mesh4d command wrote (it has no {MARKER}); "
                          "--overwrite replaces only those: choose another --out, or remove it yourself")
    check_creatable(path, "output")
    return path


def check_creatable(path: str | os.PathLike, what: str = "output") -> None:
    """Refuse (:class:`OutputError`) a folder ``path`` that is a file, or that does not exist and whose nearest
    existing parent is not a writable folder; ``what`` names it in the message (an option, for example)."""
    path = Path(path).absolute()
    if path.exists():
        if not path.is_dir():
            raise OutputError(f"{what} {path} exists and is not a folder")
        return
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"cannot create {what} {path}: {parent} is not a writable folder")


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, overwrite: bool = False,
               inputs: Iterable[str | os.PathLike | None] = (), own_only: bool = True) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; it becomes ``path`` only if the block succeeds.

    An existing ``path`` is kept (:class:`OutputError`) unless ``overwrite``; then it is replaced only
    after the new folder is complete. Ctrl-C or any error leaves no partial output behind. A ``path`` that
    holds one of ``inputs``, or (with ``own_only``) that holds files but no :data:`MARKER`, is refused
    (:func:`check_output_dir`). The new folder gets the marker.
    """
    path = check_output_dir(path, overwrite, inputs, own_only)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
        os.chmod(tmp, 0o777 & ~_umask())
    except OSError as exc:
        raise OutputError(f"cannot create output {path}: {exc.strerror or exc}") from None
    try:
        (tmp / MARKER).write_text("written by a mesh4d command; --overwrite may replace this folder\n")
        yield tmp
        raise_pending()  # an interrupted command writes nothing
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
            os.replace(path, old / "previous")
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
