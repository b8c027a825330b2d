"""The twin world: torques, limits, flexibility, contact events, determinism and the camera."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from dtxd.control.babble import RandomTorque
from dtxd.dtxnet.config import BabbleConfig
from dtxd.perception.sound import band_peak
from dtxd.sim.world import World

pytestmark = pytest.mark.batch  # lockstep and computation only: no clock, no time bound

FS = 48_000


def _run(world: World, torque, ticks: int) -> list:
    events = []
    for _ in range(ticks):
        events += world.step(torque)
    return events


@pytest.mark.parametrize("motor", [0, 1])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_torque_moves_its_joint_the_right_way(world: World, motor: int, sign: float) -> None:
    world.reset(angle=(-0.8, 0.0))
    before = world.joint_state().angle
    u = np.zeros(2)
    u[motor] = 0.2 * sign
    _run(world, u, 3)
    moved = world.joint_state().angle - before
    assert np.sign(moved[motor]) == sign
    assert abs(moved[motor]) > 0.1


def test_command_is_clamped_to_the_torque_limit(world: World) -> None:
    world.reset(angle=(-0.8, 0.0))
    world.step((5.0, -5.0))
    np.testing.assert_allclose(np.abs(world.joint_state().torque), 0.3, atol=1e-9)


def test_non_finite_torque_is_refused(world: World) -> None:
    with pytest.raises(ValueError, match="finite"):
        world.step((np.nan, 0.0))


@pytest.mark.parametrize(
    ("start", "u"), [((1.0, 0.0), (-0.3, 0.0)), ((-0.5, 0.0), (0.0, 0.3)), ((-0.5, 0.0), (0.0, -0.3))]
)
def test_hard_stops_hold_under_full_torque(world: World, start, u) -> None:
    world.reset(angle=start)
    lo = np.array([world.params.shoulder_range[0], world.params.elbow_range[0]])
    hi = np.array([world.params.shoulder_range[1], world.params.elbow_range[1]])
    for _ in range(45):
        world.step(u)
        q = world.joint_state().angle
        assert np.all(q > lo - 0.1) and np.all(q < hi + 0.1), q
    motor = int(np.argmax(np.abs(u)))
    limit = hi[motor] if u[motor] > 0 else lo[motor]
    assert abs(world.joint_state().angle[motor] - limit) < 0.1


def test_speed_stays_inside_the_servo_torque_speed_envelope(world: World) -> None:
    world.reset(angle=(1.7, 0.0))
    speeds = []
    for _ in range(20):
        world.step((-0.3, 0.0))
        speeds.append(abs(world.joint_state().velocity[0]))
    s = world.params.servo
    assert max(speeds) > 0.8 * s.no_load_speed  # it does get there
    # 0.3 N m of drive runs out at 90 % of no-load speed; the swinging links may push a little
    # further, into the region where the motor brakes, but never past no-load speed.
    assert max(speeds) < s.no_load_speed


def test_tip_lags_rigid_kinematics_by_centimetres_in_a_fast_swing(world: World) -> None:
    world.reset(angle=(1.5, 0.0))
    assert world.ground_truth().tip_error < 1e-6  # straight links at rest
    errors, sponge = [], []
    for k in range(16):
        world.step((-0.3, 0.0) if k < 8 else (0.3, 0.0))
        gt = world.ground_truth()
        errors.append(gt.tip_error)
        sponge.append(abs(gt.sponge_angle))
    assert max(errors) > 0.05  # documented margin: 5 cm, measured ~14 cm
    assert max(sponge) > 0.1  # the stick swings on its sponge


def test_a_strike_is_an_impact_event_with_speed_and_impulse(world: World) -> None:
    world.reset(angle=(-0.3, 0.0), velocity=(3.0, 0.0))
    events = _run(world, (0.0, 0.0), 8)
    assert events, "the arm thrown at the drum must hit it"
    first = events[0]
    assert 0.0 < first.time < world.time
    assert 0.5 < first.normal_speed < 2.0
    assert first.impulse > 0.0


def _strike_peak(speed: float) -> float:
    """Band peak of the 1/15 s window that starts at the first impact, arm thrown at `speed`."""
    w = World(seed=3)
    w.reset(angle=(-0.3, 0.0), velocity=(speed, 0.0))
    _run(w, (0.0, 0.0), 12)
    audio = w.pull_audio()
    start = round(w.impacts[0].time * FS)
    return band_peak(audio[start : start + FS // 15], FS)


def test_harder_strikes_give_larger_band_peaks_above_threshold() -> None:
    peaks = [_strike_peak(omega) for omega in (2.0, 3.0, 4.0, 5.0, 6.0)]
    assert all(b > a for a, b in itertools.pairwise(peaks)), peaks
    assert peaks[0] > 2 * World().params.sound.detection_threshold


def test_without_contact_the_band_holds_only_noise_below_threshold(world: World) -> None:
    world.reset(angle=(-1.2, 0.0))
    peaks = []
    u = np.array([-0.3, 0.3])
    for _ in range(150):  # 10 s of full-torque bang-bang far from the drum: the loudest motors
        q = world.joint_state().angle
        u[0] = 0.3 if q[0] < -1.4 else (-0.3 if q[0] > -1.1 else u[0])
        u[1] = 0.3 if q[1] < -1.5 else (-0.3 if q[1] > -0.5 else u[1])
        assert not world.step(u)
        peaks.append(band_peak(world.pull_audio(), FS))
    threshold = world.params.sound.detection_threshold
    assert max(peaks) < 0.5 * threshold
    assert min(peaks) > 0.0  # there is noise


def test_random_torque_babbling_hits_the_drum_often() -> None:
    w = World(seed=0)
    babble = RandomTorque(BabbleConfig(), np.random.default_rng(0))
    loud = []
    for _ in range(4500):  # the paper's 5 min at 15 Hz
        w.step(babble(w.joint_state().angle))
        loud.append(band_peak(w.pull_audio(), FS) >= w.params.sound.detection_threshold)
    onsets = sum(b and not a for a, b in itertools.pairwise(loud))
    strikes = sum(e.normal_speed > 0.05 for e in w.impacts)
    assert onsets >= 50, onsets  # measured 83 for this seed
    assert strikes >= 200, strikes


def _trajectory(seed: int) -> tuple[np.ndarray, np.ndarray]:
    w = World(seed=seed)
    babble = RandomTorque(BabbleConfig(), np.random.default_rng(7))
    q = []
    for _ in range(60):
        w.step(babble(w.joint_state().angle))
        q.append(w.data.qpos.copy())
    return np.array(q), w.pull_audio()


def test_same_seed_same_run_and_a_new_seed_new_noise() -> None:
    q1, a1 = _trajectory(5)
    q2, a2 = _trajectory(5)
    q3, a3 = _trajectory(6)
    np.testing.assert_array_equal(q1, q2)
    np.testing.assert_array_equal(a1, a2)
    assert len(a1) == 60 * FS // 15
    np.testing.assert_array_equal(q1, q3)  # the seed is the noise, not the physics
    assert not np.array_equal(a1, a3)


def test_audio_stream_keeps_pace_with_world_time(world: World) -> None:
    _run(world, (0.0, 0.0), 7)
    assert len(world.pull_audio()) == round(world.time * FS)
    assert len(world.pull_audio()) == 0


def _silhouette(frame: np.ndarray) -> np.ndarray:
    return frame.max(axis=2) > 150  # the light arm; drum and background stay darker


def test_camera_sees_a_light_arm_on_black_that_moves_with_it(world: World) -> None:
    world.reset(angle=(-0.6, 0.0))
    before = world.render()
    assert before.shape == (480, 640, 3) and before.dtype == np.uint8
    assert np.median(before) < 10  # the black curtain
    mask_before = _silhouette(before)
    assert mask_before.sum() > 2000  # pixels of arm
    world.reset(angle=(0.2, 0.8))
    mask_after = _silhouette(world.render())
    assert (mask_before ^ mask_after).sum() > 1000


def test_a_copied_world_sees_exactly_what_the_original_will() -> None:
    world, twin = World(seed=3), World(seed=99)
    world.reset(angle=(-0.3, 0.0), velocity=(3.0, 0.0))  # thrown at the drum
    world.step((0.0, 0.0))
    twin.copy_from(world)
    world.pull_audio()
    a = _run(world, (0.1, -0.1), 10)
    b = _run(twin, (0.1, -0.1), 10)
    assert a, "the thrown arm must strike after the copy"
    assert [(e.time, e.normal_speed, e.impulse) for e in a] == [(e.time, e.normal_speed, e.impulse) for e in b]
    np.testing.assert_array_equal(world.joint_state().angle, twin.joint_state().angle)
    np.testing.assert_array_equal(world.pull_audio(), twin.pull_audio())
