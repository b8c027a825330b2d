"""Microphone driver: a sounddevice (PortAudio) input stream into a ring buffer, with host timing.

Each PortAudio callback delivers one block. The driver copies it into a ring buffer and emits a
`Sample` whose value is an `AudioBlock` (float32 mono samples and the stream index of the first
one). Its `device_time` is PortAudio's `inputBufferAdcTime`, the ADC time of the block's first
sample on PortAudio's stream clock (CLOCK_MONOTONIC on ALSA). Where PortAudio reports 0 for it
(host APIs without timing), `device_time` is the sample clock instead: first index / sample rate,
in seconds since the stream was configured.

Host time of a sample. A block reaches the callback once its last sample is captured, plus a
transport latency that is never negative and only sometimes large (scheduling, a busy machine).
So the driver maps the sample clock (index / rate) onto the host clock with a `ClockMap`
(drivers/clock.py): per stream segment, the smallest `receipt time - last index / rate` seen is
the offset, and the host time of sample i is `offset + i / rate`. The minimum rejects the jitter
of late callbacks; the minimum of the last 2 s lets the estimate follow the drift between the
ADC's crystal and the host clock, at up to 500 ppm. The estimate is later than the true capture
time by the smallest transport latency, which lies within one block.
`window(t, n)` uses it to return the n samples that end at host time t, e.g. a control tick.

Losses are counted and logged, never silent:
- overflows: PortAudio flags discarded input (`status.input_overflow`);
- gaps: the sample clock fell behind the host clock by more than `gap_tolerance` and stayed
  behind for `gap_confirm`, so samples were lost upstream (an overrun in the sound card, the USB
  link or the twin). `lost_samples` estimates how many. The index keeps counting the samples
  delivered; the clock map starts a new segment at the gap.
A source that delivers samples faster than real time (the twin's FIFO after the twin closed)
puts the driver in ERROR and stops the stream.

sounddevice is imported at configure, not with this module: its import initialises PortAudio,
which probes every ALSA device, and MicConfig and AudioWindow are needed without that.
PortAudio lists the devices once, then: a microphone plugged in later is not found until
PortAudio is re-initialised (see sim/alsa_fifo.py).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dtxd.drivers.base import DeviceNotFound, Driver, DriverError, State
from dtxd.drivers.clock import ClockMap
from dtxd.drivers.ring import SampleRing

if TYPE_CHECKING:
    import sounddevice as sd

log = logging.getLogger(__name__)

DRIFT_WINDOW = 2.0  # s, span of the running minimum that lets the offset follow clock drift
MAX_DRIFT = 500e-6  # s/s, the fastest drift followed: crystals are within 100 ppm; a busy host is not drift
MAX_LEAD = 0.5  # s, audio arriving this far ahead of real time over 1 s means the source has no clock
_WARN_INTERVAL = 1.0  # s, at most one warning of each kind per interval; the counters count all


@dataclass(frozen=True)
class MicConfig:
    """Settings of one microphone. The defaults suit the twin and a USB measurement microphone."""

    device: str | int | None = None  # PortAudio name (or a unique part of it), index, or None = default
    sample_rate: int = 48_000  # Hz
    block_size: int = 480  # samples per callback (10 ms at 48 kHz); the twin needs a divisor of 480
    channels: int = 1  # channels captured, averaged to mono
    ring_seconds: float = 2.0  # s of audio kept for window()
    latency: float | str = "low"  # s, or "low"/"high": PortAudio's suggested input latency; the twin
    # needs "low" (or <= 20 ms), which keeps PortAudio reading one block at a time
    gap_tolerance: float = 0.02  # s, a lag of the sample clock beyond this is a gap, below it jitter
    gap_confirm: float = 0.25  # s, how long the lag must persist: late callbacks recover sooner

    def __post_init__(self) -> None:
        """Refuse settings that cannot make a stream."""
        if self.sample_rate <= 0 or self.block_size <= 0 or self.channels <= 0:
            raise ValueError(
                f"sample_rate, block_size and channels must be positive, got "
                f"{self.sample_rate}, {self.block_size}, {self.channels}"
            )
        if self.ring_seconds * self.sample_rate < self.block_size:
            raise ValueError(f"ring_seconds {self.ring_seconds} s holds less than one block")
        self._check_latency()

    def _check_latency(self) -> None:
        """PortAudio takes seconds or its words "low" and "high"; anything else fails at configure."""
        if isinstance(self.latency, str):
            if self.latency not in ("low", "high"):
                raise ValueError(f'mic.latency must be "low", "high" or a number of s, got {self.latency!r}')
        elif isinstance(self.latency, bool) or not 0 <= self.latency <= 1:  # also refuses nan
            raise ValueError(f"mic.latency must be in 0..1 s, got {self.latency!r}")


@dataclass(frozen=True, eq=False)
class AudioBlock:
    """One callback's audio: float32 mono samples and the stream index of the first one."""

    samples: np.ndarray  # float32, mono, full scale +-1
    first_index: int  # index of samples[0]: counts samples delivered since the driver was made
    overflow: bool = False  # PortAudio discarded input just before this block


@dataclass(frozen=True, eq=False)
class AudioWindow:
    """n consecutive samples whose last one was captured at about `end_time` (host clock)."""

    samples: np.ndarray  # float32, mono
    first_index: int  # stream index of samples[0]
    end_time: float  # s, host monotonic time of the last sample; -inf before any audio
    age: float  # s, how much earlier than the time asked for the last sample is; 0 when covered
    missing: int  # leading samples not (or no longer) in the ring buffer, filled with zeros


class MicDriver(Driver):
    """A microphone through sounddevice: blocks to listeners, a ring buffer and host-timed windows."""

    def __init__(self, config: MicConfig | None = None, name: str = "mic") -> None:
        """A driver for `config` (default: the default input device); `name` prefixes its messages."""
        super().__init__(name)
        self.config = config or MicConfig()
        c = self.config
        self.sample_rate = c.sample_rate
        self.device_name: str | None = None  # PortAudio's name of the opened device
        self._stream: sd.InputStream | None = None
        self._stopping = False
        self._ring_lock = threading.Lock()  # the ring and the clock map, written in PortAudio's thread
        self._ring = SampleRing(max(c.block_size, round(c.ring_seconds * c.sample_rate)))
        self._clock = ClockMap(DRIFT_WINDOW, MAX_DRIFT, c.gap_tolerance, c.gap_confirm)
        self._recent: deque[tuple[float, int]] = deque()  # (receipt time, end index) over the last 1 s
        self.blocks = 0  # callbacks received
        self.overflows = 0  # blocks PortAudio flagged with input overflow
        self.gaps = 0  # losses found from timing: the sample clock fell behind the host clock
        self.lost_samples = 0  # estimated samples lost in those gaps
        self.listener_errors = 0  # exceptions raised by listeners (caught, logged)
        self._last_warning: dict[str, float] = {}

    # -- lifecycle hooks -------------------------------------------------------------------
    def _on_configure(self) -> None:
        """Find the input device and open (not start) its stream."""
        import sounddevice as sd

        c = self.config
        index, info = self._find_input(c.device)
        label = self._label(c.device, info["name"])
        if info["max_input_channels"] < c.channels:
            raise DriverError(f"{label}: has {info['max_input_channels']} input channels, {c.channels} configured")
        try:
            sd.check_input_settings(device=index, channels=c.channels, dtype="float32", samplerate=c.sample_rate)
            self._stream = sd.InputStream(
                device=index,
                samplerate=c.sample_rate,
                blocksize=c.block_size,
                channels=c.channels,
                dtype="float32",
                latency=c.latency,
                callback=self._callback,
                finished_callback=self._finished,
            )
        except (sd.PortAudioError, ValueError) as exc:
            raise DriverError(f"{label}: cannot open a {c.sample_rate} Hz input stream: {exc}") from exc
        self.device_name = info["name"]
        log.info(
            "%s: %s opened at %d Hz, %d-sample blocks, latency %.1f ms",
            self.name,
            self._label(),
            c.sample_rate,
            c.block_size,
            1e3 * self._stream.latency,
        )

    def _on_activate(self) -> None:
        """Start the stream; its first block starts a new host-time segment."""
        import sounddevice as sd

        assert self._stream is not None
        with self._ring_lock:
            self._clock.resync()
        try:
            self._stream.start()
        except sd.PortAudioError as exc:
            raise DriverError(f"{self._label()}: cannot start the input stream: {exc}") from exc

    def _on_deactivate(self) -> None:
        """Stop the stream; the device stays open."""
        import sounddevice as sd

        if self._stream is None:
            return
        self._stopping = True
        try:
            # Abort, not stop: there is no input to drain, and it returns at once.
            self._stream.abort(ignore_errors=False)
        except sd.PortAudioError as exc:
            raise DriverError(f"{self._label()}: cannot stop the input stream: {exc}") from exc
        finally:
            self._stopping = False

    def _on_close(self) -> None:
        """Close the stream, if any."""
        import sounddevice as sd

        stream, self._stream = self._stream, None
        if stream is not None:
            self._stopping = True
            try:
                stream.close(ignore_errors=False)
            except sd.PortAudioError as exc:
                raise DriverError(f"{self._label()}: closing the input stream failed: {exc}") from exc
            finally:
                self._stopping = False

    # -- audio -----------------------------------------------------------------------------
    def window(self, end_host_time: float, n: int) -> AudioWindow:
        """The `n` samples ending with the one captured at `end_host_time` (host monotonic, s).

        If that sample has not arrived yet, the window ends with the newest sample and `age`
        says how much older it is. Samples before the stream began or already overwritten in
        the ring read as zeros, counted in `missing`. A gap inside the window is not padded:
        the window holds n consecutive delivered samples.
        """
        if n <= 0 or n > self._ring.size:
            raise ValueError(f"window of {n} samples: need 1 to {self._ring.size} (the ring)")
        with self._ring_lock:
            newest = self._ring.end - 1
            if newest < 0:
                return AudioWindow(np.zeros(n, dtype=np.float32), -n, -math.inf, math.inf, n)
            end = min(round(self._clock.to_device(end_host_time) * self.sample_rate), newest)
            first = end - n + 1
            out, missing = self._ring.read(first, n)
            end_time = self._clock.to_host(end / self.sample_rate)
        age = end_host_time - end_time
        # Within half a sample the window ends at the asked time: what is left is rounding.
        return AudioWindow(out, first, end_time, age if age > 0.5 / self.sample_rate else 0.0, missing)

    def host_time_of(self, index: int) -> float:
        """Estimated host monotonic time (s) at which stream sample `index` was captured."""
        with self._ring_lock:
            if not self._clock.ready:
                raise ValueError(f"{self.name}: {self._label()}: no audio received yet")
            return self._clock.to_host(index / self.sample_rate)

    @property
    def samples(self) -> int:
        """Samples delivered since the driver was made (the next block's first index)."""
        return self._ring.end

    def counters(self) -> dict[str, int]:
        """Health counters, for status and telemetry."""
        return {
            "blocks": self.blocks,
            "samples": self._ring.end,
            "overflows": self.overflows,
            "gaps": self.gaps,
            "lost_samples": self.lost_samples,
            "listener_errors": self.listener_errors,
        }

    # -- PortAudio's thread ----------------------------------------------------------------
    def _callback(self, indata: np.ndarray, frames: int, time_info: Any, status: sd.CallbackFlags) -> None:
        """PortAudio's callback: ring buffer, clock, counters, then the listeners."""
        host_time = time.monotonic()  # first: the copy below must not count as transport latency
        mono = indata[:, 0].copy() if indata.shape[1] == 1 else indata.mean(axis=1, dtype=np.float32)
        with self._ring_lock:
            first = self._ring.write(mono)
            self._clock.forget_before(self._ring.oldest / self.sample_rate)
            self._clock.update(host_time, (first + frames - 1) / self.sample_rate)
            step = self._clock.last_step
        lead = self._lead(host_time, first + frames)
        self.blocks += 1
        overflow = bool(status.input_overflow)
        if overflow:
            self.overflows += 1
            self._warn("overflow", "input overflow at sample %d (%d so far)", first, self.overflows)
        if step > 0:
            lost = round(step * self.sample_rate)
            self.lost_samples += lost  # before gaps: whoever sees the gap sees its size
            self.gaps += 1
            self._warn("gap", "gap of about %d samples before sample %d (%d so far)", lost, first, self.gaps)
        elif lead > MAX_LEAD:
            self.fail(
                f"{self._label()}: delivers samples {lead:.2f} s ahead of real time over 1 s, "
                f"its source has no clock (on the twin: closed too early, or PortAudio reads more "
                f"than its chunk: block_size must divide it, latency 'low')"
            )
            import sounddevice as sd

            raise sd.CallbackAbort
        adc = time_info.inputBufferAdcTime
        device_time = adc if adc > 0 else first / self.sample_rate
        try:
            self._emit(device_time, AudioBlock(mono, first, overflow), host_time=host_time)
        except Exception:
            self.listener_errors += 1
            if self._warn_due("listener"):
                log.exception("%s: a listener failed (%d so far)", self.name, self.listener_errors)

    def _finished(self) -> None:
        """PortAudio's end-of-stream callback: a stream that ends by itself is a fault."""
        if self._state is State.ACTIVE and not self._stopping:
            self.fail(f"{self._label()}: the input stream stopped on its own")

    # -- helpers ---------------------------------------------------------------------------
    def _lead(self, host_time: float, end: int) -> float:
        """How far (s) the audio received over the last second runs ahead of real time."""
        recent = self._recent
        recent.append((host_time, end))
        while host_time - recent[0][0] > 1.0:
            recent.popleft()
        t0, end0 = recent[0]
        return (end - end0) / self.sample_rate - (host_time - t0)

    def _find_input(self, device: str | int | None) -> tuple[int, dict]:
        """Resolve `device` to a PortAudio input device, or raise DeviceNotFound listing the inputs."""
        import sounddevice as sd

        devices = list(sd.query_devices())
        inputs = [d for d in devices if d["max_input_channels"] > 0]
        listing = ", ".join(f"{d['index']}: {d['name']!r}" for d in inputs) or "none"
        if device is None:
            try:
                info = sd.query_devices(kind="input")
            except (sd.PortAudioError, ValueError):
                raise DeviceNotFound(f"no default audio input device; input devices: {listing}") from None
            return int(info["index"]), dict(info)
        if isinstance(device, int):
            matches = [d for d in inputs if d["index"] == device]
        else:
            exact = [d for d in inputs if d["name"] == device]
            wanted = device.lower()
            matches = exact or [d for d in inputs if wanted in d["name"].lower()]
        if not matches:
            raise DeviceNotFound(f"no audio input device {device!r}; input devices: {listing}")
        if len(matches) > 1:
            names = ", ".join(repr(d["name"]) for d in matches)
            raise DriverError(f"audio input {device!r} is ambiguous, it matches {names}")
        return int(matches[0]["index"]), dict(matches[0])

    def _label(self, device: str | int | None = None, resolved: str | None = None) -> str:
        """The device as messages name it: the device asked for and PortAudio's name for it."""
        wanted = self.config.device if device is None else device
        name = resolved or self.device_name
        if name is None or name == wanted:
            return f"audio input {wanted!r}"
        return f"audio input {wanted!r} ({name!r})"

    def _warn_due(self, kind: str) -> bool:
        """Whether a warning of `kind` may be logged now (one per _WARN_INTERVAL)."""
        now = time.monotonic()
        if now - self._last_warning.get(kind, -math.inf) < _WARN_INTERVAL:
            return False
        self._last_warning[kind] = now
        return True

    def _warn(self, kind: str, fmt: str, *args: object) -> None:
        """Log a rate-limited warning that names the device."""
        if self._warn_due(kind):
            log.warning("%s: %s: " + fmt, self.name, self._label(), *args)
