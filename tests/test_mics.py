"""Issue 32, "Bring-up": `dtxd mics` lists the audio inputs sounddevice sees, marking the one `[mic] device` selects.

The microphone twin (`sim.mic_twin.MicTwin`, an ALSA capture device on a FIFO) is plugged in as
a USB microphone is: visible to processes started with the ALSA configuration it sets. The
command runs in a process of its own, as the builder runs it.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from dtxd.sim.mic_twin import MicTwin
from tests.support.twin_robot import DTXD


@pytest.fixture(scope="module")
def twin() -> Iterator[MicTwin]:
    with MicTwin(48_000, name="dtxd_mics_test") as t:
        yield t


def _mics(tmp_path: Path, device: str | None) -> subprocess.CompletedProcess:
    config = tmp_path / "dtxd.toml"
    config.write_text("" if device is None else f'[mic]\ndevice = "{device}"\n')
    cmd = [*DTXD, "--config", str(config), "mics"]
    return subprocess.run(cmd, env=dict(os.environ), capture_output=True, text=True, timeout=60)


def _devices(r: subprocess.CompletedProcess) -> list[str]:
    return [line for line in r.stdout.splitlines() if line[:1] in ("*", " ")]


def test_mics_lists_the_inputs_and_marks_the_configured_one(twin: MicTwin, tmp_path: Path) -> None:
    r = _mics(tmp_path, twin.device_name)
    assert r.returncode == 0, r.stderr
    devices = _devices(r)
    marked = [line for line in devices if line.startswith("*")]
    assert len(marked) == 1 and "'dtxd_mics_test'" in marked[0], r.stdout
    # index, name, channels, default rate, host API
    index, name, channels, _, rate, _, api = marked[0][1:].split(maxsplit=6)
    assert int(index) >= 0 and name == "'dtxd_mics_test'" and int(channels) >= 1 and api == "ALSA", marked
    assert rate == "48000" or float(rate) > 0
    assert r.stdout.splitlines()[-1] == "the daemon opens the one marked *: [mic] device = 'dtxd_mics_test'"

    r = _mics(tmp_path, "mics_te")  # a unique part of a name selects it, as the driver takes it
    assert r.returncode == 0, r.stderr
    assert [line for line in _devices(r) if line.startswith("*")] == marked


def test_a_device_that_selects_nothing_lists_the_inputs_and_says_so_in_one_line(twin: MicTwin, tmp_path: Path) -> None:
    r = _mics(tmp_path, "no such microphone")
    assert r.returncode == 69, r.stderr
    assert any("'dtxd_mics_test'" in line for line in _devices(r)), r.stdout
    assert not any(line.startswith("*") for line in _devices(r))
    errors = [x for x in r.stderr.splitlines() if x.startswith("dtxd: error:") or "Traceback" in x]
    assert len(errors) == 1 and "[mic] device = 'no such microphone' selects no single device" in errors[0], r.stderr
