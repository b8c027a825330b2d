"""Issue 33, section 2 item 6: an unwritable `[daemon] state_dir` is checked at start.

The daemon used to arm without a warning, status said `estop_latch.ok: true`, and after a crash
and a restart it came back in `run`. Now it refuses to start, naming the key, exit 78, as it
does for `[daemon] record`. A path under a regular file: no one can make a folder there, root
included.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import pytest

from dtxd.config import Config, ConfigError, DaemonConfig
from dtxd.daemon.service import Daemon


def test_the_daemon_refuses_a_state_dir_it_cannot_write_naming_the_key(tmp_path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    cfg = dataclasses.replace(Config(), daemon=DaemonConfig(state_dir=str(blocker / "state")))
    with pytest.raises(ConfigError, match=r"\[daemon\] state_dir = '.*a-file/state': cannot write there"):
        Daemon(cfg, sim=True)
    ok = dataclasses.replace(Config(), daemon=DaemonConfig(state_dir=str(tmp_path / "new" / "state")))
    assert Daemon(ok, sim=True).safety.latch.path.parent == tmp_path / "new" / "state"  # made


def test_dtxd_run_exits_78_before_it_arms(tmp_path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    path = tmp_path / "dtxd.toml"
    path.write_text(f'[daemon]\nstate_dir = "{blocker / "state"}"\n')
    argv = [sys.executable, "-m", "dtxd.cli", "--config", str(path), "run", "--sim", "--seconds", "1"]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert r.returncode == 78, r.stderr
    assert "[daemon] state_dir" in r.stderr and "cannot write there" in r.stderr
