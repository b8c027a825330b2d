"""Logs under systemd carry their priority and no time of their own; --log-level and log_level set the level."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

COLLECT = ["collect", "--sim", "--lockstep", "--steps", "3"]


def _journal_run(args: list[str], tmp_path: Path) -> list[str]:
    """Run dtxd with stderr on a pipe that JOURNAL_STREAM names, as systemd connects a unit to the journal."""
    read, write = os.pipe()
    st = os.fstat(write)
    env = {**os.environ, "JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
    tmp_path.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "dtxd.cli", *args, "--out", str(tmp_path / "run.zarr")]
    proc = subprocess.Popen(cmd, stderr=write, stdout=subprocess.DEVNULL, env=env, cwd=tmp_path)
    os.close(write)
    with os.fdopen(read) as err:
        lines = err.read().splitlines()
    assert proc.wait(timeout=120) == 0, lines[-20:]
    return lines


def test_under_the_journal_every_line_starts_with_its_priority_and_has_no_time_of_its_own(tmp_path: Path) -> None:
    lines = [line for line in _journal_run(["--log-level", "debug", *COLLECT], tmp_path) if line.strip()]
    logged = [line for line in lines if re.match(r"<[0-7]>", line)]
    assert logged and any(line.startswith("<6>dtxd.offline.collect: ") for line in logged)  # info is 6
    assert not any(re.search(r"\d\d:\d\d:\d\d", line) for line in logged)  # journald stamps the time
    assert any(line.startswith("<7>") for line in logged)  # debug lines at debug priority


@pytest.mark.slow
def test_the_level_comes_from_the_option_then_the_config(tmp_path: Path) -> None:
    quiet = _journal_run(["--log-level", "warning", *COLLECT], tmp_path / "a")
    assert not any(line.startswith(("<6>", "<7>")) for line in quiet)
    cfg = tmp_path / "dtxd.toml"
    cfg.write_text('[daemon]\nlog_level = "warning"\n')
    from_file = _journal_run(["--config", str(cfg), *COLLECT], tmp_path / "b")
    assert not any(line.startswith("<6>") for line in from_file)
    loud = _journal_run(["--config", str(cfg), "--log-level", "info", *COLLECT], tmp_path / "c")
    assert any(line.startswith("<6>") for line in loud)


def test_off_the_journal_lines_keep_their_time_and_level(tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "dtxd.cli", *COLLECT, "--out", str(tmp_path / "run.zarr")]
    env = {k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"}
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0 and re.search(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d+ INFO dtxd", done.stderr, re.M)
