"""The one console and progress helper of the command-line entry points (library code never prints)."""

from __future__ import annotations

import argparse
import sys
from contextlib import contextmanager
from typing import Callable, Iterable, Iterator, TypeVar

from .errors import InputError, Mesh4DError

T = TypeVar("T")


def make_console(quiet: bool = False):
    from rich.console import Console

    return Console(stderr=True, quiet=quiet, highlight=False)


@contextmanager
def progress(console, quiet: bool = False) -> Iterator[Callable[[Iterable[T], int, str], Iterable[T]]]:
    """Yield ``track(iterable, total, description)`` that shows a bar with ETA unless ``quiet``."""
    if quiet:
        yield lambda iterable, total, description: iterable
        return
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                               TimeRemainingColumn)

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TextColumn("ETA"), TimeRemainingColumn(), console=console, transient=False) as bar:
        def track(iterable, total, description):
            task = bar.add_task(description, total=total)
            for item in iterable:
                yield item
                bar.advance(task)
        yield track


def run_cli(main: Callable[[list[str]], int], argv: list[str] | None = None) -> int:
    """Run ``main``; a project error or a bad option becomes one line on stderr and exit code 2."""
    try:
        return main(sys.argv[1:] if argv is None else argv) or 0
    except Mesh4DError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: no output was written", file=sys.stderr)
        return 130
    except MemoryError:
        print("error: out of memory; try a smaller --size or fewer frames", file=sys.stderr)
        return 2


class OneLineParser(argparse.ArgumentParser):
    """argparse whose errors become an :class:`InputError` (one line, exit code 2 through :func:`run_cli`)."""

    def error(self, message):
        raise InputError(f"{self.prog}: {message}")
