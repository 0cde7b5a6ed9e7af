"""Progress bars for long commands: a tqdm bar on stderr, or an object that does nothing.

One call gives a bar that every caller uses the same way, shown or not::

    from robq_sim.progress import progress_bar

    with progress_bar(total=6, desc="identify", unit="experiment") as bar:
        for experiment in experiments:
            ...
            bar.update()                  # one more done
            bar.set_postfix(failed=0)     # optional extra fields

``enabled``: True forces the bar on, False off; None (the default) follows the process
default that :func:`set_progress` sets (the command line's ``--quiet`` sets it off), and
otherwise shows the bar only when stderr is a terminal, so that piped or logged output
stays clean. Standard library only until a bar is shown (tqdm is imported then).

Off a terminal the command line asks for progress *lines* instead (``set_progress(None,
lines=True)``; not under ``--quiet``): a command still going after :data:`LINES_AFTER_S`
prints one line on stderr at each further tenth of its total, and at least every
:data:`LINES_EVERY_S`, e.g. ``robq-sim: arm/robust: 40% (800/2000 step), 12 s, ~18 s
left``, so a CI log shows a long run moving; a short command prints none.

:func:`notice` prints a message on its own line, clearing a bar that is being drawn.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any, Protocol

__all__ = ["LINES_AFTER_S", "LINES_EVERY_S", "LINES_FRACTION", "LineProgress", "NoBar",
           "Progress", "notice",
           "progress_bar", "progress_enabled", "progress_lines", "set_progress"]

#: The process default for ``enabled=None``: None = "stderr is a terminal".
_DEFAULT: bool | None = None
#: Progress lines off a terminal (the command line turns them on, ``--quiet`` off).
_LINES = False
#: Progress lines: none before this many seconds (a short command stays silent) ...
LINES_AFTER_S = 5.0
#: ... then one at each further tenth of the total ...
LINES_FRACTION = 0.1
#: ... and one at least this often (s), also when the total is unknown.
LINES_EVERY_S = 30.0


class Progress(Protocol):
    """What a caller may do with a bar (tqdm's names)."""

    def update(self, n: int = 1) -> Any: ...

    def set_postfix(self, **fields: Any) -> Any: ...

    def set_description(self, desc: str) -> Any: ...

    def close(self) -> Any: ...

    def __enter__(self) -> Progress: ...

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> Any: ...


class NoBar:
    """The bar when none is shown: every call does nothing."""

    def update(self, n: int = 1) -> None:
        pass

    def set_postfix(self, **fields: Any) -> None:
        pass

    def set_description(self, desc: str) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self) -> NoBar:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        pass


def _duration(s: float) -> str:
    s = max(0.0, s)
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"


class LineProgress:
    """Progress as plain lines on stderr (see the module docstring); ``clock``: seconds,
    monotonic (a fake one in tests)."""

    def __init__(self, total: int | None, desc: str, unit: str, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.total = total if total is not None and total > 0 else None
        self.desc, self.unit, self.clock = desc, unit, clock
        self.n = 0
        self.start = clock()
        self.last_line: float | None = None  # clock of the last line printed
        self.tenth = 0  # the tenths of the total already reported
        self.postfix = ""
        self.lines = 0

    def _line(self, now: float, final: bool = False) -> None:
        el = now - self.start
        if self.total is not None:
            pct = 100.0 * self.n / self.total
            text = f"{pct:.0f}% ({self.n}/{self.total} {self.unit}), {_duration(el)}"
            if 0 < self.n < self.total and not final:
                text += f", ~{_duration(el * (self.total - self.n) / self.n)} left"
        else:
            text = f"{self.n} {self.unit}, {_duration(el)}"
        if final:
            text = "done, " + text
        if self.postfix:
            text += f", {self.postfix}"
        print(f"robq-sim: {self.desc}: {text}", file=sys.stderr, flush=True)
        self.last_line = now
        self.lines += 1

    def update(self, n: int = 1) -> None:
        self.n += n
        now = self.clock()
        if now - self.start < LINES_AFTER_S:
            return
        due = self.last_line is None and self.total is None  # the first line of a counter
        if self.total is not None:
            tenth = min(10, math.floor(self.n / self.total / LINES_FRACTION + 1e-9))
            if tenth > self.tenth:
                self.tenth = tenth
                due = True
        since = now - (self.last_line if self.last_line is not None else self.start)
        if due or since >= LINES_EVERY_S:
            self._line(now)

    def set_postfix(self, **fields: Any) -> None:
        self.postfix = ", ".join(f"{k}={v}" for k, v in fields.items())

    def set_description(self, desc: str) -> None:
        self.desc = desc

    def close(self) -> None:
        """A last line, only when lines were printed (a short command stays silent)."""
        if self.lines:
            self._line(self.clock(), final=True)
            self.lines = 0

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def set_progress(enabled: bool | None, *, lines: bool = False) -> None:
    """Set the process default for bars created with ``enabled=None``.

    Parameters
    ----------
    enabled : bool or None
        False turns every bar off (``--quiet``), True on, None back to "only when stderr is
        a terminal".
    lines : bool, optional
        Where no bar is shown (stderr not a terminal) and ``enabled`` is not False, print
        progress lines instead (the module docstring); the command line sets it.
    """
    global _DEFAULT, _LINES
    _DEFAULT = enabled
    _LINES = bool(lines) and enabled is not False


def progress_enabled(enabled: bool | None = None) -> bool:
    """Whether a bar asked for with ``enabled`` is shown (see the module docstring)."""
    if enabled is not None:
        return bool(enabled)
    if _DEFAULT is not None:
        return _DEFAULT
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # replaced or closed stream
        return False


def progress_lines(enabled: bool | None = None) -> bool:
    """Whether a bar asked for with ``enabled`` prints progress lines instead (no bar shown,
    lines turned on by :func:`set_progress`, ``enabled`` not False)."""
    return enabled is None and _LINES and not progress_enabled(None)


def notice(text: str) -> None:
    """Print ``text`` on stderr on a line of its own: a tqdm bar being drawn is cleared
    first and drawn again below it (so the text is not glued onto the bar)."""
    tqdm_mod = sys.modules.get("tqdm")
    if tqdm_mod is not None and len(getattr(tqdm_mod.tqdm, "_instances", ())):
        tqdm_mod.tqdm.write(text, file=sys.stderr)
        return
    print(text, file=sys.stderr, flush=True)


def progress_bar(total: int | None, desc: str, unit: str = "it", *,
                 enabled: bool | None = None, leave: bool = False,
                 clock: Callable[[], float] = time.monotonic) -> Progress:
    """A tqdm bar on stderr with the rate and ETA, progress lines, or a no-op bar.

    Progress lines are printed where they are asked for off a terminal
    (:func:`progress_lines`); nothing is shown otherwise.

    Parameters
    ----------
    total : int or None
        The count at the end (None: unknown total, a counter).
    desc : str
        The bar's title.
    unit : str, optional
        What is counted (default ``"it"``).
    enabled : bool, optional
        True or False to force it; None (default) follows :func:`set_progress`, else shows
        it only when stderr is a terminal.
    leave : bool, optional
        Keep the finished bar on screen (default False: erase it, so the command's own final
        line stands alone).
    clock : callable, optional
        Seconds, monotonic, for the progress lines' timing (a fake one in tests).

    Returns
    -------
    Progress
        An object with tqdm's ``update(n)``, ``set_postfix(**fields)``,
        ``set_description(desc)`` and ``close()``; a context manager too.
    """
    if not progress_enabled(enabled):
        if progress_lines(enabled):
            return LineProgress(total, desc, unit, clock=clock)
        return NoBar()
    from tqdm import tqdm

    bar: Progress = tqdm(total=total, desc=desc, unit=unit, leave=leave, file=sys.stderr,
                         dynamic_ncols=True, smoothing=0.1)
    return bar
