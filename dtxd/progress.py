"""Progress bars (tqdm) for collect, train and eval: drawn on a terminal, silent when stderr is not one.

Off a terminal, train and eval print a line per epoch or run instead (`bar.write`), and collect
one per tenth of its steps.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator

from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm


def on_terminal() -> bool:
    """Whether stderr is a terminal (a person watching), not a log file, a pipe or the journal."""
    return sys.stderr.isatty()


def bar(total: int, desc: str, unit: str) -> tqdm:
    """A bar on stderr, disabled (draws nothing) off a terminal; `bar.write` prints a line above it either way."""
    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, disable=not on_terminal(), dynamic_ncols=True)


@contextlib.contextmanager
def bars() -> Iterator[None]:
    """While bars are drawn, log lines are printed above them instead of through them."""
    with logging_redirect_tqdm():
        yield


@contextlib.contextmanager
def ticks(desc: str, every: int = 15) -> Iterator[Callable[[int, int, dict], None]]:
    """A progress callback (steps done, total, counters) for `dtxd collect`, redrawn every `every` steps."""
    shown: list[tqdm] = []

    def show(done: int, total: int, counters: dict) -> None:
        if not shown:
            shown.append(bar(total, desc, "step"))
        if not on_terminal() and (done % max(total // 10, 1) == 0 or done == total):
            counts = ", ".join(f"{k} {v}" for k, v in counters.items())
            shown[0].write(f"{desc} {done}/{total} steps ({counts})", file=sys.stderr)
        if done % every and done != total:
            return
        b = shown[0]
        b.set_postfix(counters, refresh=False)
        b.update(done - b.n)

    with bars():
        try:
            yield show
        finally:
            for b in shown:
                b.close()
