"""Progress of long work: a live bar on a terminal, a line at intervals in a log.

Rich draws bars and spinners only on a terminal; in a CI log or ``2> run.log`` it would print
nothing until the end. :class:`Reporter` prints there instead a line when a stage starts and ends,
and every ``interval_s`` seconds in between (from a heartbeat thread when the work itself reports
nothing for that long): elapsed time, stage, count and what it is doing.
"""

from __future__ import annotations

import threading
import time

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

__all__ = ["Reporter"]


class Reporter:
    """Stages of work with an optional count, shown on ``console`` (stderr).

    Parameters
    ----------
    console : rich Console
    interval_s : float
        Seconds between two lines when the console is not a terminal.
    live : bool or None
        Force the terminal display on or off (None: the console's ``is_terminal``).

    Examples
    --------
    >>> import io
    >>> c = Console(file=io.StringIO(), force_terminal=False, soft_wrap=True)
    >>> with Reporter(c, interval_s=0.0) as rep:
    ...     rep.stage("reconstructing", total=2)
    ...     rep.advance(label="frame a")
    ...     rep.advance(label="frame b")
    >>> [line.split(" s  ", 1)[1] for line in c.file.getvalue().splitlines()]
    ['reconstructing: 0/2', 'reconstructing: 1/2 frame a', 'reconstructing: 2/2 frame b', 'reconstructing: done (2/2)']
    """

    def __init__(self, console: Console, interval_s: float = 10.0, live: bool | None = None):
        self.console = console
        self.interval_s = float(interval_s)
        self.live = console.is_terminal if live is None else live
        self._progress: Progress | None = None
        self._task = None
        self._t0 = time.monotonic()
        self._last_line = -float("inf")
        self._stage = ""
        self._label = ""
        self._done = 0
        self._total: int | None = None
        self._lock = threading.Lock()  # the heartbeat prints from its own thread
        self._stop = threading.Event()
        self._heart: threading.Thread | None = None

    # ------------------------------------------------------------------ context
    def __enter__(self) -> Reporter:
        if self.live:
            self._progress = Progress(SpinnerColumn(), TextColumn("{task.description:<40}"), BarColumn(),
                                      MofNCompleteColumn(), TimeElapsedColumn(), console=self.console,
                                      transient=True)
            self._progress.__enter__()
        elif self.interval_s > 0:
            self._heart = threading.Thread(target=self._beat, name="endo3d-progress", daemon=True)
            self._heart.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._heart is not None:
            self._heart.join()
        self._end_stage(failed=exc[0] is not None)
        if self._progress is not None:
            self._progress.__exit__(*exc)
            self._progress = None

    def _beat(self) -> None:
        while not self._stop.wait(min(1.0, self.interval_s)):
            with self._lock:
                if self._stage and time.monotonic() - self._last_line >= self.interval_s:
                    self._line()

    # ------------------------------------------------------------------ the stages
    def stage(self, name: str, total: int | None = None) -> None:
        """Start a stage (ending the one before); ``total``: how many steps it has, if known."""
        with self._lock:
            self._start(name, total)

    def _start(self, name: str, total: int | None) -> None:
        self._end_stage()
        self._stage, self._label, self._done, self._total = name, "", 0, total
        if self._progress is not None:
            self._task = self._progress.add_task(name, total=total)
        else:
            self._line()

    def advance(self, n: int = 1, label: str | None = None) -> None:
        """``n`` more steps done; ``label`` says what the last one was."""
        with self._lock:
            self._done += n
            self._update(label, None, None)

    def update(self, label: str | None = None, done: int | None = None, total: int | None = None) -> None:
        """What the stage is doing now, and optionally its count and total."""
        with self._lock:
            self._update(label, done, total)

    def _update(self, label: str | None, done: int | None, total: int | None) -> None:
        if label is not None:
            self._label = label
        if done is not None:
            self._done = done
        if total is not None:
            self._total = total
        if self._progress is not None and self._task is not None:
            desc = f"{self._stage}: {self._label}" if self._label else self._stage
            self._progress.update(self._task, description=desc, completed=self._done, total=self._total)
        elif time.monotonic() - self._last_line >= self.interval_s:
            self._line()

    def _count(self) -> str:
        if self._total:
            return f"{self._done}/{self._total}"
        return str(self._done) if self._done else ""

    def _line(self, text: str | None = None) -> None:
        self._last_line = time.monotonic()
        if text is None:
            parts = [p for p in (self._count(), self._label) if p]
            text = f"{self._stage}: {' '.join(parts)}" if parts else self._stage
        self.console.print(f"{self._last_line - self._t0:7.1f} s  {text}", highlight=False, markup=False)

    def _end_stage(self, failed: bool = False) -> None:
        if not self._stage:
            return
        if self._progress is not None and self._task is not None:
            self._progress.remove_task(self._task)
            self._task = None
        elif not failed:
            count = self._count()
            self._line(f"{self._stage}: done" + (f" ({count})" if count else ""))
        self._stage = ""
