"""What every command line tool shows a person: one console, one kind of progress bar.

Everything goes to stderr so that stdout stays free for tables a user may redirect. Bars
are drawn only on a terminal; logs and CI get the summary lines alone.
"""
from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterable

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

console = Console(stderr=True)

# progress(done, total, note): what a long function reports; None when nobody listens.
ProgressFn = Callable[[int, int | None, str], None]


def say(text: str) -> None:
    """One plain line (paths stay whole to be copied; no markup, no highlighting)."""
    console.print(escape(text), soft_wrap=True, highlight=False)


def error(prog: str, message: str) -> None:
    """The one line a bad input gets: ``prog: error: message``."""
    console.print(f"{prog}: error: {escape(message)}", style="red", soft_wrap=True, highlight=False)


class Bars:
    """Progress bars, one line per label: spinner, label, bar, done/total, elapsed, a note.

    ``with Bars() as bars: bars.update("optimize", 3, 150, "loss 0.1")``; a label's bar is
    made on first use. ``reporter(label)`` gives a :data:`ProgressFn` for one label.
    """

    def __init__(self, transient: bool = True):
        self.progress = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TimeElapsedColumn(), TextColumn("{task.fields[note]}"), console=console,
                                 transient=transient, disable=not console.is_terminal)
        self._tasks: dict[str, int] = {}

    def __enter__(self) -> "Bars":
        self.progress.start()
        return self

    def __exit__(self, *exc) -> None:
        self.progress.stop()

    def _task(self, label: str, total: int | None = None) -> int:
        if label not in self._tasks:
            self._tasks[label] = self.progress.add_task(label, total=total, note="")
        return self._tasks[label]

    def update(self, label: str, done: int | None = None, total: int | None = None, note: str = "") -> None:
        task = self._task(label, total)
        self.progress.update(task, completed=done, total=total, note=note)

    def advance(self, label: str, total: int | None = None) -> None:
        self.progress.advance(self._task(label, total))

    def reporter(self, label: str) -> ProgressFn:
        return lambda done, total, note="": self.update(label, done, total, note)

    def track(self, items: Iterable, label: str, total: int):
        task = self._task(label, total)
        for item in items:
            yield item
            self.progress.advance(task)

    @contextmanager
    def step(self, label: str):
        """A spinner around one long step without a count."""
        task = self._task(label)
        try:
            yield
        finally:
            self.progress.update(task, total=1, completed=1)


@contextmanager
def native_output_to(path: Path):
    """Send what C libraries print (FFmpeg, glog) to ``path`` instead of the terminal.

    Python-level streams are flushed first and left alone; only file descriptors 1 and 2 are
    redirected, since native code writes to them directly.
    """
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    with open(path, "ab") as log:
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
        try:
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
