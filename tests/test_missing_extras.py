"""An install without one of the optional extras: one line naming the extra to install, exit 69 (issue 32)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.loopback import free_port

ROOT = Path(__file__).parents[1]
# The package made absent in the child, as on an install without its extra (a finder ahead of the
# real one: an import of it fails as it would, nothing of dtxd's is replaced).
RUN = """
import sys
class _Absent:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == {module!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
sys.meta_path.insert(0, _Absent())
from dtxd.cli import main
sys.exit(main({argv!r}))
"""


def _without(module: str, argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    code = RUN.format(module=module, argv=argv)
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize(
    ("module", "extra", "argv"),
    [
        ("mujoco", "sim", ["run", "--sim", "--seconds", "1"]),
        ("mido", "midi", ["play", str(ROOT / "docs" / "examples" / "wadaiko-duet.mid")]),
        ("rerun", "view", ["view", "--save", "out.rrd", "--seconds", "1"]),
        ("pyrealsense2", "camera", ["cameras"]),
    ],
)
def test_a_missing_extra_is_one_line_naming_it_and_exit_69(tmp_path: Path, module: str, extra: str, argv) -> None:
    (tmp_path / "dtxd.toml").write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n')
    done = _without(module, ["--config", str(tmp_path / "dtxd.toml"), *argv], tmp_path)
    assert done.returncode == 69, done.stderr[-2000:]
    lines = done.stderr.strip().splitlines()
    assert "Traceback" not in done.stderr and f"pip install 'dtxd[{extra}]'" in lines[-1], done.stderr[-2000:]


def test_a_missing_module_that_is_no_extra_stays_a_bug_with_its_traceback(tmp_path: Path) -> None:
    done = _without("dynamixel_sdk", ["scan", "--port", "/dev/null"], tmp_path)  # a core dependency: a broken install
    assert done.returncode == 1 and "Traceback" in done.stderr
