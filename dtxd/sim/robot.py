"""The whole twin as a stand-alone robot: a process that serves only device addresses.

`dtxd twin DIR` (or `python -m dtxd.sim.robot DIR`) runs the world in real time and serves:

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

- `dtxd twin DIR --arm out` lifts the arm out of the camera's view (`--arm in` puts it back), as
  a background capture asks;
- `--unplug JOINT` pulls that joint's servo cable out of the daisy chain (the servo is off) and
  `--plug JOINT` puts it back (it powers up), for the one-servo-at-a-time set-up of
  factory-new servos (`dtxd twin DIR --factory-new`: both at ID 1, 57600 bit/s);
- `--sweep` moves each joint by hand, torque off or not, to both of its hard stops and back to
  0 rad, the stick held clear of the drum, as `dtxd servo range` asks;
- `--joints` says where the joints are, as the builder sees them (rad, positive
  counter-clockwise seen from above), whatever the servos read: `dtxd servo jog` asks which way
  a joint went.

`--reversed JOINT` starts a robot whose servo of that joint is mounted the other way up: its
positive current turns the joint clockwise seen from above, and its encoder counts that way.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import signal
import socket
import sys
import threading
from pathlib import Path

import numpy as np

from dtxd.sim.dxl_bus import DxlBusTwin, check_ids
from dtxd.sim.dxl_table import BAUD_RATES
from dtxd.sim.params import WorldParams
from dtxd.sim.rig import BusPhysics, TwinRig
from dtxd.sim.rs_link import FrameServer
from dtxd.sim.world import MOTORS, World

ARM_WORDS = {"out": False, "in": True}  # --arm: in the camera's view or not
FACTORY_IDS, FACTORY_BAUDRATE = (1, 1), 57_600  # XM430s as they ship: every one ID 1, 57600 bit/s
DRUM_GEOMS = ("head", "shell")  # what the builder holds the stick clear of during a sweep


class _Parser(argparse.ArgumentParser):
    """Bad arguments give one line on stderr and exit 2 (no usage block)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def addresses(folder: Path) -> dict:
    """What a running twin robot in `folder` serves, from its robot.json; FileNotFoundError if none runs."""
    return json.loads((Path(folder) / "robot.json").read_text(encoding="utf-8"))


class Hands(BusPhysics):
    """The bus coupled to the world, with the builder's hands on the arm and the servos as they are mounted.

    `mount` is +1 per joint for a servo mounted as dtxd's arm has it (horn up: its positive turns
    the joint counter-clockwise seen from above), -1 for one mounted the other way up. `sweep`
    takes each joint in turn to both of its hard stops and back to 0 rad (the other held at 0):
    a hand is a stiff spring to a moving target, with a grip far stronger than the motors'
    0.3 N m, so torque on or off it goes where it is taken.
    """

    STIFFNESS, DAMPING, GRIP = 4.0, 0.3, 1.0  # N m/rad, N m s/rad, N m
    SPEED, HOLD, PAST = 2.5, 0.4, 0.15  # rad/s of a sweep, s held at each stop, rad pressed past it

    def __init__(self, world: World, bus: DxlBusTwin, mount: tuple[float, ...] = (1.0, 1.0)) -> None:
        self.mount = np.asarray(mount, dtype=float)
        super().__init__(world, bus)
        m = world.model
        self._dofs = np.array([m.joint(n).dofadr[0] for n in MOTORS])
        self._qpos = np.array([m.joint(n).qposadr[0] for n in MOTORS])
        self._drum = np.array([m.geom(n).id for n in DRUM_GEOMS])
        self._affinity = m.geom_conaffinity[self._drum].copy()
        p = world.params
        self.stops = (p.shoulder_range, p.elbow_range)
        self._asked: list[tuple[float, np.ndarray]] | None = None  # a new plan for the world thread
        self._plan: list[tuple[float, np.ndarray]] = []  # (world time, joint targets) waypoints; [] hands off
        self.sweeps = 0  # sweeps finished

    def sense(self) -> None:
        js = self.world.joint_state()
        self.bus.sense(js.angle * self.mount, js.velocity * self.mount, js.torque * self.mount)

    def joints(self) -> np.ndarray:
        """Where the joints are (rad, positive counter-clockwise seen from above), as the builder sees them."""
        return self.world.data.qpos[self._qpos].copy()

    def sweep(self) -> float:
        """Start a sweep from where the joints are now; its length in s."""
        points = [self.joints(), np.zeros(len(MOTORS))]  # from where the arm is to the zero pose, then each joint
        for j, (lo, hi) in enumerate(self.stops):
            for angle in (lo - self.PAST, hi + self.PAST, 0.0):
                to = points[-1].copy()
                to[j] = angle
                points.append(to)
        plan, t = [], 0.0
        for a, b in itertools.pairwise(points):
            plan.append((t, a))
            t += float(np.max(np.abs(b - a))) / self.SPEED
            plan.append((t, b))
            t += self.HOLD
        plan.append((t, points[-1]))
        self._asked = plan
        return t

    @property
    def sweeping(self) -> bool:
        return bool(self._plan) or self._asked is not None

    def advance(self, substeps: int) -> None:
        dt = self.world.params.timestep
        d = self.world.data
        if self._asked is not None:  # taken up in the world's thread
            plan, self._asked = self._asked, None
            now = self.world.time
            self._plan = [(now + t, q) for t, q in plan]
            self.world.model.geom_conaffinity[self._drum] = 0  # the stick held clear of the drum
        done = 0
        while done < substeps:
            n = min(self.CHUNK, substeps - done)
            d.qfrc_applied[self._dofs] = self._hands()
            js = self.world.joint_state()
            torque = self.bus.torques(js.velocity * self.mount, n * dt) * self.mount
            self.world.step(torque, substeps=n)
            self.sense()
            done += n

    def _hands(self) -> np.ndarray:
        """The hands' torque on each joint now (0 when they are off the arm)."""
        if not self._plan:
            return np.zeros(len(MOTORS))
        now = self.world.time
        if now >= self._plan[-1][0]:
            self._plan = []
            self.world.model.geom_conaffinity[self._drum] = self._affinity
            self.sweeps += 1
            return np.zeros(len(MOTORS))
        times = [t for t, _ in self._plan]
        target = np.array([np.interp(now, times, [q[j] for _, q in self._plan]) for j in range(len(MOTORS))])
        d = self.world.data
        pull = self.STIFFNESS * (target - d.qpos[self._qpos]) - self.DAMPING * d.qvel[self._dofs]
        return np.clip(pull, -self.GRIP, self.GRIP)


class TwinRobot:
    """A `TwinRig` serving its devices at addresses in `folder`, with a control socket for the builder's hands."""

    def __init__(
        self,
        folder: Path,
        seed: int = 0,
        ids: tuple[int, ...] = (1, 2),
        camera: bool = True,
        baudrate: int | None = None,
        reversed_joints: tuple[str, ...] = (),
    ) -> None:
        self.folder, self.ids = Path(folder), ids
        check_ids(ids, distinct=False)  # factory-new servos share ID 1
        self.folder.mkdir(parents=True, exist_ok=True)
        params = WorldParams()
        frames = FrameServer(self.folder / "camera.sock", params.camera) if camera else None
        self.rig = TwinRig(params, seed=seed, ids=ids, camera=False, frames=frames)
        if baudrate is not None:
            self.rig.bus.set_baudrate(baudrate)
        self.baudrate = baudrate
        mount = tuple(-1.0 if name in reversed_joints else 1.0 for name in MOTORS)
        self.hands = self.rig.physics = Hands(self.rig.world, self.rig.bus, mount)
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
            "servo_baudrate": BAUD_RATES[rig.bus.servos[0].get("baud_rate")],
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
        if len(words) == 2 and words[0] in ("plug", "unplug"):
            if words[1] not in MOTORS:
                return f"error: no joint {words[1]!r} (joints: {', '.join(MOTORS)})"
            index = MOTORS.index(words[1])
            (self.rig.bus.plug_servo if words[0] == "plug" else self.rig.bus.unplug_servo)(index)
            return "ok"
        if words == ["sweep"]:
            if self.hands.sweeping:
                return "error: a sweep is under way"
            return f"ok {self.hands.sweep():.1f} s"
        if words == ["joints"]:
            return "ok " + " ".join(f"{n} {q:+.4f}" for n, q in zip(MOTORS, self.hands.joints(), strict=True))
        return f"error: unknown command {' '.join(words)!r} (arm out, arm in, plug JOINT, unplug JOINT, sweep, joints)"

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
    ap.add_argument("--ids", type=int, nargs="+", help="servo IDs, one per joint; may repeat (default 1 2)")
    ap.add_argument("--baud", type=int, metavar="B", help="the servos' baud rate, bit/s (default 1000000)")
    ap.add_argument(
        "--factory-new",
        action="store_true",
        help=f"servos as they ship: IDs {' '.join(map(str, FACTORY_IDS))} at {FACTORY_BAUDRATE} bit/s",
    )
    ap.add_argument("--reversed", choices=MOTORS, action="append", default=[], help="that servo mounted upside down")
    ap.add_argument("--no-camera", action="store_true", help="serve no camera (a robot without a D435)")
    acts = ap.add_mutually_exclusive_group()
    acts.add_argument("--arm", choices=sorted(ARM_WORDS), help="to a running twin: arm out of view, or in")
    acts.add_argument("--unplug", choices=MOTORS, metavar="JOINT", help="to a running twin: pull that servo's cable")
    acts.add_argument("--plug", choices=MOTORS, metavar="JOINT", help="to a running twin: plug that servo back in")
    acts.add_argument("--sweep", action="store_true", help="to a running twin: move each joint to its stops by hand")
    acts.add_argument("--joints", action="store_true", help="to a running twin: where the joints are, rad")
    args = ap.parse_args(argv)
    asked = {"arm": args.arm, "unplug": args.unplug, "plug": args.plug, "sweep": args.sweep, "joints": args.joints}
    action = next((k if v is True else f"{k} {v}" for k, v in asked.items() if v), None)
    if action is not None:
        try:
            answer = ask(args.dir, action)
        except (OSError, ValueError) as exc:
            print(f"dtxd twin: error: no twin robot runs in {args.dir}: {exc}", file=sys.stderr)
            return 69
        print(answer)
        return 0 if answer.split()[0] == "ok" else 65
    ids = tuple(args.ids) if args.ids else FACTORY_IDS if args.factory_new else (1, 2)
    baudrate = args.baud if args.baud is not None else FACTORY_BAUDRATE if args.factory_new else None
    if len(ids) < len(MOTORS):
        ap.error(f"--ids: give {len(MOTORS)} IDs or more, one per joint ({', '.join(MOTORS)}) first")
    try:
        check_ids(ids, distinct=False)
        if baudrate is not None and baudrate not in BAUD_RATES.values():
            raise ValueError(f"--baud must be one of {', '.join(map(str, BAUD_RATES.values()))} bit/s, got {baudrate}")
    except ValueError as exc:
        ap.error(str(exc))
    robot = TwinRobot(
        args.dir,
        seed=args.seed,
        ids=ids,
        camera=not args.no_camera,
        baudrate=baudrate,
        reversed_joints=tuple(args.reversed),
    )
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
