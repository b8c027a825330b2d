"""Logs under systemd carry their priority and no time of their own; --log-level and log_level set the level."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.batch  # lockstep and computation only: no clock, no time bound

COLLECT = ["collect", "--sim", "--lockstep", "--steps", "3"]


def _journal_start(args: list[str], tmp_path: Path) -> tuple[subprocess.Popen, Path]:
    """Start dtxd with stderr on a file that JOURNAL_STREAM names, as systemd connects a unit to the journal."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    log = tmp_path / "stderr"
    with log.open("w") as err:
        st = os.fstat(err.fileno())
        env = {**os.environ, "JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
        cmd = [sys.executable, "-m", "dtxd.cli", *args, "--out", str(tmp_path / "run.zarr")]
        return subprocess.Popen(cmd, stderr=err, stdout=subprocess.DEVNULL, env=env, cwd=tmp_path), log


def _journal_lines(started: tuple[subprocess.Popen, Path]) -> list[str]:
    """The lines a run that `_journal_start` started wrote, once it has ended."""
    proc, log = started
    proc.wait(timeout=120)
    lines = log.read_text().splitlines()
    assert proc.returncode == 0, lines[-20:]
    return lines


def _journal_run(args: list[str], tmp_path: Path) -> list[str]:
    return _journal_lines(_journal_start(args, tmp_path))


@pytest.mark.slow
def test_under_the_journal_every_line_starts_with_its_priority_and_has_no_time_of_its_own(tmp_path: Path) -> None:
    lines = [line for line in _journal_run(["--log-level", "debug", *COLLECT], tmp_path) if line.strip()]
    logged = [line for line in lines if re.match(r"<[0-7]>", line)]
    assert logged and any(line.startswith("<6>dtxd.offline.collect: ") for line in logged)  # info is 6
    assert not any(re.search(r"\d\d:\d\d:\d\d", line) for line in logged)  # journald stamps the time
    assert any(line.startswith("<7>") for line in logged)  # debug lines at debug priority


@pytest.mark.slow
def test_the_level_comes_from_the_option_then_the_config(tmp_path: Path) -> None:
    cfg = tmp_path / "dtxd.toml"
    cfg.write_text('[daemon]\nlog_level = "warning"\n')
    runs = {  # side by side: each is seconds of imports
        "option": _journal_start(["--log-level", "warning", *COLLECT], tmp_path / "a"),
        "file": _journal_start(["--config", str(cfg), *COLLECT], tmp_path / "b"),
        "both": _journal_start(["--config", str(cfg), "--log-level", "info", *COLLECT], tmp_path / "c"),
    }
    quiet, from_file, loud = (_journal_lines(runs[k]) for k in ("option", "file", "both"))
    assert not any(line.startswith(("<6>", "<7>")) for line in quiet)
    assert not any(line.startswith("<6>") for line in from_file)
    assert any(line.startswith("<6>") for line in loud)


@pytest.mark.slow
def test_off_the_journal_lines_keep_their_time_and_level(tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "dtxd.cli", *COLLECT, "--out", str(tmp_path / "run.zarr")]
    env = {k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"}
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0 and re.search(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d+ INFO dtxd", done.stderr, re.M)
