"""A scripted swing on the twin: three strikes of rising torque, with sound and camera output.

This is what `dtxd --sim` runs until the daemon exists: a person can see the arm swing, hear
(as numbers) the drum, and look at the camera strip and the sound plot it saves.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dtxd.config import check_writable
from dtxd.perception.sound import band_peak
from dtxd.sim.world import World

READY = np.array([-0.6, 0.0])  # rad, swung back from the drum
STRIKE_TORQUES = (0.1, 0.2, 0.3)  # N m on the shoulder, one strike each
SETTLE_TICKS = 25
STRIKE_TICKS = 12
STRIP_FRAMES = 10


@dataclass(frozen=True)
class Tick:
    """One control period of the demo."""

    time: float
    torque: np.ndarray
    band_peak: float
    impacts: list[tuple[float, float]]  # (time s, normal speed m/s)


def hold(world: World, target: np.ndarray) -> np.ndarray:
    """Joint-space PD towards `target`, clamped to the torque limit."""
    js = world.joint_state()
    lim = world.params.torque_limit
    return np.clip(0.8 * (target - js.angle) - 0.1 * js.velocity, -lim, lim)


def _tick(world: World, u: np.ndarray, frames: list[np.ndarray] | None) -> Tick:
    events = world.step(u)
    peak = band_peak(world.pull_audio(), world.params.sound.sample_rate)
    if frames is not None:
        frames.append(world.render())
    return Tick(world.time, u, peak, [(e.time, e.normal_speed) for e in events])


def run_demo(world: World, render: bool = True) -> tuple[list[Tick], list[np.ndarray]]:
    """Swing back, strike at each torque in STRIKE_TORQUES; return the ticks and camera frames."""
    ticks: list[Tick] = []
    frames: list[np.ndarray] = []
    cam = frames if render else None
    for tau in STRIKE_TORQUES:
        ticks += [_tick(world, hold(world, READY), cam) for _ in range(SETTLE_TICKS)]
        for _ in range(STRIKE_TICKS):
            u = hold(world, READY)
            u[0] = tau
            ticks.append(_tick(world, u, cam))
    return ticks, frames


def save_strip(frames: list[np.ndarray], ticks: list[Tick], path: Path) -> None:
    """A 2 x 5 strip of camera frames centred on the loudest tick."""
    import cv2

    loudest = int(np.argmax([t.band_peak for t in ticks]))
    start = min(max(0, loudest - STRIP_FRAMES // 2), len(frames) - STRIP_FRAMES)
    tiles = []
    for i in range(start, start + STRIP_FRAMES):
        small = cv2.resize(frames[i], (320, 240), interpolation=cv2.INTER_AREA)
        label = f"t={ticks[i].time:.2f}s v={ticks[i].band_peak:.3f}"
        cv2.putText(small, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 0), 1)
        tiles.append(small)
    grid = np.vstack([np.hstack(tiles[:5]), np.hstack(tiles[5:])])
    if not cv2.imwrite(str(path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR)):  # OpenCV reports a failure only so
        raise ValueError(f"{path}: the camera strip could not be written")


def save_sound_plot(ticks: list[Tick], threshold: float, path: Path) -> None:
    """Band peak per tick and the shoulder torque, with the detection threshold."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = [k.time for k in ticks]
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(9, 5))
    ax1.plot(t, [k.band_peak for k in ticks], ".-", label="band peak v (270-310 Hz)")
    ax1.axhline(threshold, color="r", ls="--", label="twin's detection threshold")
    for k in ticks:
        for when, _ in k.impacts:
            ax1.axvline(when, color="0.8", lw=0.5, zorder=0)
    ax1.set_ylabel("v (full scale)")
    ax1.legend()
    ax2.plot(t, [k.torque[0] for k in ticks], label="shoulder")
    ax2.plot(t, [k.torque[1] for k in ticks], label="elbow")
    ax2.set_ylabel("torque (N m)")
    ax2.set_xlabel("time (s)")
    ax2.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(out: Path, seed: int) -> int:
    """Run the demo, print the strikes and band peaks, and save the strip and the plot."""
    check_writable(out, "--out")  # before the swing, not after it: the PNGs are all it leaves
    world = World(seed=seed)
    try:
        ticks, frames = run_demo(world)
    finally:
        world.close()
    threshold = world.params.sound.detection_threshold
    print(f"{'time s':>7} {'shoulder N m':>12} {'band peak':>10}  impacts (t s, speed m/s)")
    for k in ticks:
        if k.impacts or k.band_peak >= threshold:
            hits = ", ".join(f"({t:.3f}, {v:.2f})" for t, v in k.impacts)
            print(f"{k.time:7.3f} {k.torque[0]:12.2f} {k.band_peak:10.4f}  {hits}")
    try:
        save_strip(frames, ticks, out / "camera_strip.png")
        save_sound_plot(ticks, threshold, out / "sound.png")
    except OSError as exc:  # a disk that filled or went read-only during the swing
        raise ValueError(f"{out}: cannot save the demo's PNGs: {exc.strerror or exc}") from None
    print(f"saved {out / 'camera_strip.png'} and {out / 'sound.png'}")
    return 0
