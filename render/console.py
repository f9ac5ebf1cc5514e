"""The one console and progress helper of the command-line entry points (library code never prints)."""

from __future__ import annotations

import argparse
import errno
import sys
from contextlib import contextmanager
from typing import Callable, Iterable, Iterator, TypeVar

from .errors import InputError, Mesh4DError

T = TypeVar("T")

USER_PATH_ERRORS = (FileNotFoundError, FileExistsError, PermissionError, NotADirectoryError, IsADirectoryError)
"""OSErrors that a command's paths cause (with a full disk or a read-only file system): one line, exit 2."""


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
    """Run ``main``; a project error or a bad option becomes one line on stderr and exit code 2.

    Ctrl-C is one line and exit code 130, also where a library wrapped the KeyboardInterrupt into another error
    (Dr.Jit's custom operations raise a RuntimeError caused by it); one that lands inside an import is taken once the
    import is done (:mod:`render.interrupts`), so ``main`` should import what it needs itself. With ``argv`` None (the
    process's own command line), SIGTERM and SIGHUP are taken as Ctrl-C, and all three are ignored once the command
    is over, while the process exits.

    Also flushes denormal floats to zero for the process: filtered images that are mostly black produce
    them, and they made torch's convolutions about 10x slower (0.32 s against 0.031 s per perceptual
    distance at 128 px, measured)."""
    from .interrupts import deferred_during_imports

    own = argv is None
    try:
        with deferred_during_imports(process=own):
            import torch

            torch.set_flush_denormal(True)
            return main(sys.argv[1:] if own else argv) or 0
    except Mesh4DError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return _interrupted_exit()
    except MemoryError:
        print("error: out of memory; try a smaller --size or fewer frames", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader of stdout went away (``| head``): nothing more to say
        return 1
    except OSError as exc:
        # a path the command cannot read or write; other OSErrors (a broken install, a library that will not
        # load) keep their traceback
        if not isinstance(exc, USER_PATH_ERRORS) and exc.errno not in (errno.ENOSPC, errno.EROFS, errno.EDQUOT):
            raise
        where = "".join(f"{name}: " for name in (exc.filename, exc.filename2) if name)
        print(f"error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # last: a wrapped interrupt, else the traceback
        if not _interrupted(exc):
            raise
        return _interrupted_exit()


def _interrupted_exit() -> int:
    # (in the process's own run, the block has already set a second Ctrl-C to be ignored while this is reported)
    print("interrupted: no output was written", file=sys.stderr)
    return 130


def _interrupted(exc: BaseException) -> bool:
    """Whether ``exc`` was caused by a KeyboardInterrupt (through its chain of causes and contexts)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def field_docs(cls) -> dict[str, str]:
    """The attribute docstrings of a dataclass (the string literal after each field), for ``--help``."""
    import ast
    import inspect
    import textwrap

    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):
        return {}
    body = tree.body[0].body
    docs = {}
    for node, after in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def add_dataclass_options(parser: argparse.ArgumentParser, cls, prefix: str = "", skip: tuple[str, ...] = (),
                          group: str | None = None, flags: bool = False) -> None:
    """One ``--option`` per dataclass field: its type from the default (None: a string; booleans take
    true/false, or with ``flags`` are ``--name/--no-name`` switches), its help from the field's docstring."""
    docs = field_docs(cls)
    target = parser.add_argument_group(group) if group else parser
    for f in cls.__dataclass_fields__.values():
        if f.name in skip:
            continue
        kind = str if f.default is None else type(f.default)
        if flags and kind is bool:
            target.add_argument(f"--{prefix}{f.name.replace('_', '-')}", action=argparse.BooleanOptionalAction,
                                default=f.default, dest=f"{prefix}{f.name}".replace("-", "_"),
                                help=(docs.get(f.name, "") + " (default: %(default)s)").strip())
            continue
        target.add_argument(f"--{prefix}{f.name.replace('_', '-')}", type=as_bool if kind is bool else kind,
                            default=f.default, metavar="BOOL" if kind is bool else None, dest=f"{prefix}{f.name}".replace("-", "_"),
                            help=(docs.get(f.name, "") + " (default: %(default)s)").strip())


def as_bool(text: str) -> bool:
    """An option's true/false word (1/0, true/false, yes/no, on/off); anything else is an argparse error."""
    word = text.strip().lower()
    if word in ("1", "true", "yes", "on"):
        return True
    if word in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


class OneLineParser(argparse.ArgumentParser):
    """argparse whose errors become an :class:`InputError` (one line, exit code 2 through :func:`run_cli`)."""

    def error(self, message):
        raise InputError(f"{self.prog}: {message}")
