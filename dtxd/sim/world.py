"""The twin world: MuJoCo physics of the flexible arm and the drum, with camera and microphone.

This is physics only. The drivers' twins (servo bus, camera, microphone) sit on top of it and
reach it through this API; nothing here knows about Dynamixel packets or RealSense frames.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import os
import weakref
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("MUJOCO_GL", "osmesa")  # CPU offscreen rendering; must precede the import
import mujoco

from dtxd.sim.mjcf import build_mjcf
from dtxd.sim.params import WorldParams
from dtxd.sim.sound import DrumSynth

MOTORS = ("shoulder", "elbow")
STICK_GEOMS = ("stick", "mallet")
# Contacts that break for less than this are one strike (solver chatter), not a bounce.
CONTACT_DEBOUNCE = 0.005  # s
# The current sensors' noise has a generator of its own, so the drum's noise stays that of the seed.
SENSOR_STREAM = 1


@dataclass(frozen=True)
class JointState:
    """Motor-side state of the two servos, as their encoders and current sensors see it."""

    angle: np.ndarray  # rad
    velocity: np.ndarray  # rad/s
    torque: np.ndarray  # N m, applied by the motor


@dataclass
class ImpactEvent:
    """One strike of the stick on the drumhead. `impulse` grows until the contact ends."""

    time: float  # s, world time of the onset
    normal_speed: float  # m/s, stick speed along the head's normal just before contact
    impulse: float = 0.0  # N s, integral of the normal contact force


@dataclass(frozen=True)
class GroundTruth:
    """What no sensor reports: the real posture of the soft arm, for tests and plots."""

    tip: np.ndarray  # m, end of link 2
    rigid_tip: np.ndarray  # m, where the tip would be if the links were rigid
    mallet: np.ndarray  # m, centre of the stick's mallet
    flex_angles: np.ndarray  # rad, bending hinges of link 1 then link 2
    sponge_angle: float  # rad

    @property
    def tip_error(self) -> float:
        """Distance between the real and the rigid-kinematics tip, m."""
        return float(np.linalg.norm(self.tip - self.rigid_tip))


class World:
    """Arm, drum, camera and microphone, advanced one control period at a time."""

    def __init__(self, params: WorldParams | None = None, seed: int = 0) -> None:
        self.params = params or WorldParams()
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(self.params))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._motor_q = np.array([m.joint(n).qposadr[0] for n in MOTORS])
        self._motor_v = np.array([m.joint(n).dofadr[0] for n in MOTORS])
        self._flex_q = np.array([m.joint(j).qposadr[0] for j in range(m.njnt) if m.joint(j).name.startswith("link")])
        self._head = m.geom("head").id
        self._stick = {m.geom(n).id for n in STICK_GEOMS}
        self._jacp = np.zeros((3, m.nv))
        self._qvel_prev = np.zeros(m.nv)
        self._force = np.zeros(6)
        self._renderer: mujoco.Renderer | None = None
        self.arm_in_view = True  # False: render() draws the scene without the arm, as with the arm lifted out
        self.reset(seed)

    # -- lifecycle -------------------------------------------------------------------------
    def reset(
        self,
        seed: int | None = None,
        angle: tuple[float, float] = (0.0, 0.0),
        velocity: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        """Time 0, links straight, motors at `angle` (rad) turning at `velocity` (rad/s).

        A new seed reseeds all noise; without one the previous seed is used again.
        """
        if seed is not None:
            self.seed = seed
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._motor_q] = angle
        self.data.qvel[self._motor_v] = velocity
        mujoco.mj_forward(self.model, self.data)
        self._synth = DrumSynth(self.params.sound, np.random.default_rng(self.seed))
        self._sensor_rng = np.random.default_rng([self.seed, SENSOR_STREAM])
        self._audio: list[np.ndarray] = []
        self.impacts: list[ImpactEvent] = []
        self._touching = False
        self._last_touch = -np.inf

    def copy_from(self, other: World) -> None:
        """Take over `other`'s whole state (physics, drum, contact tracking): a planner's copy.

        Both worlds must have the same parameters. The drum's noise generator is copied too, so
        the copy hears exactly what the original will hear under the same commands.
        """
        mujoco.mj_copyData(self.data, self.model, other.data)
        self._synth = copy.deepcopy(other._synth)
        self._sensor_rng = copy.deepcopy(other._sensor_rng)
        self._audio = []
        # A strike still in contact keeps adding impulse to the newest event.
        self.impacts = [dataclasses.replace(other.impacts[-1])] if other.impacts else []
        self._touching, self._last_touch = other._touching, other._last_touch

    def close(self) -> None:
        """Release the offscreen renderer now rather than at exit."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- stepping --------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return float(self.data.time)

    def step(self, torque: np.ndarray | tuple[float, float], substeps: int | None = None) -> list[ImpactEvent]:
        """Hold `torque` (N m, clamped to the limit) for one control period; return new impacts.

        `substeps` physics steps instead of a whole period let a device twin run its own,
        faster loop (a servo's position PID) against the same world.
        """
        lim = self.params.torque_limit
        u = np.clip(np.asarray(torque, dtype=float), -lim, lim)
        if not np.all(np.isfinite(u)) or u.shape != (2,):
            raise ValueError(f"torque must be two finite numbers, got {torque!r}")
        first = len(self.impacts)
        self.data.ctrl[:] = u
        for _ in range(self.params.substeps if substeps is None else substeps):
            self._qvel_prev[:] = self.data.qvel
            mujoco.mj_step(self.model, self.data)
            if self.data.ncon or self._touching:
                self._track_contact()
        self._synthesise(u)
        return self.impacts[first:]

    def _track_contact(self) -> None:
        d = self.data
        force = 0.0
        for i in range(d.ncon):
            g1, g2 = d.contact.geom[i]
            if (g1 == self._head and g2 in self._stick) or (g2 == self._head and g1 in self._stick):
                if force == 0.0 and not self._touching:
                    self._onset(i)
                mujoco.mj_contactForce(self.model, d, i, self._force)
                force += abs(self._force[0])
        if force > 0.0:
            self._touching = True
            self._last_touch = d.time
            self.impacts[-1].impulse += force * self.model.opt.timestep
        else:
            self._touching = False

    def _onset(self, i: int) -> None:
        d = self.data
        if d.time - self._last_touch < CONTACT_DEBOUNCE:
            return
        con = d.contact[i]
        stick_geom = con.geom[0] if con.geom[0] in self._stick else con.geom[1]
        mujoco.mj_jac(self.model, d, self._jacp, None, con.pos, self.model.geom_bodyid[stick_geom])
        speed = abs(float(con.frame[:3] @ (self._jacp @ self._qvel_prev)))
        self.impacts.append(ImpactEvent(time=float(d.time), normal_speed=speed))
        self._synth.strike(float(d.time), speed)

    def _synthesise(self, u: np.ndarray) -> None:
        fs = self.params.sound.sample_rate
        n = round(self.time * fs) - round(self._synth.time * fs)
        speed = self.data.qvel[self._motor_v]
        self._audio.append(self._synth.block(n, speed, u))

    # -- sensors ---------------------------------------------------------------------------
    def joint_state(self) -> JointState:
        """Motor-side angle, velocity and torque of shoulder and elbow (no link bending in them).

        The torque is the current sensors' reading: with `ServoParams.current_noise`, noisy.
        """
        d = self.data
        torque = d.actuator_force.copy()
        noise = self.params.servo.current_noise
        if noise > 0:  # nothing drawn on the nominal twin, whose readings are exact
            torque += noise * self._sensor_rng.standard_normal(torque.shape)
        return JointState(angle=d.qpos[self._motor_q].copy(), velocity=d.qvel[self._motor_v].copy(), torque=torque)

    def pull_audio(self) -> np.ndarray:
        """All microphone samples produced since the last pull (float32, 48 kHz)."""
        out = np.concatenate(self._audio) if self._audio else np.zeros(0, np.float32)
        self._audio = []
        return out

    def render(self) -> np.ndarray:
        """The D435's view: an HxWx3 uint8 RGB frame."""
        cam = self.params.camera
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, cam.height, cam.width)
            # Free the GL context before interpreter teardown, when OSMesa can no longer do it.
            weakref.finalize(self, self._renderer.close)
        with contextlib.nullcontext() if self.arm_in_view else self._arm_hidden():
            # The scene takes the geoms' colours here: a hidden arm must be hidden before it.
            self._renderer.update_scene(self.data, camera="d435")
        return self._renderer.render()

    def pose(self) -> np.ndarray:
        """What the camera sees of the state: every geom's position and orientation, (ngeom, 12)."""
        return np.concatenate([self.data.geom_xpos, self.data.geom_xmat], axis=1)

    def render_pose(self, pose: np.ndarray) -> np.ndarray:
        """The D435's view of another world's `pose()` (same parameters): the frame its render() gives.

        Only the geoms move in this scene (the camera and the light are fixed), so their poses are
        all a render needs; this world's own state is overwritten and must not be stepped after.
        """
        self.data.geom_xpos[:] = pose[:, :3]
        self.data.geom_xmat[:] = pose[:, 3:]
        return self.render()

    def render_background(self) -> np.ndarray:
        """The D435's view of the empty scene (arm and stick hidden), for background subtraction."""
        with self._arm_hidden():
            return self.render().copy()

    @contextlib.contextmanager
    def _arm_hidden(self) -> Iterator[None]:
        """The arm and its stick transparent while inside: the camera sees the scene without them."""
        m = self.model
        arm = m.body_rootid[m.geom_bodyid] == m.body("shoulder").id
        saved = m.geom_rgba[arm].copy()
        m.geom_rgba[arm, 3] = 0.0
        try:
            yield
        finally:
            m.geom_rgba[arm] = saved

    def ground_truth(self) -> GroundTruth:
        """Real tip, rigid-kinematics tip, mallet and bending angles, for tests and plots."""
        d = self.data
        q1, q2 = d.qpos[self._motor_q]
        l1, l2 = self.params.link1.length, self.params.link2.length
        rigid = np.array([l1 * np.cos(q1) + l2 * np.cos(q1 + q2), l1 * np.sin(q1) + l2 * np.sin(q1 + q2), 0.0])
        return GroundTruth(
            tip=d.site("tip").xpos.copy(),
            rigid_tip=rigid,
            mallet=d.site("mallet").xpos.copy(),
            flex_angles=d.qpos[self._flex_q].copy(),
            sponge_angle=float(d.qpos[self.model.joint("sponge").qposadr[0]]),
        )
