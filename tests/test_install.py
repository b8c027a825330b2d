"""`dtxd service install`: the unit for this venv, the udev rules and the config, checked by systemd's own tools."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from dtxd import install
from dtxd.cli import main
from dtxd.install import CONFIG, RULES, UNIT, Service

ANALYZE = shutil.which("systemd-analyze")


def test_install_writes_the_unit_for_this_venv_the_rules_and_a_missing_config(tmp_path: Path) -> None:
    assert main(["service", "install", "--root", str(tmp_path), "--user", "robot", "--adapter-serial", "FT4NQ1"]) == 0
    unit = (tmp_path / UNIT).read_text()
    assert f"ExecStart={Path(sys.executable).parent / 'dtxd'} run --config /etc/dtxd/dtxd.toml" in unit
    assert "User=robot" in unit and "RestartPreventExitStatus=65 78" in unit
    assert not re.search("@(dtxd|user|config)@", unit)  # every placeholder filled
    rules = (tmp_path / RULES).read_text()
    assert 'ATTRS{serial}=="FT4NQ1"' in rules and 'SYMLINK+="dynamixel", TAG+="systemd"' in rules
    assert "0b07" in rules and "0b3a" in rules and "0b5c" in rules  # D435, D435i, D455
    assert (tmp_path / CONFIG).read_text() == (Path(install.assets.path("systemd/dtxd.toml"))).read_text()


def test_install_keeps_an_edited_config_and_uninstall_removes_the_rest(tmp_path: Path) -> None:
    config = tmp_path / CONFIG
    config.parent.mkdir(parents=True)
    config.write_text('[robot]\nid = "arm1"\n')
    assert main(["service", "install", "--root", str(tmp_path)]) == 0
    assert config.read_text() == '[robot]\nid = "arm1"\n'
    assert "ATTRS{serial}" not in (tmp_path / RULES).read_text()  # no serial given: any U2D2
    assert main(["service", "uninstall", "--root", str(tmp_path)]) == 0
    assert not (tmp_path / UNIT).exists() and not (tmp_path / RULES).exists() and config.exists()


def test_print_shows_the_files_and_writes_nothing(tmp_path: Path, capsys) -> None:
    assert main(["service", "install", "--print", "--root", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "# /etc/systemd/system/dtxd.service" in out and "DevicePolicy=closed" in out
    assert not any(tmp_path.iterdir())


def test_an_unwritable_root_is_one_line_naming_the_file(tmp_path: Path, capsys) -> None:
    root = tmp_path / "a-file"
    root.write_text("")
    assert main(["service", "install", "--root", str(root)]) == 73  # EX_CANTCREAT
    err = capsys.readouterr().err.strip()
    assert err.startswith("dtxd: error: cannot write") and "a-file" in err and "\n" not in err


@pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed")
def test_systemd_accepts_the_unit_and_scores_its_exposure_at_most_4_5(tmp_path: Path) -> None:
    path = tmp_path / "dtxd.service"
    path.write_text(install.unit(Service()))
    verify = subprocess.run([ANALYZE, "verify", str(path)], capture_output=True, text=True, timeout=60)
    problems = [line for line in verify.stderr.splitlines() if "dtxd.service" in line]
    assert verify.returncode == 0 and not problems, verify.stderr
    security = subprocess.run(
        [ANALYZE, "security", "--offline=true", str(path)], capture_output=True, text=True, timeout=60
    )
    score = float(re.search(r"Overall exposure level for dtxd.service: ([\d.]+)", security.stdout)[1])
    assert score <= 4.5, security.stdout[-2000:]
