"""Ctrl-C in a command's process: one that lands inside an import waits for the import (render.interrupts)."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

import pytest

from render import interrupts
from render.console import run_cli
from render.interrupts import deferred_during_imports, raise_pending

MODULE = """
import signal, time
signal.raise_signal(signal.SIGINT)  # Ctrl-C lands while this module is being imported
time.sleep(0.1)
DONE = True
"""


def _module(tmp_path, monkeypatch, name: str) -> str:
    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / f"{name}.py").write_text(MODULE)
    return name


def _wait_for_interrupt(seconds: float = 5.0) -> None:
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        time.sleep(0.005)


def test_an_interrupt_inside_an_import_is_taken_once_the_import_is_done(tmp_path, monkeypatch):
    name = _module(tmp_path, monkeypatch, "slow_deferred")
    with pytest.raises(KeyboardInterrupt):
        with deferred_during_imports() as active:
            assert active
            module = __import__(name)
            assert module.DONE  # the import finished
            _wait_for_interrupt()  # and then the interrupt came
    assert sys.modules[name].DONE
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler is back
    # without it the import itself is interrupted, half done (what crashed torch's, Dr.Jit's and libigl's)
    plain = _module(tmp_path, monkeypatch, "slow_plain")
    with pytest.raises(KeyboardInterrupt):
        __import__(plain)
    assert plain not in sys.modules


def test_an_output_takes_a_waiting_interrupt_and_the_end_of_the_block_drops_it(tmp_path, monkeypatch):
    from render.io.atomic import atomic_path

    monkeypatch.setattr(interrupts, "RETRY_S", 30.0)  # the retry would come too late: only the output takes it
    name = _module(tmp_path, monkeypatch, "slow_output")
    target = tmp_path / "out.json"
    with pytest.raises(KeyboardInterrupt):
        with deferred_during_imports():
            __import__(name)
            with atomic_path(target) as tmp:
                tmp.write_text("new")
    assert not target.exists() and not list(tmp_path.glob(".out*"))  # an interrupted command writes nothing
    raise_pending()  # nothing waits any more
    last = _module(tmp_path, monkeypatch, "slow_last")
    with deferred_during_imports():  # work that ends right after the import: its interrupt ends with it
        __import__(last)
    time.sleep(0.1)  # no KeyboardInterrupt comes later
    with pytest.raises(KeyboardInterrupt):  # outside imports, at once
        with deferred_during_imports():
            signal.raise_signal(signal.SIGINT)
            pytest.fail("not interrupted")


def test_it_leaves_other_handlers_and_threads_alone_and_a_process_takes_sigterm():
    own = lambda signum, frame: None  # noqa: E731
    previous = signal.signal(signal.SIGINT, own)
    try:
        with deferred_during_imports() as active:
            assert not active and signal.getsignal(signal.SIGINT) is own
    finally:
        signal.signal(signal.SIGINT, previous)
    result = []
    thread = threading.Thread(target=lambda: result.append(deferred_during_imports().__enter__()))
    thread.start()
    thread.join()
    assert result == [False]
    try:
        with deferred_during_imports(process=True):
            with pytest.raises(KeyboardInterrupt):  # a command's process takes SIGTERM as Ctrl-C
                signal.raise_signal(signal.SIGTERM)
        for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):  # and then, exiting, ignores them
            assert signal.getsignal(signum) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGHUP, signal.SIG_DFL)


def test_run_cli_reports_interrupts_in_an_import_and_wrapped_by_a_library(tmp_path, monkeypatch, capsys):
    name = _module(tmp_path, monkeypatch, "slow_cli")

    def main(argv):
        __import__(name)
        _wait_for_interrupt()
        return 0

    def wrapped(argv):  # as Dr.Jit's custom operations do (a RuntimeError caused by the KeyboardInterrupt)
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise RuntimeError("error while performing a custom differentiable operation") from exc

    for command in (main, wrapped):
        assert run_cli(command, []) == 130
        assert capsys.readouterr().err.strip() == "interrupted: no output was written"
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler

    def broken(argv):
        raise RuntimeError("a real bug")

    with pytest.raises(RuntimeError, match="a real bug"):  # other errors keep their traceback
        run_cli(broken, [])


def test_the_refine_command_module_imports_nothing_heavy():
    """refine.cli is imported before its entry point runs: anything it imports at the top is not covered."""
    code = "import sys, refine.cli; print(sorted(m for m in ('numpy', 'torch', 'drjit') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
