"""Gradient replays on every core, each frame's on one thread: the same bits as replaying them one after another.

A reproducible render's backward (``RenderConfig.threads == 1``) replays its frames one by one on one Dr.Jit
thread: with more threads, their scatter-adds into the vertex gradient sum in a varying order. That left the
other cores idle for most of a refinement step. A frame's replay depends only on its own vertices, image
gradients, the cameras and the call's seed (:meth:`render.renderer.Renderer._replay`), so helper processes, each
with its own scene and one thread, can replay a share of the frames while this process replays the rest: the
gradients are the same to the bit as in one process (tested), and the step is shorter.

The helpers are ``python -m render.replay`` processes (not ``multiprocessing``, whose start methods re-import
the caller's main script: a user's script without a ``__main__`` guard would run again in each helper). They
talk over their standard input and output in length-prefixed frames of a JSON header and ``.npy`` arrays (no
pickles), ignore Ctrl-C (their own session; they end when their input closes, as when this process ends) and
are started when a refinement starts (:func:`start`), or else on the first backward that has at least two frames
to replay; until a helper is ready, the frames are replayed here. Should a helper fail, its share is replayed
here, with one warning.

``RenderConfig.replay_helpers`` sets their number (None: one per core but one, at most 3; 0: none). On this 2-core
machine one helper took the refinement speed benchmark from 106-114 s to 81-85 s (docs/refinement.md, "Speed").
"""

from __future__ import annotations

import atexit
import io
import itertools
import json
import os
import select
import struct
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from dataclasses import asdict, replace
from pathlib import Path
from typing import Sequence

import numpy as np

_KEYS = itertools.count(1)
"""Renderers' keys: a helper keeps the scene of the last key it replayed for."""


def new_key() -> int:
    return next(_KEYS)


# --- framing ---------------------------------------------------------------------------------------------

def _write(stream, header: dict, arrays: Sequence[np.ndarray | None] = ()) -> None:
    """One message: a JSON ``header`` and ``arrays`` (None kept as None), each part length-prefixed."""
    parts = [json.dumps({**header, "arrays": [a is not None for a in arrays]}, default=_plain).encode()]
    for a in arrays:
        if a is not None:
            buffer = io.BytesIO()
            np.save(buffer, np.ascontiguousarray(a), allow_pickle=False)
            parts.append(buffer.getvalue())
    stream.write(struct.pack("<I", len(parts)))
    for part in parts:
        stream.write(struct.pack("<Q", len(part)))
        stream.write(part)
    stream.flush()


def _plain(value):
    """JSON for numpy scalars and arrays in a header (a config or camera may hold them)."""
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    raise TypeError(f"cannot send {type(value).__name__} to a replay helper")


def _read_exact(stream, count: int) -> bytes:
    data = stream.read(count)
    if data is None or len(data) != count:
        raise EOFError("replay helper: stream closed")
    return data


def _read(stream) -> tuple[dict, list[np.ndarray | None]]:
    (count,) = struct.unpack("<I", _read_exact(stream, 4))
    parts = []
    for _ in range(count):
        (size,) = struct.unpack("<Q", _read_exact(stream, 8))
        parts.append(_read_exact(stream, size))
    header = json.loads(parts[0])
    blobs = iter(parts[1:])
    arrays = [np.load(io.BytesIO(next(blobs)), allow_pickle=False) if present else None
              for present in header.pop("arrays")]
    return header, arrays


# --- this process's side -----------------------------------------------------------------------------------

class _Helper:
    """One helper process and what it holds."""

    def __init__(self):
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])  # the directory holding the ``render`` package
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        # its standard error (the reason, should it end), appended to whatever this process reads of it
        self.log = tempfile.TemporaryFile(mode="a+b")
        # -P: not the working directory first on the path, where a file of the user's named render.py would shadow
        # this package
        self.process = subprocess.Popen([sys.executable, "-P", "-m", "render.replay"], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, stderr=self.log, env=env, start_new_session=True)
        self.ready = False
        self.busy = False  # sent a share and not yet read its answer (an interrupted call leaves it so)
        self.key = None  # the renderer whose scene it holds
        self.peak_rss_mb = 0.0

    def poll_ready(self, timeout: float = 0.0) -> bool:
        """Whether the helper has said it is ready (waiting up to ``timeout`` seconds). Raises EOFError if it has
        ended."""
        if not self.ready and select.select([self.process.stdout], [], [], timeout)[0]:
            header, _ = _read(self.process.stdout)
            self.ready = bool(header.get("ready", False))
        return self.ready

    def last_words(self) -> str:
        """The last line the helper wrote to its standard error."""
        try:
            self.log.seek(0)
            lines = self.log.read().decode(errors="replace").strip().splitlines()
        except (OSError, ValueError):
            return ""
        return lines[-1] if lines else ""

    def send(self, renderer, jobs: Sequence[tuple], cameras: Sequence, seed: int) -> None:
        mesh = renderer.key != self.key
        config = replace(renderer.config, threads=1, forward_threads=1, variant=renderer.mi.variant(), replay_helpers=0)
        header = {"key": renderer.key, "config": asdict(config), "cameras": [asdict(c) for c in cameras],
                  "seed": int(seed), "frames": [int(t) for t, *_ in jobs], "mesh": mesh}
        arrays = [renderer.faces, renderer.colors] if mesh else []
        for _, frame, g_rgb, g_alpha in jobs:
            arrays += [frame, g_rgb, g_alpha]
        self.busy, self.key = True, None  # until it answers
        _write(self.process.stdin, header, arrays)
        self._pending = renderer.key

    def receive(self) -> list[tuple[int, np.ndarray]]:
        header, arrays = _read(self.process.stdout)
        self.busy = False
        if "error" in header:
            raise RuntimeError(header["error"])
        self.key = self._pending
        self.peak_rss_mb = float(header.get("peak_rss_mb", 0.0))
        return list(zip(header["frames"], arrays))

    def close(self) -> None:
        """End the helper: at once if it is busy (its answer is not wanted), else when it reads the end of its input."""
        if self.busy:
            self.process.kill()
        for stream in (self.process.stdin, self.process.stdout):
            try:
                stream.close()
            except OSError:
                pass
        try:
            self.process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        self.log.close()

    def forget(self) -> None:
        """In a forked child: drop this process's copies of the pipes, so that the helper still sees the end of its
        input when the parent closes it or ends."""
        for stream in (self.process.stdin, self.process.stdout):
            try:
                stream.close()  # (nothing is buffered: each message is flushed whole)
            except (OSError, ValueError):
                pass


class _Pool:
    def __init__(self):
        self.helpers: list[_Helper] = []
        self.broken = False
        self.pid = os.getpid()
        self.replayed = 0  # frames the helpers replayed
        self.ended_peaks: list[float] = []  # the peak memory of the helpers that have ended, MB

    def usable(self, count: int) -> list[_Helper]:
        """The ready helpers among ``count`` (started here when missing; one left busy by an interrupted call is
        replaced: its answer would be out of step)."""
        if self.pid != os.getpid():  # a forked child: the helpers are its parent's (see _forked)
            self.helpers, self.pid = [], os.getpid()
        for i, helper in enumerate(self.helpers):
            if helper.busy:
                self._end(helper)
                self.helpers[i] = _Helper()
        while len(self.helpers) < count:
            self.helpers.append(_Helper())
        return [h for h in self.helpers[:count] if h.poll_ready()]

    def start(self, count: int, timeout: float) -> int:
        """Start ``count`` helpers and wait up to ``timeout`` seconds for them: the number ready."""
        self.usable(count)
        deadline = time.monotonic() + timeout
        for helper in self.helpers[:count]:
            helper.poll_ready(max(0.0, deadline - time.monotonic()))
        return sum(h.ready for h in self.helpers[:count])

    def _end(self, helper: _Helper) -> None:
        helper.close()
        self.ended_peaks.append(helper.peak_rss_mb)

    def close(self) -> None:
        if self.pid == os.getpid():
            for helper in self.helpers:
                self._end(helper)
        self.helpers = []


_POOL = _Pool()


def _forked() -> None:
    for helper in _POOL.helpers:
        helper.forget()
    _POOL.helpers, _POOL.pid = [], os.getpid()


os.register_at_fork(after_in_child=_forked)


def close() -> None:
    """End the helper processes (they are started again when needed, also after a failure)."""
    _POOL.close()
    _POOL.broken = False


def replayed() -> int:
    """Frames the helpers have replayed in this process."""
    return _POOL.replayed


def start(config, timeout: float = 0.0, frames: int | None = None, variant: str | None = None) -> int:
    """Start the helpers a renderer of ``config`` would use (:func:`helper_count`), so that they are ready by its
    first backward; wait up to ``timeout`` seconds for them. Returns the number ready."""
    count = helper_count(config, variant, frames)
    if count < 1 or _POOL.broken:
        return 0
    try:
        return _POOL.start(count, timeout)
    except (OSError, EOFError, ValueError, struct.error) as exc:
        _fail(exc)
        return 0


atexit.register(_POOL.close)


RECEIVE_SLACK_S = 120.0
RECEIVE_FACTOR = 20.0
"""A helper that has not answered ``RECEIVE_SLACK_S`` + ``RECEIVE_FACTOR`` times this process's own share's time
after that share is taken for hung: it is ended, and its share replayed here."""

MAX_DEFAULT_HELPERS = 3
"""Helpers at most by default: a refinement step replays 4 frames (each helper holds about 0.45 GB)."""


def helper_count(config, variant: str | None = None, frames: int | None = None) -> int:
    """The helpers a renderer of ``config`` uses with the Mitsuba ``variant`` (default: ``config.variant``, or the
    one :func:`render.backend.mitsuba` picks) for backward calls of at most ``frames`` frames (at most one fewer
    than those): none unless its replays are on one thread on the CPU (an LLVM variant)."""
    if config.threads != 1 or (frames is not None and frames < 2):
        return 0
    if variant is None:
        from . import backend

        variant = backend.mitsuba(config.variant).variant()
    if not variant.startswith("llvm"):
        return 0
    if config.replay_helpers is not None:
        count = int(config.replay_helpers)
    else:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        count = max(0, min(MAX_DEFAULT_HELPERS, cores - 1))
    return count if frames is None else min(count, frames - 1)


def peak_rss_mb() -> list[float]:
    """Each helper's peak resident memory in MB, as of its last answer: those that have ended (replaced or closed),
    then those running."""
    return _POOL.ended_peaks + [h.peak_rss_mb for h in _POOL.helpers]


def _shares(jobs: Sequence[tuple], parts: int) -> list[list[tuple]]:
    """``jobs`` split into ``parts`` shares of about equal cost (camera passes), this process's first (it keeps the
    first job: the frame the forward left in its scene)."""
    cost = [sum(g is not None for g in job[2:]) for job in jobs]
    shares, loads = [[] for _ in range(parts)], [0] * parts
    for i in sorted(range(len(jobs)), key=lambda i: (i != 0, -cost[i], i)):
        k = 0 if i == 0 else int(np.argmin(loads))
        shares[k].append(i)
        loads[k] += cost[i]
    return [[jobs[i] for i in sorted(share)] for share in shares]


def run(renderer, jobs: Sequence[tuple], cameras: Sequence, seed: int) -> list[tuple[int, np.ndarray]]:
    """:meth:`Renderer._replay` of ``jobs``, shared with the ready helpers (module docstring)."""
    count = helper_count(renderer.config, renderer.mi.variant(), len(jobs))
    if count < 1 or _POOL.broken or not _LOCK.acquire(blocking=False):  # another thread's call: replay here
        return renderer._replay(jobs, cameras, seed)
    try:
        return _run(renderer, jobs, cameras, seed, count)
    finally:
        _LOCK.release()


_LOCK = threading.Lock()


def _run(renderer, jobs: Sequence[tuple], cameras: Sequence, seed: int, count: int) -> list[tuple[int, np.ndarray]]:
    try:
        helpers = _POOL.usable(count)
    except (OSError, EOFError, ValueError, struct.error) as exc:  # a helper ended before it was ready
        _fail(exc)
        helpers = []
    if not helpers:
        return renderer._replay(jobs, cameras, seed)
    shares = _shares(jobs, len(helpers) + 1)
    sent = []
    for helper, share in zip(helpers, shares[1:]):
        if share:
            try:
                helper.send(renderer, share, cameras, seed)
                sent.append((helper, share))
            except (OSError, ValueError, TypeError) as exc:
                _fail(exc)
                shares[0] += share
    began = time.monotonic()
    out = renderer._replay(shares[0], cameras, seed)
    # a helper's share costs about as much as this one's: one that takes far longer has hung
    patience = RECEIVE_SLACK_S + RECEIVE_FACTOR * (time.monotonic() - began)
    for helper, share in sent:
        try:
            if not select.select([helper.process.stdout], [], [], patience)[0]:
                raise TimeoutError(f"no answer in {patience:.0f} s")
            out += helper.receive()
            _POOL.replayed += len(share)
        except (OSError, EOFError, RuntimeError, ValueError, struct.error) as exc:  # TimeoutError is an OSError
            _fail(exc)
            out += renderer._replay(share, cameras, seed)
    return out


def _fail(exc: Exception) -> None:
    if not _POOL.broken:
        words = next((w for w in (h.last_words() for h in _POOL.helpers) if w), "")
        warnings.warn(f"gradient replay helper failed ({exc}{'; ' + words if words else ''}); replaying in this "
                      "process from now on", RuntimeWarning, stacklevel=3)
    _POOL.broken = True
    _POOL.close()


# --- the helper's side ---------------------------------------------------------------------------------------

def _serve() -> None:
    import resource
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # the channel is a copy of the standard output; what anything else writes there (Mitsuba's log, from C++,
    # included) goes to the standard error instead
    stdin, stdout = sys.stdin.buffer, os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    from .camera import Camera
    from .renderer import RenderConfig, Renderer

    _write(stdout, {"ready": True})
    key, renderer = None, None
    while True:
        try:
            header, arrays = _read(stdin)
        except EOFError:
            return
        try:
            if header["mesh"]:
                faces, colors, arrays = arrays[0], arrays[1], arrays[2:]
                renderer, key = None, None
                renderer = Renderer(faces, colors, RenderConfig(**header["config"]))
                key = header["key"]
            elif renderer is None or key != header["key"]:
                raise RuntimeError("replay helper: no scene for this renderer")
            cameras = [Camera(**{k: tuple(v) if isinstance(v, list) else v for k, v in c.items()})
                       for c in header["cameras"]]
            jobs = [(t, arrays[3 * i], arrays[3 * i + 1], arrays[3 * i + 2]) for i, t in enumerate(header["frames"])]
            out = renderer._replay(jobs, cameras, header["seed"])
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            _write(stdout, {"frames": [t for t, _ in out], "peak_rss_mb": peak}, [g for _, g in out])
        except Exception as exc:  # reported to the caller, which replays the share itself
            _write(stdout, {"error": f"{type(exc).__name__}: {exc}"})


if __name__ == "__main__":
    _serve()
