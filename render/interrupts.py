"""Ctrl-C in a command's process waits until no module is being imported.

A KeyboardInterrupt raised while an extension module initialises does not unwind cleanly. Measured on the
``refine`` command, Ctrl-C in its first seconds (imports of torch, Dr.Jit, Mitsuba and libigl) left Dr.Jit
half-imported (a ``NameError`` later), made an import return "a result with an exception set" (``SystemError``),
crashed the process, or was lost, so that the run went on and replaced its output. Within
:func:`deferred_during_imports`, SIGINT that lands inside an import (a frame of importlib's on the stack) is taken
again :data:`RETRY_S` later, until it lands outside one, where it raises KeyboardInterrupt as usual; and an output's
last step (:mod:`render.io.atomic`, before it renames the finished output into place) takes one still waiting
(:func:`raise_pending`), so that an interrupted command never leaves a new output behind.

Only the command-line entry points use it (:func:`render.console.run_cli`): it sets the process's SIGINT handler.
Standard library only, so that a command can install it before its first heavy import."""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from typing import Iterator

RETRY_S = 0.05
"""Seconds after which an interrupt that landed inside an import is taken again."""

_retries: list[threading.Timer] = []  # the interrupt waiting for an import to end (at most one)


def importing(frame) -> bool:
    """Whether ``frame`` (a Python frame) runs inside an import: importlib's frames are on its stack."""
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib"):
            return True
        frame = frame.f_back
    return False


def _cancel() -> bool:
    """Drop the interrupt waiting for an import, if any. -> whether there was one."""
    waiting = bool(_retries)
    for retry in _retries:
        retry.cancel()
    _retries.clear()
    return waiting


def _on_interrupt(signum, frame) -> None:
    _cancel()  # (this is the retry, or a new Ctrl-C: one waits at a time)
    if importing(frame):
        # taken again from a timer thread: the handler runs in the main thread once more, wherever it then is
        retry = threading.Timer(RETRY_S, lambda: retry in _retries and signal.raise_signal(signal.SIGINT))
        retry.daemon = True
        _retries.append(retry)
        retry.start()
        return
    raise KeyboardInterrupt


def raise_pending() -> None:
    """Raise KeyboardInterrupt if an interrupt is waiting for an import to end (called before an output is
    committed: the command was interrupted, so it writes nothing)."""
    if _cancel():
        raise KeyboardInterrupt


ENDINGS = (signal.SIGTERM, signal.SIGHUP)
"""Signals that a command's own process (``process=True``) takes as Ctrl-C: killed while it renamed its output into
place, it once left the half-moved folder behind."""


@contextmanager
def deferred_during_imports(process: bool = False) -> Iterator[bool]:
    """Within the block, Ctrl-C that lands inside an import is taken once the import is done (module docstring).
    Only in the main thread, and only for signals that have their default handlers (not a host program's own).
    Yields whether it took effect. After the block, the default handler is back. With ``process`` (the block
    is a command's whole process), SIGTERM and SIGHUP are taken as Ctrl-C too (where nobody set a handler for them),
    and after the block all three are ignored while the process exits, so that a second one does not interrupt the
    exit. An interrupt still waiting for an import when the block ends is dropped: its work is over (an output it
    wrote had taken it, :func:`raise_pending`)."""
    main = threading.current_thread() is threading.main_thread()
    # (SIGINT is ignored in a background job of a script: then only the endings)
    taken = [signal.SIGINT] if main and signal.getsignal(signal.SIGINT) is signal.default_int_handler else []
    taken += [s for s in ENDINGS if main and process and signal.getsignal(s) == signal.SIG_DFL]
    if not taken:
        yield False
        return
    for signum in taken:
        signal.signal(signum, _on_interrupt)
    try:
        yield True
    finally:
        if process:
            for signum in taken:
                signal.signal(signum, signal.SIG_IGN)
        _cancel()
        if not process and signal.SIGINT in taken:
            signal.signal(signal.SIGINT, signal.default_int_handler)
