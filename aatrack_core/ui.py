"""One console for the whole project, and progress bars for long loops."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

T = TypeVar("T")

console = Console(stderr=True, highlight=False)
out = Console(highlight=False)


def quiet() -> bool:
    return os.environ.get("AATRACK_QUIET", "") not in ("", "0")


def progress(items: Iterable[T], description: str, total: int | None = None) -> Iterator[T]:
    """Iterate with a progress bar on the terminal (silent when not a terminal or quiet)."""
    if total is None:
        try:
            total = len(items)  # type: ignore[arg-type]
        except TypeError:
            total = None
    if quiet() or not sys.stderr.isatty() or os.environ.get("AATRACK_NO_PROGRESS", "") not in ("", "0"):
        yield from items
        return
    cols = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn()]
    with Progress(*cols, console=console, transient=False) as p:
        task = p.add_task(description, total=total)
        for x in items:
            yield x
            p.advance(task)


def info(msg: str) -> None:
    if not quiet():
        console.print(msg)
