"""MJCF model of the flexible two-link arm, its sponge-mounted stick and the Wadaiko.

The arm swings in a horizontal plane (hinge axes vertical) so gravity loads the joints' bearings,
not the 0.3 N m motors; the links are cutting-board strips stood on edge, so gravity bends them
about their stiff axis and the swing bends them about their soft one. The drum stands below the
arm's plane with its head vertical, facing the arm, and only the hanging stick reaches it.
"""

from __future__ import annotations

import numpy as np

from dtxd.sim.params import CameraParams, LinkParams, WorldParams

ARM_RGBA = "0.92 0.92 0.90 1"
SERVO_RGBA = "0.80 0.80 0.82 1"
DRUM_HEAD_RGBA = "0.45 0.38 0.30 1"
DRUM_SHELL_RGBA = "0.30 0.12 0.06 1"

# Arm geoms collide only with drum geoms: contype 1 meets conaffinity 1, nothing else does.
ARM_CONTACT = 'contype="1" conaffinity="0"'
DRUM_CONTACT = 'contype="0" conaffinity="1"'
NO_CONTACT = 'contype="0" conaffinity="0"'


def _vec(values: tuple[float, ...] | np.ndarray) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def camera_xyaxes(cam: CameraParams) -> np.ndarray:
    """Camera x and y axes (MuJoCo looks along -z of the camera frame) aimed at the target."""
    forward = np.subtract(cam.target, cam.position).astype(float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return np.concatenate([right, up])


def _link_chain(prefix: str, link: LinkParams, tail: str) -> str:
    """Nested bodies of one link, one flex hinge at the root of every segment; `tail` goes at the end."""
    seg = link.segment_length
    body = tail
    for i in reversed(range(link.segments)):
        body = f"""
<body name="{prefix}_seg{i}" pos="{seg if i else 0:.6g} 0 0">
  <joint name="{prefix}_flex{i}" stiffness="{link.hinge_stiffness:.6g}" damping="{link.hinge_damping:.6g}"/>
  <geom name="{prefix}_seg{i}" type="box" size="{seg / 2:.6g} {link.thickness / 2:.6g} {link.width / 2:.6g}"
        pos="{seg / 2:.6g} 0 0" mass="{link.segment_mass:.6g}" rgba="{ARM_RGBA}" {ARM_CONTACT}/>
  {body}
</body>"""
    return body


def build_mjcf(p: WorldParams) -> str:
    """The MJCF text of the whole world for the given parameters."""
    s, st, d, cam = p.servo, p.stick, p.drum, p.camera
    seg1, seg2 = p.link1.segment_length, p.link2.segment_length
    head_half = 0.004
    mallet = (st.offset[0], 0.0, st.offset[1])
    tip_site = f'<site name="tip" pos="{seg2:.6g} 0 0" size="0.004" group="4"/>'
    stick = f"""
{tip_site}
<body name="stick" pos="{seg2:.6g} 0 0">
  <joint name="sponge" type="hinge" axis="0 0 1" stiffness="{st.sponge_stiffness:.6g}"
         damping="{st.sponge_damping:.6g}" range="{-st.sponge_range:.6g} {st.sponge_range:.6g}"/>
  <geom name="stick" type="capsule" fromto="0 0 0 {_vec(mallet)}" size="{st.radius:.6g}"
        mass="{st.mass * 0.4:.6g}" rgba="{ARM_RGBA}" {ARM_CONTACT}/>
  <geom name="mallet" type="sphere" pos="{_vec(mallet)}" size="{st.mallet_radius:.6g}"
        mass="{st.mass * 0.6:.6g}" rgba="{ARM_RGBA}" {ARM_CONTACT}/>
  <site name="mallet" pos="{_vec(mallet)}" size="0.004" group="4"/>
</body>"""
    link2 = _link_chain("link2", p.link2, stick)
    elbow = f"""
<geom name="elbow_servo" type="box" size="{_vec(np.divide(s.size, 2))}" pos="{seg1:.6g} 0 0"
      mass="{s.mass:.6g}" rgba="{SERVO_RGBA}" {ARM_CONTACT}/>
<body name="elbow" pos="{seg1:.6g} 0 0">
  <joint name="elbow" class="servo" range="{_vec(p.elbow_range)}"/>
  <geom name="elbow_horn" type="cylinder" size="0.011 0.003" pos="0 0 0.02" mass="0.005"
        rgba="{SERVO_RGBA}" {NO_CONTACT}/>
  {link2}
</body>"""
    link1 = _link_chain("link1", p.link1, elbow)
    stand_top = -s.size[2] / 2
    # Current control: the driver commands torque (input "ff") and compensates back-EMF up to the
    # 12 V supply, so the torque is exact until the torque-speed line of the motor cuts it off.
    dcmotor = (
        f'input="ff" nominal="{s.voltage:.6g} {s.stall_torque:.6g} {s.no_load_speed:.6g}" '
        f'controller="0 0 0 0 0 {s.voltage:.6g}" ctrlrange="{-p.torque_limit:.6g} {p.torque_limit:.6g}"'
    )
    return f"""<mujoco model="dtxd_wadaiko">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{p.timestep:.6g}" integrator="implicitfast"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.55 0.55 0.55" specular="0 0 0"/>
    <global offwidth="{cam.width}" offheight="{cam.height}"/>
  </visual>
  <default>
    <joint type="hinge" axis="0 0 1"/>
    <default class="servo">
      <joint armature="{s.armature:.6g}" damping="{s.damping:.6g}" frictionloss="{s.frictionloss:.6g}"/>
    </default>
    <geom solref="0.004 1" friction="0.3"/>
  </default>
  <worldbody>
    <light name="key" directional="true" castshadow="false" pos="0 -1 2" dir="0 0.4 -1" diffuse="0.5 0.5 0.5"/>
    <camera name="d435" pos="{_vec(cam.position)}" xyaxes="{_vec(camera_xyaxes(cam))}" fovy="{cam.fovy:.6g}"/>
    <geom name="stand" type="box" size="0.02 0.02 {(stand_top - p.floor_height) / 2:.6g}"
          pos="0 0 {(stand_top + p.floor_height) / 2:.6g}" rgba="0.08 0.08 0.08 1" {NO_CONTACT}/>
    <geom name="shoulder_servo" type="box" size="{_vec(np.divide(s.size, 2))}" rgba="{SERVO_RGBA}" {NO_CONTACT}/>
    <body name="drum" pos="{_vec(d.head_centre)}">
      <geom name="head" type="cylinder" size="{d.head_radius:.6g} {head_half}" pos="0 {head_half} 0"
            zaxis="0 1 0" rgba="{DRUM_HEAD_RGBA}" {DRUM_CONTACT}/>
      <geom name="shell" type="cylinder" size="{d.head_radius + 0.01:.6g} {d.shell_length / 2:.6g}"
            pos="0 {2 * head_half + d.shell_length / 2:.6g} 0" zaxis="0 1 0" rgba="{DRUM_SHELL_RGBA}" {DRUM_CONTACT}/>
      <geom name="drum_stand" type="box" size="0.02 {d.shell_length / 4:.6g} {(d.head_centre[2] - p.floor_height) / 2:.6g}"
            pos="0 {d.shell_length / 2:.6g} {-(d.head_centre[2] - p.floor_height) / 2:.6g}" rgba="0.05 0.05 0.05 1" {NO_CONTACT}/>
    </body>
    <body name="shoulder">
      <joint name="shoulder" class="servo" range="{_vec(p.shoulder_range)}"/>
      <geom name="shoulder_horn" type="cylinder" size="0.011 0.003" pos="0 0 0.02" mass="0.005"
            rgba="{SERVO_RGBA}" {NO_CONTACT}/>
      {link1}
    </body>
  </worldbody>
  <actuator>
    <dcmotor name="shoulder" joint="shoulder" {dcmotor}/>
    <dcmotor name="elbow" joint="elbow" {dcmotor}/>
  </actuator>
</mujoco>
"""
