"""Progress of long commands: a tqdm bar on a terminal, plain lines in a log.

``progress(total, desc)`` gives an object with tqdm's ``update(n)``, ``set_postfix(**kw)``,
``n``, ``close()`` and context-manager protocol. Where its stream (stderr by default) is a
terminal it is a tqdm bar; elsewhere (a log file, a pipe) a ``LineProgress``, which writes one
whole line at the start, each time another ``every`` of the total is done, and at the end::

    evaluate latent (noise 1): 16/32 episodes (50%), 41 s elapsed, 0.39 episodes/s, ETA 41 s

so a log gets readable lines instead of carriage-return redraws.
"""

from __future__ import annotations

import math
import sys
import time
from typing import IO, Any, Callable, Iterable, Iterator, TypeVar

T = TypeVar("T")


class LineProgress:
    """tqdm's interface as plain lines (see the module docstring).

    Args:
        total: items to do (> 0).
        desc: what is being done (the start of each line).
        initial: items already done (a resumed run); the rate counts only those done here.
        unit: the items' name, plural ("episodes").
        file: where lines go (flushed after each).
        every: fraction of ``total`` between lines (0.1: a line per 10%).
        clock: seconds, monotonic (time.monotonic; replaceable in tests).
    """

    def __init__(self, total: int, desc: str = "", initial: int = 0, unit: str = "it",
                 file: IO[str] | None = None, every: float = 0.1,
                 clock: Callable[[], float] = time.monotonic):
        if total < 1 or not 0 < every <= 1:
            raise ValueError(f"LineProgress: total = {total}, every = {every}; expected total >= 1"
                             " and 0 < every <= 1")
        self.total, self.desc, self.unit, self.n = total, desc, unit, initial
        self.file = sys.stderr if file is None else file
        self._initial, self._every, self._clock = initial, every, clock
        self._t0 = clock()
        self._postfix = ""
        self._shown = initial
        self._next = self._threshold(initial)
        self._write(f"{desc}: {initial}/{total} {unit}")

    def _threshold(self, n: int) -> int:
        """The first count past ``n`` that ends another ``every`` of the total."""
        step = self._every * self.total
        return min(self.total, max(n + 1, math.ceil((math.floor(n / step + 1e-9) + 1) * step)))

    def _write(self, line: str) -> None:
        self.file.write(line + "\n")
        self.file.flush()

    def line(self) -> str:
        """The line for the current count: done/total (%), elapsed, rate and ETA."""
        elapsed = self._clock() - self._t0
        done = self.n - self._initial
        rate = done / elapsed if elapsed > 0 else math.inf
        eta = (self.total - self.n) / rate if done > 0 else math.nan
        return (f"{self.desc}: {self.n}/{self.total} {self.unit} ({100 * self.n / self.total:.0f}%)"
                f", {elapsed:.0f} s elapsed, {rate:.3g} {self.unit}/s, ETA {eta:.0f} s"
                f"{self._postfix}")

    def update(self, n: int = 1) -> None:
        """``n`` more items done; a line when that passes the next ``every`` of the total."""
        self.n += n
        if self.n >= self._next:
            self._write(self.line())
            self._shown, self._next = self.n, self._threshold(self.n)

    def set_postfix(self, **values: Any) -> None:
        """``key=value`` pairs shown at the end of the following lines."""
        self._postfix = "".join(f", {k}={v}" for k, v in values.items())

    def close(self) -> None:
        """A last line, unless the last one shown has the final count."""
        if self.n != self._shown:
            self._write(self.line())
            self._shown = self.n

    def __enter__(self) -> "LineProgress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def iterate(items: Iterable[T], total: int, desc: str, unit: str = "it") -> Iterator[T]:
    """Yield ``items``, showing ``progress`` over ``total`` of them (none when ``total`` < 1:
    unknown)."""
    if total < 1:
        yield from items
        return
    with progress(total, desc, unit=unit) as bar:
        for item in items:
            yield item
            bar.update()


def progress(total: int, desc: str = "", initial: int = 0, unit: str = "it",
             disable: bool | None = None, file: IO[str] | None = None):
    """A progress display over ``total`` items: a tqdm bar where ``file`` (stderr) is a terminal,
    else a LineProgress. ``disable``: True shows nothing, False a tqdm bar even off a terminal,
    None (default) chooses by the terminal."""
    from tqdm.auto import tqdm

    file = sys.stderr if file is None else file
    if disable is None and not (hasattr(file, "isatty") and file.isatty()):
        return LineProgress(total, desc, initial, unit, file)
    return tqdm(total=total, initial=initial, desc=desc, unit=unit, disable=bool(disable),
                file=file, dynamic_ncols=True)
