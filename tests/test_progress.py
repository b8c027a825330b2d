"""Progress bars: drawn by tqdm on a terminal; off one, only the lines written above them."""

from __future__ import annotations

import io
import sys

import pytest

from dtxd import progress


class Terminal(io.StringIO):
    """A stderr that says it is a terminal."""

    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize("tty", [True, False])
def test_collect_draws_a_bar_on_a_terminal_and_a_line_per_tenth_off_one(monkeypatch, tty: bool) -> None:
    err = Terminal() if tty else io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    with progress.ticks("collect") as show:
        for done in range(1, 31):
            show(done, 30, {"hits": 2, "overruns": 0})
    text = err.getvalue()
    if tty:
        assert "collect" in text and "30/30" in text and "hits=2" in text
        assert "steps (" not in text
    else:
        lines = text.splitlines()
        assert lines[0] == "collect 3/30 steps (hits 2, overruns 0)" and lines[-1].startswith("collect 30/30 ")
        assert len(lines) == 10


def test_a_line_written_above_a_silent_bar_still_prints(monkeypatch) -> None:
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    with progress.bar(3, "eval", "run") as bar:
        bar.write("eval [1/3] done", file=sys.stderr)
        bar.update()
    assert err.getvalue() == "eval [1/3] done\n"
