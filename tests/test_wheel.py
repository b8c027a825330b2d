"""The wheel works outside the clone: built, installed into a venv of its own and run from an empty folder.

The new venv takes dtxd from the wheel and nothing from the checkout. Its other dependencies
come from the dev venv through a path file (not as a site folder, so the checkout's editable
install stays out), which keeps the test to seconds instead of a download of torch.
"""

from __future__ import annotations

import os
import re
import site
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest

from tests.support.cores import computing
from tests.support.loopback import free_port

ROOT = Path(__file__).resolve().parents[1]
BLOCK_REALSENSE = """
import sys
class _NoRealSense:  # as on aarch64, where pyrealsense2 has no wheels
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "pyrealsense2":
            raise ModuleNotFoundError("No module named 'pyrealsense2'", name="pyrealsense2")
sys.meta_path.insert(0, _NoRealSense())
"""


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    build = [sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--no-build-isolation", "-w", str(out)]
    with computing():  # pip keeps no clock: the core slot is free meanwhile
        subprocess.run(build, check=True, capture_output=True, timeout=300)
    (path,) = out.glob("dtxd-*.whl")
    return path


def _venv(folder: Path, wheel: Path, without_realsense: bool = False) -> Path:
    """`_install` with the core slot given up meanwhile: venv and pip keep no clock."""
    with computing():
        return _install(folder, wheel, without_realsense)


def _install(folder: Path, wheel: Path, without_realsense: bool) -> Path:
    """A venv with the wheel installed, the dev venv's packages on its path; its bin folder."""
    venv.create(folder, with_pip=False)
    py = folder / "bin" / "python"
    packages = Path(
        subprocess.check_output([py, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], text=True).strip()
    )
    (packages / "dev-venv.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    if without_realsense:
        (packages / "no_realsense.py").write_text(BLOCK_REALSENSE)
        (packages / "no-realsense.pth").write_text("import no_realsense\n")
    install = [sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index", str(wheel)]
    subprocess.run(install, check=True, capture_output=True, timeout=300)
    return folder / "bin"


def _run(bin_dir: Path, cwd: Path, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = f"{bin_dir}:{env['PATH']}"
    return subprocess.run([bin_dir / "dtxd", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def _landed(stderr: str) -> tuple[int, int]:
    """Asked and landed hits of the last status line."""
    asked, landed = re.findall(r"asked (\d+), landed (\d+)", stderr)[-1]
    return int(asked), int(landed)


@pytest.mark.slow
def test_the_installed_wheel_strikes_constant_targets_from_an_empty_folder(wheel: Path, tmp_path: Path) -> None:
    bin_dir = _venv(tmp_path / "venv", wheel)
    empty = tmp_path / "empty"
    empty.mkdir()
    where = _run(bin_dir, empty, "--version")
    assert where.returncode == 0, where.stderr
    origin = subprocess.check_output(
        [bin_dir / "python", "-c", "import dtxd; print(dtxd.__file__)"], cwd=empty, text=True
    )
    assert str(tmp_path / "venv") in origin and str(ROOT) not in origin  # the wheel's dtxd, not the checkout's
    cfg = tmp_path / "dtxd.toml"  # only the endpoint: the model and everything else are the wheel's defaults
    cfg.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n')
    done = _run(bin_dir, empty, "--config", str(cfg), "run", "--sim", "--seconds", "20", "--status-every", "5")
    assert done.returncode == 0, done.stderr[-3000:]
    asked, landed = _landed(done.stderr)
    assert asked >= 6 and landed >= asked - 2, done.stderr[-2000:]  # a Constant target every 2 s
    assert not any(empty.iterdir())  # nothing written into the working folder


@pytest.mark.slow
def test_without_pyrealsense2_the_default_drums_on_the_servo_and_mic_twins(wheel: Path, tmp_path: Path) -> None:
    bin_dir = _venv(tmp_path / "venv", wheel, without_realsense=True)
    hidden = subprocess.run([bin_dir / "python", "-c", "import pyrealsense2"], capture_output=True, text=True)
    assert hidden.returncode != 0 and "No module named 'pyrealsense2'" in hidden.stderr
    cfg = tmp_path / "dtxd.toml"
    cfg.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n')
    done = _run(bin_dir, tmp_path, "--config", str(cfg), "run", "--sim", "--seconds", "15", "--status-every", "5")
    assert done.returncode == 0, done.stderr[-3000:]
    assert "opened 640x480" not in done.stderr  # the default 1- needs no camera
    asked, landed = _landed(done.stderr)
    assert asked >= 4 and landed >= asked - 2, done.stderr[-2000:]
    # A model that sees images cannot run there: one line naming the extra, EX_UNAVAILABLE.
    sees = tmp_path / "sees.toml"
    sees.write_text(f'[daemon]\nmodel = "{ROOT / "models" / "dtxnet-3+.pt"}"\n')
    refused = _run(bin_dir, tmp_path, "--config", str(sees), "run", "--sim", "--seconds", "5")
    assert refused.returncode == 69 and "pip install 'dtxd[camera]'" in refused.stderr.splitlines()[-1]


@pytest.mark.slow
def test_the_wheel_installs_dtxd_alone_with_every_module_of_the_tree(wheel: Path, tmp_path: Path) -> None:
    """Only `dtxd` lands in site-packages (drivers and the twins as dtxd.drivers, dtxd.sim), with every module."""
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops == {"dtxd", f"{wheel.name.split('-')[0]}-{wheel.name.split('-')[1]}.dist-info"}, tops
    tree = {str(p.relative_to(ROOT)) for p in (ROOT / "dtxd").rglob("*.py") if "__pycache__" not in p.parts}
    assert tree - set(names) == set()  # a package missing from pyproject's list would be missed here
    bin_dir = _venv(tmp_path / "venv", wheel)
    packages = Path(
        subprocess.check_output([bin_dir / "python", "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"])
        .decode()
        .strip()
    )
    installed = {p.name for p in packages.iterdir() if not p.name.endswith((".pth", ".dist-info"))}
    assert installed == {"dtxd"}, installed  # beside the .pth of the dev venv's packages and the record
    run = [bin_dir / "python", "-c", "import dtxd.drivers.xm430, dtxd.sim.rig; print(dtxd.sim.rig.__file__)"]
    assert str(packages / "dtxd" / "sim" / "rig.py") in subprocess.check_output(run, cwd=tmp_path, text=True)
