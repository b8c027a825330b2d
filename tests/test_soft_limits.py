"""Issue 33, section 2 item 3: soft limits beyond the hard stops, and a ready pose outside the soft limits.

`[babble] theta_min/theta_max` (the safety layer's soft limits) at +-3.1 rad were accepted, and
the shoulder rested on its hard stop (-1.82 rad) in `run` with an excursion of 0 reported. Now
they must lie inside the joints' physical range less SOFT_MARGIN (0.05 rad inside the twin's hard
stops), and `[planner] ready_pose` inside the soft limits; refused at load naming the key, exit 78.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from dtxd.config import ConfigError, load
from dtxd.control.safety import SafetyConfig
from dtxd.dtxnet.config import PHYSICAL_MAX, PHYSICAL_MIN, SOFT_MARGIN
from dtxd.sim.params import WorldParams


@pytest.mark.parametrize(
    ("babble", "key"),
    [
        ("theta_min = [-3.1, -3.1]\ntheta_max = [3.1, 3.1]", r"babble\.theta_min\[0\] = -3\.1 rad"),
        ("theta_max = [1.9, 1.5]", r"babble\.theta_max\[0\] = 1\.9 rad"),  # past the shoulder's stop, 1.8
        ("theta_min = [-1.2, -2.4]", r"babble\.theta_min\[1\] = -2\.4 rad"),  # past the elbow's, -2.3
    ],
)
def test_soft_limits_beyond_the_hard_stops_are_refused_naming_the_key(tmp_path, babble: str, key: str) -> None:
    path = tmp_path / "dtxd.toml"
    path.write_text(f"[babble]\n{babble}\n")
    with pytest.raises(ConfigError, match=key + " is outside the .*physical range"):
        load(path)


def test_the_bound_lies_inside_the_twins_hard_stops_and_holds_the_default_limits(tmp_path) -> None:
    p, c = WorldParams(), SafetyConfig()
    for i, (stop_lo, stop_hi) in enumerate((p.shoulder_range, p.elbow_range)):
        lo, hi = PHYSICAL_MIN[i] + SOFT_MARGIN, PHYSICAL_MAX[i] - SOFT_MARGIN
        assert stop_lo < lo <= c.theta_min[i] and c.theta_max[i] <= hi < stop_hi
    path = tmp_path / "dtxd.toml"
    path.write_text("[babble]\ntheta_min = [-1.75, -2.25]\ntheta_max = [1.75, 2.25]\n")  # the bound itself
    assert load(path).babble.theta_max == (1.75, 2.25)
    with pytest.raises(ValueError, match=r"safety\.theta_max\[0\] = 3\.1 rad"):
        SafetyConfig(theta_max=(3.1, 1.5))


@pytest.mark.parametrize("pose", ["[3.0, -3.0]", "[0.7, 0.0]", "[0.0, -1.6]"])
def test_a_ready_pose_outside_the_soft_limits_is_refused_naming_the_key(tmp_path, pose: str) -> None:
    path = tmp_path / "dtxd.toml"
    path.write_text(f"[planner]\nready_pose = {pose}\n")
    with pytest.raises(ConfigError, match=r"planner\.ready_pose\[[01]\] = .* rad is outside the soft limits"):
        load(path)
    path.write_text("[planner]\nready_pose = [0.6, -1.5]\n")  # on them is inside
    assert load(path).planner.ready_pose == (0.6, -1.5)


def test_the_daemon_refuses_them_with_exit_78_before_it_arms(tmp_path) -> None:
    path = tmp_path / "dtxd.toml"
    path.write_text("[babble]\ntheta_min = [-3.1, -3.1]\ntheta_max = [3.1, 3.1]\n")
    argv = [sys.executable, "-m", "dtxd.cli", "--config", str(path), "run", "--sim", "--seconds", "1"]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert r.returncode == 78, r.stderr
    assert "babble.theta_min[0] = -3.1 rad" in r.stderr
