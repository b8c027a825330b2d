"""The microphone driver against its twin: real PortAudio streams over the twin's ALSA device."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from dtxd.drivers.base import DeviceNotFound, DriverError, LifecycleError, Sample, State
from dtxd.drivers.clock import ClockMap
from dtxd.drivers.mic import DRIFT_WINDOW, MAX_DRIFT, AudioBlock, MicConfig, MicDriver
from dtxd.perception.sound import band_peak
from dtxd.sim.mic_twin import MicTwin
from dtxd.sim.world import World
from tests.support.loopback import wait_for

FS = 48_000
BLOCK = MicConfig().block_size


@pytest.fixture
def twin() -> Iterator[MicTwin]:
    """A started twin microphone, closed after the test."""
    with MicTwin(FS) as t:
        yield t


@pytest.fixture
def mic(twin: MicTwin) -> Iterator[MicDriver]:
    """An unconfigured driver for the twin, closed after the test."""
    # Requested after the twin, so pytest closes it first: the driver must close before the twin.
    d = MicDriver(MicConfig(device=twin.device_name))
    yield d
    d.close()


def _delivered(twin: MicTwin, mic: MicDriver, written: int) -> bool:
    """Until the driver holds the last of the `written` world samples: through the FIFO and PortAudio."""
    assert wait_for(lambda: twin.pending == 0)  # the twin's ADC has captured them all
    last = twin.capture_time(written - 1)
    return wait_for(lambda: mic.window(last, 1).age == 0.0)


def _closes_promptly(d: MicDriver, timeout: float = 5.0) -> bool:
    """close() in a thread: a hang fails the test instead of stalling the suite."""
    t = threading.Thread(target=d.close, daemon=True)
    t.start()
    t.join(timeout)
    return not t.is_alive() and d.state is State.FINALIZED


def test_the_sample_clock_rides_out_jitter_and_starts_a_segment_at_a_gap() -> None:
    """Late blocks are jitter; 0.1 s of samples lost upstream is one step, and each side keeps its offset."""
    config = MicConfig()
    clock = ClockMap(DRIFT_WINDOW, MAX_DRIFT, config.gap_tolerance, config.gap_confirm)
    rng = np.random.default_rng(0)
    lost = 4800  # samples the ADC captured but nobody delivered, before block 300
    steps = []
    for k in range(600):
        last = (k + 1) * BLOCK - 1  # index of the block's last sample, as delivered
        captured = 50.0 + (last + (lost if k >= 300 else 0)) / FS
        late = 0.0002 + rng.exponential(0.002) + (0.015 if k % 50 == 7 else 0.0)  # some very late
        clock.update(captured + late, last / FS)
        steps.append(clock.last_step)
    (stepped,) = np.flatnonzero(steps)  # one step, confirmed within gap_confirm of the gap
    assert 300 < stepped <= 300 + config.gap_confirm * FS / BLOCK + 1
    assert abs(steps[stepped] * FS - lost) < BLOCK
    before, after = 300 * BLOCK - 1, 300 * BLOCK  # the last sample before the gap, the first after
    assert 0 < clock.to_host(before / FS) - (50.0 + before / FS) < 0.001
    assert 0 < clock.to_host(after / FS) - (50.0 + (after + lost) / FS) < 0.001
    in_gap = 50.0 + (before + lost / 2) / FS  # host time at which the lost samples were captured
    assert round(clock.to_device(in_gap) * FS) == before


def test_a_strike_reaches_the_driver_in_band_on_time(twin: MicTwin, mic: MicDriver) -> None:
    """A scripted strike, played in real time, reads above threshold where the twin captured it."""
    mic.configure()
    mic.activate()
    world = World(seed=0)
    world.reset(angle=(-0.3, 0.0), velocity=(3.0, 0.0))
    period = 1.0 / world.params.control_rate
    start, written = time.monotonic(), 0
    for k in range(8):  # the strike comes at about 0.14 s; the rest is its decay
        world.step((0.0, 0.0))
        audio = world.pull_audio()
        twin.write(audio)
        written += len(audio)
        time.sleep(max(0.0, start + (k + 1) * period - time.monotonic()))  # the feed's pace: one period a step
    world.close()
    assert _delivered(twin, mic, written)

    strike = round(world.impacts[0].time * FS)
    t_hit = twin.capture_time(strike)  # when the twin's ADC captured the strike, host clock
    n = round(period * FS)  # one control period, the window the daemon takes
    threshold = world.params.sound.detection_threshold
    after = mic.window(t_hit + n / FS, n)
    before = mic.window(t_hit - 0.005, n)
    assert after.age == 0.0 and after.missing == 0
    assert band_peak(after.samples, FS) > 5 * threshold
    assert band_peak(before.samples, FS) < threshold

    # The onset in the driver's samples, mapped to host time, lands where the twin captured it.
    around = mic.window(t_hit + 0.05, 4800)
    loud = np.flatnonzero(np.abs(around.samples) > 0.03)  # noise stays below 0.012
    assert loud.size and 0 < loud[0] < 4800 - 1
    onset = around.end_time - (4800 - 1 - loud[0]) / FS
    assert abs(onset - t_hit) < BLOCK / FS
    assert mic.counters()["gaps"] == 0 and mic.overflows == 0


def test_blocks_carry_contiguous_indices_and_adc_time(twin: MicTwin, mic: MicDriver) -> None:
    """Blocks arrive in order, bit-exact, with indices that add up and PortAudio's ADC time."""
    got: list[Sample] = []
    mic.add_listener(got.append)
    mic.configure()
    mic.activate()
    ramp = (np.arange(FS // 5, dtype=np.float32) + 1) / FS  # 0.2 s, every value distinct
    twin.write(ramp)
    assert _delivered(twin, mic, ramp.size)
    mic.deactivate()
    blocks = [s.value for s in got]
    assert all(isinstance(b, AudioBlock) and b.samples.dtype == np.float32 for b in blocks)
    assert [b.first_index for b in blocks] == [k * BLOCK for k in range(len(blocks))]
    stream = np.concatenate([b.samples for b in blocks])
    assert np.array_equal(stream[stream > 0], ramp)  # bit-exact through ALSA and PortAudio
    assert [s.seq for s in got] == list(range(len(got)))
    # PortAudio's ADC time of a block's first sample precedes its receipt by about a block (more
    # when the callback waits for the GIL on a busy machine).
    lag = np.array([s.host_time - s.device_time for s in got[5:]])
    assert np.all(lag > 0) and 0.5 * BLOCK / FS < np.median(lag) < 2 * BLOCK / FS


def test_window_reports_age_and_missing_samples(twin: MicTwin, mic: MicDriver) -> None:
    """A window for the future says how stale it is; one from before the stream is zeros."""
    mic.configure()
    empty = mic.window(time.monotonic(), 100)  # configured, not started: nothing received
    assert empty.missing == 100 and empty.age == float("inf")
    mic.activate()
    assert wait_for(lambda: mic.samples >= 10 * BLOCK)
    now = time.monotonic()
    ahead = mic.window(now + 1.0, BLOCK)
    assert 0.9 < ahead.age < 1.1 and ahead.missing == 0
    older = mic.window(mic.host_time_of(0) - 0.5, BLOCK)
    assert older.missing == BLOCK and not older.samples.any()
    with pytest.raises(ValueError, match="window"):
        mic.window(now, 10**7)


def test_a_stalled_callback_loses_audio_and_the_gap_is_counted(
    twin: MicTwin, mic: MicDriver, caplog: pytest.LogCaptureFixture
) -> None:
    """A listener that stalls PortAudio's thread for 0.5 s costs audio; the driver counts the gap."""
    dropped_before: list[int] = []

    def stall(sample: Sample) -> None:
        """Block the callback once, for 0.5 s."""
        # Stalls PortAudio's thread: the twin's ADC keeps going and overruns, as a sound card would.
        if sample.seq == 20:
            dropped_before.append(twin.dropped)
            time.sleep(0.5)  # the stall under test, a duration

    mic.add_listener(stall)
    caplog.set_level(logging.WARNING, logger="dtxd.drivers.mic")
    mic.configure()
    mic.activate()
    assert wait_for(lambda: mic.gaps > 0)
    assert twin.dropped - dropped_before[0] > 0.3 * FS  # 0.5 s stalled, 0.1 s of it waited in the FIFO

    def accounted() -> bool:
        """The driver's estimate matches what the twin dropped, to about a block per gap."""
        # A machine too busy to read for 0.1 s loses more: the driver confirms such a gap 0.25 s
        # later, and one under gap_tolerance (20 ms) it does not see at all.
        return abs(mic.lost_samples - (twin.dropped - dropped_before[0])) <= BLOCK * (mic.gaps + 1)

    assert wait_for(accounted, 2.0)
    # PortAudio's thread logs just after counting.
    assert wait_for(
        lambda: any("gap of about" in r.getMessage() and twin.device_name in r.getMessage() for r in caplog.records)
    )
    assert mic.state is State.ACTIVE  # a gap is counted, not fatal


def test_an_absent_device_is_named_with_the_inputs_there_are(twin: MicTwin) -> None:
    """A missing name or index raises DeviceNotFound naming it and listing the inputs."""
    for device in ("no_such_microphone", 999):
        d = MicDriver(MicConfig(device=device))
        with pytest.raises(DeviceNotFound, match=str(device)) as err:
            d.configure()
        assert twin.device_name in str(err.value)  # the list of input devices
        assert d.state is State.ERROR and str(device) in (d.error or "")
        assert _closes_promptly(d)


def test_a_stream_the_device_refuses_is_a_driver_error_naming_it(twin: MicTwin) -> None:
    """PortAudio's refusal of a setting becomes a DriverError that names the device."""
    d = MicDriver(MicConfig(device=twin.device_name, sample_rate=1000))  # ALSA: 8 kHz and up
    with pytest.raises(DriverError, match=twin.device_name):
        d.configure()
    assert d.state is State.ERROR
    assert _closes_promptly(d)


def test_close_is_safe_from_every_state(twin: MicTwin) -> None:
    """close() works, promptly, from unconfigured, inactive, active and finalized."""
    config = MicConfig(device=twin.device_name)
    fresh = MicDriver(config)
    assert _closes_promptly(fresh)
    fresh.close()  # twice is fine
    with pytest.raises(LifecycleError):
        fresh.configure()

    inactive = MicDriver(config)
    inactive.configure()
    assert _closes_promptly(inactive)

    active = MicDriver(config)
    firsts: list[int] = []
    active.add_listener(lambda s: firsts.append(s.value.first_index))
    active.configure()
    active.activate()
    assert wait_for(lambda: active.blocks > 3)
    active.deactivate()
    stopped_at, blocks = active.samples, active.blocks
    active.activate()  # a restart goes on counting: indices are never reused
    assert wait_for(lambda: active.blocks > blocks + 3)
    got = list(firsts)  # PortAudio's thread goes on appending
    assert stopped_at in got and got == [k * BLOCK for k in range(len(got))]
    assert _closes_promptly(active)
    blocks = active.blocks
    time.sleep(0.05)  # five block periods, in which a live stream would deliver: nothing may come
    assert active.blocks == blocks  # the stream is gone


def test_a_twin_closed_under_an_active_driver_puts_it_in_error(twin: MicTwin, mic: MicDriver) -> None:
    """Closing the twin first makes the driver fail loudly instead of reading garbage."""
    mic.configure()
    mic.activate()
    assert wait_for(lambda: mic.blocks > 3)
    twin.close()  # the wrong order: the FIFO hits end of file and PortAudio reads garbage at full speed
    assert wait_for(lambda: mic.state is State.ERROR)
    assert "ahead of real time" in (mic.error or "")
    assert _closes_promptly(mic)


def test_a_block_size_the_twin_cannot_serve_fails_loudly(twin: MicTwin) -> None:
    """PortAudio reading 960 samples from a FIFO fed 480 at a time gets half stale: an error, not noise."""
    d = MicDriver(MicConfig(device=twin.device_name, block_size=2 * BLOCK))
    d.configure()
    d.activate()
    assert wait_for(lambda: d.state is State.ERROR)
    assert "block_size must divide" in (d.error or "")
    assert _closes_promptly(d)
