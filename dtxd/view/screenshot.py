"""A PNG of the view of an .rrd recording, taken by rerun's own viewer running headless (docs/view.png).

    python -m dtxd.view.screenshot FILE.rrd OUT.png [--size 1920x1080]

It opens the recording in a headless viewer, puts the time cursor a few ticks before the last
hit (so the plan's bars show a target coming) and saves what the viewer draws. Without a GPU
the viewer renders on the CPU through Vulkan's lavapipe (Debian: mesa-vulkan-drivers).
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
import time
from pathlib import Path

import numpy as np
import rerun as rr

from dtxd.view.readback import times

BEFORE_HIT = 3  # ticks before the last hit: the target is in the horizon, the swing under way


def moment(rrd: Path) -> float:
    """The time (UNIX s) to show: BEFORE_HIT ticks before the last hit, else the end of the recording."""
    stamps = times(rrd)
    ticks = stamps.get("/o/measured", np.array([]))
    hits = stamps.get("/o/hits", np.array([]))
    if len(ticks) == 0:
        raise ValueError(f"{rrd}: no /o/measured in it; is it a recording of dtxd view?")
    if len(hits) == 0:
        return float(ticks[-1])
    i = int(np.searchsorted(ticks, hits[-1]))
    return float(ticks[max(0, i - BEFORE_HIT)])


def screenshot(rrd: Path, png: Path, size: str = "1920x1080") -> None:
    """Open `rrd` in a headless viewer and save its picture at `moment` into `png`."""
    here = Path(sys.executable).with_name("rerun")
    os.environ.setdefault("WGPU_BACKEND", "vulkan")  # lavapipe on a machine without a GPU; GL fails headless
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    viewer = rr.Viewer.spawn(
        headless=True,
        port=port,
        executable_path=str(here) if here.exists() else None,
        hide_welcome_screen=True,
        extra_args=["--window-size", size],
    )
    try:
        viewer.open(str(rrd.resolve()))
        viewer.set_time("time", timestamp=moment(rrd), play_state="paused")
        time.sleep(3.0)  # the CPU renderer takes a few frames to settle
        png.parent.mkdir(parents=True, exist_ok=True)
        viewer.save_screenshot(str(png.resolve()))
    finally:
        viewer.quit()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dtxd.view.screenshot", description=__doc__.splitlines()[0])
    p.add_argument("rrd", type=Path)
    p.add_argument("png", type=Path)
    p.add_argument("--size", default="1920x1080", help="viewer size in points (1920x1080)")
    args = p.parse_args(argv)
    screenshot(args.rrd, args.png, args.size)
    print(args.png)
    return 0


if __name__ == "__main__":
    sys.exit(main())
