"""Physical parameters of the twin world: arm, drum, camera and sound, in SI units.

Every number here is documented in the README section "The twin world" with the reason it was
chosen. The MJCF model (`sim.mjcf`) and the sound synthesiser (`sim.sound`) are built from these
dataclasses only, so a user can change the robot by changing a value, never an XML file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass(frozen=True)
class ServoParams:
    """Motor-side properties of one Dynamixel XM430-W210-R, as the joint sees them."""

    gear_ratio: float = 212.6
    rotor_inertia: float = 8.0e-8  # kg m^2, estimate for the coreless motor
    voltage: float = 12.0  # V, supply
    stall_torque: float = 3.0  # N m at 12 V, 2.3 A
    no_load_speed: float = 77.0 * 2.0 * math.pi / 60.0  # rad/s at 12 V
    damping: float = 0.012  # N m s/rad, gear train viscous loss
    frictionloss: float = 0.025  # N m, gear train dry friction
    current_noise: float = 0.0  # N m, std of the current sensor's noise on the torque reading (0: exact)
    mass: float = 0.082  # kg
    size: tuple[float, float, float] = (0.0285, 0.0465, 0.034)  # m, W x D x H

    @property
    def armature(self) -> float:
        """Rotor inertia reflected through the gear train (J N^2), kg m^2."""
        return self.rotor_inertia * self.gear_ratio**2


@dataclass(frozen=True)
class LinkParams:
    """One flexible link: a cutting-board strip stood on edge, as a chain of hinge segments."""

    length: float = 0.20  # m
    segments: int = 4
    thickness: float = 0.004  # m, bends in the swing plane
    width: float = 0.040  # m, vertical, carries gravity
    density: float = 900.0  # kg/m^3, polypropylene
    youngs_modulus: float = 0.9e9  # Pa, polypropylene
    loss_time: float = 0.01  # s, Kelvin-Voigt damping: hinge damping = k * loss_time

    @property
    def bending_stiffness(self) -> float:
        """EI about the vertical axis, N m^2."""
        return self.youngs_modulus * self.width * self.thickness**3 / 12.0

    @property
    def segment_length(self) -> float:
        return self.length / self.segments

    @property
    def hinge_stiffness(self) -> float:
        """Lumped bending spring per segment, EI / l, N m/rad."""
        return self.bending_stiffness / self.segment_length

    @property
    def hinge_damping(self) -> float:
        return self.loss_time * self.hinge_stiffness

    @property
    def segment_mass(self) -> float:
        return self.density * self.segment_length * self.thickness * self.width


@dataclass(frozen=True)
class StickParams:
    """The drumstick (bachi) and the sponge that mounts it on the tip of link 2."""

    offset: tuple[float, float] = (0.06, -0.12)  # m, mallet centre from the tip: outward, down
    radius: float = 0.006  # m, stick shaft
    mallet_radius: float = 0.015  # m
    mass: float = 0.020  # kg, shaft and mallet together
    sponge_stiffness: float = 0.04  # N m/rad
    sponge_damping: float = 0.004  # N m s/rad
    sponge_range: float = 0.7  # rad, the sponge bottoms out


@dataclass(frozen=True)
class DrumParams:
    """The Wadaiko on its stand: a vertical head facing the arm, below the arm's plane."""

    head_centre: tuple[float, float, float] = (0.38, 0.06, -0.14)  # m
    head_radius: float = 0.10  # m
    shell_length: float = 0.20  # m, behind the head along +y


@dataclass(frozen=True)
class CameraParams:
    """The D435 colour camera: in front of the arm, above, looking down at the drum."""

    position: tuple[float, float, float] = (0.22, -0.80, 0.50)
    target: tuple[float, float, float] = (0.22, -0.05, -0.06)
    fovy: float = 42.0  # degrees, D435 colour at 4:3
    width: int = 640
    height: int = 480


@dataclass(frozen=True)
class SoundParams:
    """Modal drum, microphone and noise for the synthesised 48 kHz signal."""

    sample_rate: int = 48_000
    # (frequency Hz, decay time constant s, relative gain) of the head's partials.
    modes: tuple[tuple[float, float, float], ...] = (
        (131.0, 0.20, 0.6),
        (289.0, 0.06, 1.0),
        (447.0, 0.07, 0.5),
        (618.0, 0.05, 0.35),
        (903.0, 0.03, 0.2),
    )
    gain_per_speed: float = 0.10  # impulse height per m/s of impact speed, full scale
    detection_threshold: float = 0.004  # band peak the noise stays below and a 5 cm/s tap reaches
    room_noise: float = 0.002  # std of white room noise, full scale
    motor_noise_per_speed: float = 0.0004  # std of gear noise per rad/s of joint speed
    motor_whine_hz: float = 1950.0  # PWM whine, outside the band
    motor_whine_per_torque: float = 0.01  # whine amplitude per N m of command


@dataclass(frozen=True)
class WorldParams:
    """Everything the twin world needs: arm, drum, camera, sound and the integration steps."""

    servo: ServoParams = field(default_factory=ServoParams)
    link1: LinkParams = field(default_factory=LinkParams)
    link2: LinkParams = field(default_factory=LinkParams)
    stick: StickParams = field(default_factory=StickParams)
    drum: DrumParams = field(default_factory=DrumParams)
    camera: CameraParams = field(default_factory=CameraParams)
    sound: SoundParams = field(default_factory=SoundParams)
    torque_limit: float = 0.3  # N m, the paper's u_max for each motor
    shoulder_range: tuple[float, float] = (-1.8, 1.8)  # rad, hard stops
    elbow_range: tuple[float, float] = (-2.3, 2.3)  # rad, hard stops
    control_rate: float = 15.0  # Hz
    timestep: float = 1.0 / 600.0  # s, physics substep: 40 per 15 Hz period, exactly
    floor_height: float = -0.35  # m, the black table under the set-up

    @property
    def substeps(self) -> int:
        """Physics steps per control period."""
        return round(1.0 / (self.control_rate * self.timestep))
