"""The whole twin as a stand-alone robot: a process that serves only device addresses.

`dtxd twin DIR` (or `python -m sim.robot DIR`) runs the world in real time and serves:

- the servo bus on a pty, linked at `DIR/ttyDXL` (as udev links `/dev/serial/by-id/...`);
- the microphone as an ALSA capture device, `dtxd_twin_mic`, visible to a process whose
  `ALSA_CONFIG_PATH` is the one in `DIR/robot.json` (as a USB microphone is made visible by
  the system's ALSA configuration);
- the camera's frames on the Unix socket `DIR/camera.sock`, for a daemon whose config says
  `[d435] serial = "twin:DIR/camera.sock"` (`sim.rs_link`).

A daemon started against it gets nothing else: no background frame, no calibration, no
shortcut, so the robot's whole start-up (servo setup, zero, background capture, collect,
calibrate, train, run) is rehearsed as on the hardware. `DIR/robot.json` lists the addresses
once the devices are up. The builder's hands go through the control socket `DIR/control.sock`:
`dtxd twin DIR --arm out` lifts the arm out of the camera's view (`--arm in` puts it back), as
a background capture asks.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import sys
import threading
from pathlib import Path

from sim.params import WorldParams
from sim.rig import TwinRig
from sim.rs_link import FrameServer

ARM_WORDS = {"out": False, "in": True}  # --arm: in the camera's view or not


class _Parser(argparse.ArgumentParser):
    """Bad arguments give one line on stderr and exit 2 (no usage block)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def addresses(folder: Path) -> dict:
    """What a running twin robot in `folder` serves, from its robot.json; FileNotFoundError if none runs."""
    return json.loads((Path(folder) / "robot.json").read_text(encoding="utf-8"))


class TwinRobot:
    """A `TwinRig` serving its devices at addresses in `folder`, with a control socket for the builder's hands."""

    def __init__(self, folder: Path, seed: int = 0, ids: tuple[int, ...] = (1, 2), camera: bool = True) -> None:
        self.folder, self.ids = Path(folder), ids
        self.folder.mkdir(parents=True, exist_ok=True)
        params = WorldParams()
        frames = FrameServer(self.folder / "camera.sock", params.camera) if camera else None
        self.rig = TwinRig(params, seed=seed, ids=ids, camera=False, frames=frames)
        self._control = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)

    def start(self) -> dict:
        """Serve the devices, start the world and write robot.json; returns the addresses."""
        rig = self.rig.start()
        port = self.folder / "ttyDXL"
        port.unlink(missing_ok=True)
        port.symlink_to(rig.bus.port)
        control = self.folder / "control.sock"
        control.unlink(missing_ok=True)
        self._control.bind(str(control))
        self._control.listen()
        threading.Thread(target=self._serve_control, name="twin-robot control", daemon=True).start()
        rig.run_realtime()
        info = {
            "servo_port": str(port),
            "servo_ids": list(self.ids),
            "mic_device": rig.mic.device_name,
            "camera": f"twin:{self.folder / 'camera.sock'}" if rig.camera is not None else None,
            "environment": {"ALSA_CONFIG_PATH": os.environ.get("ALSA_CONFIG_PATH", "")},
            "control": str(control),
            "pid": os.getpid(),
        }
        tmp = self.folder / "robot.json.new"
        tmp.write_text(json.dumps(info, indent=2) + "\n", encoding="utf-8")
        tmp.replace(self.folder / "robot.json")
        return info

    def _serve_control(self) -> None:
        """One line per connection: `arm out` or `arm in`; answers `ok` or an error line."""
        while True:
            try:
                conn, _ = self._control.accept()
            except OSError:
                return
            with conn, conn.makefile("rw", encoding="utf-8") as f:
                f.write(self._do(f.readline().split()) + "\n")

    def _do(self, words: list[str]) -> str:
        if len(words) == 2 and words[0] == "arm" and words[1] in ARM_WORDS:
            self.rig.world.arm_in_view = ARM_WORDS[words[1]]
            return "ok"
        return f"error: unknown command {' '.join(words)!r} (arm out, arm in)"

    def close(self) -> None:
        """Stop the world and the devices; robot.json is removed."""
        (self.folder / "robot.json").unlink(missing_ok=True)
        with contextlib.suppress(OSError):
            self._control.close()
        self.rig.close()
        if self.rig.camera is not None:
            self.rig.camera.close()


def ask(folder: Path, line: str) -> str:
    """Send one control line to the twin robot running in `folder`; its answer."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5.0)
        s.connect(addresses(folder)["control"])
        s.sendall((line + "\n").encode())
        return s.makefile("r", encoding="utf-8").readline().strip()


def main(argv: list[str] | None = None) -> int:
    """Serve a twin robot in DIR until SIGTERM or Ctrl-C, or send it one builder's action."""
    ap = _Parser(prog="dtxd twin", description=__doc__.split("\n")[0])
    ap.add_argument("dir", type=Path, help="folder for the robot's addresses (robot.json, ttyDXL, sockets)")
    ap.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    ap.add_argument("--ids", type=int, nargs="+", default=[1, 2], help="servo IDs (default 1 2)")
    ap.add_argument("--no-camera", action="store_true", help="serve no camera (a robot without a D435)")
    ap.add_argument("--arm", choices=sorted(ARM_WORDS), help="to a running twin: lift the arm out of view, or back in")
    args = ap.parse_args(argv)
    if args.arm is not None:
        try:
            answer = ask(args.dir, f"arm {args.arm}")
        except (OSError, ValueError) as exc:
            print(f"dtxd twin: error: no twin robot runs in {args.dir}: {exc}", file=sys.stderr)
            return 69
        print(answer)
        return 0 if answer == "ok" else 65
    robot = TwinRobot(args.dir, seed=args.seed, ids=tuple(args.ids), camera=not args.no_camera)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, lambda *_: stop.set())
    try:
        info = robot.start()
        print(json.dumps(info), flush=True)
        stop.wait()
    finally:
        robot.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
