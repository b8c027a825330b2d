"""The microphone's twin: an ALSA capture device that plays the world's audio into PortAudio.

The real driver (`drivers/mic.py`) opens it with `sounddevice.InputStream` like a USB
microphone, so the whole audio path below the driver is the real one. The route:

    MicTwin.write() -> queue -> ADC thread (one 480-sample chunk every 10 ms of wall clock)
      -> FIFO -> ALSA `file` PCM (infile = the FIFO, slave = null) -> ALSA `plug` -> PortAudio

The device (`sim/alsa_fifo.py`) is an ALSA `file` PCM reading a FIFO; this module is its ADC.
Facts this rests on (alsa-lib 1.2.8, PortAudio 19.6, sounddevice 0.5, checked with strace):

- PortAudio ignores short reads: the part of its buffer that `read()` did not fill goes to the
  callback as stale memory. A read on a pipe returns what is there, so every write and every
  drain here is a whole chunk. With the driver's block size dividing the chunk (480) and
  PortAudio's "low" latency, PortAudio reads one block at a time and never sees a partial chunk.
  A larger read (block size 960, or "high" latency) gets half stale data at twice the rate,
  which the driver detects as samples arriving faster than real time.
- The null slave has no clock: PortAudio reads as fast as the FIFO delivers. The twin's ADC
  thread is the clock. It writes a chunk every 10 ms, silence when the world has not supplied
  audio, because a reader blocked on an empty FIFO cannot be stopped (`Pa_AbortStream` waits
  for the read). After `close()` the reader sees end of file and PortAudio spins; the driver
  detects samples arriving faster than real time and stops. Close the driver first.
- The twin makes PortAudio re-scan its devices at `start()`, which closes every open
  PortAudio stream: start the twin before opening streams.

Nobody reading is like an ADC whose buffer overruns: at most `max_backlog` of audio waits in
the FIFO, and the oldest chunks are drained and counted in `dropped`.
"""

from __future__ import annotations

import array
import bisect
import fcntl
import logging
import os
import termios
import threading
import time
from collections import deque

import numpy as np

from dtxd.sim.alsa_fifo import FifoCaptureDevice

log = logging.getLogger(__name__)

DEFAULT_NAME = "dtxd_twin_mic"
CHUNK = 480  # samples per FIFO write: 10 ms at 48 kHz; the driver's block size must divide it
IDLE_FLUSH = 0.05  # s without write() after which a remainder shorter than a chunk is sent
_BYTES_PER_SAMPLE = 4  # float32 mono


class MicTwin:
    """A virtual ALSA microphone playing the audio given to `write()` at 48 kHz wall-clock pace."""

    def __init__(
        self,
        sample_rate: int = 48_000,
        name: str = DEFAULT_NAME,
        chunk: int = CHUNK,
        max_backlog: float = 0.1,
        max_queue: float = 5.0,
    ) -> None:
        """A twin at `sample_rate` Hz named `name`; `chunk` samples per write, `max_*` in s."""
        if sample_rate <= 0 or chunk <= 0:
            raise ValueError(f"sample_rate and chunk must be positive, got {sample_rate}, {chunk}")
        self.sample_rate = sample_rate
        self.name = name
        self.chunk = chunk
        self._device = FifoCaptureDevice(name, sample_rate)
        # Whole chunks only: the FIFO must always hold a multiple of what PortAudio reads.
        self._max_backlog_chunks = max(1, round(max_backlog * sample_rate / chunk))
        if (self._max_backlog_chunks + 1) * chunk * _BYTES_PER_SAMPLE > 65536:
            raise ValueError(f"max_backlog {max_backlog} s does not fit a 64 KiB pipe")
        self._max_queue = round(max_queue * sample_rate)  # samples
        self.start_time = float("nan")  # s, host monotonic time of ADC sample 0
        self.underruns = 0  # times the world's audio ran dry and the ADC filled in silence
        self.dropped = 0  # samples drained from the FIFO because nobody read them in time
        self.queue_dropped = 0  # samples written faster than real time beyond max_queue
        self._lock = threading.Lock()
        self._queue: deque[np.ndarray] = deque()
        self._queued = 0  # samples in _queue
        self._written = 0  # world samples ever passed to write()
        self._last_write = -float("inf")  # s, host time of the last write()
        self._emitted = 0  # world samples ever sent to the FIFO
        # Runs of world audio in the ADC stream: world index runs_world[k] is ADC index runs_adc[k].
        self._runs_world: list[int] = []
        self._runs_adc: list[int] = []
        self._flowing = False  # the last chunk was all world audio
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False

    @property
    def device_name(self) -> str:
        """What to put in `MicConfig.device`."""
        return self.name

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> MicTwin:
        """Create the FIFO and the ALSA device, make PortAudio list it and start the ADC clock."""
        if self._thread is not None or self._closed:
            raise RuntimeError(f"MicTwin {self.name!r}: start() once, before close()")
        try:
            self._device.open()
        except Exception:
            self.close()
            raise
        self.start_time = time.monotonic()
        self._thread = threading.Thread(target=self._run, name=f"mic-twin-{self.name}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the ADC clock, remove the device and the temporary files; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._device.close()

    def __enter__(self) -> MicTwin:
        """Start the twin."""
        return self.start()

    def __exit__(self, *exc: object) -> None:
        """Close the twin."""
        self.close()

    # -- audio -----------------------------------------------------------------------------
    def write(self, samples: np.ndarray) -> None:
        """Queue float32 mono samples (full scale +-1) for the ADC; never blocks."""
        x = np.asarray(samples, dtype="<f4")
        if x.ndim != 1:
            raise ValueError(f"samples must be 1-D mono, got shape {x.shape}")
        if self._thread is None or self._closed:
            raise RuntimeError(f"MicTwin {self.name!r}: write() needs a started, open twin")
        if not x.size:
            return
        with self._lock:
            self._queue.append(x.copy())
            self._queued += x.size
            self._written += x.size
            self._last_write = time.monotonic()
            excess = self._queued - self._max_queue
            if excess > 0:
                self._discard_queued(excess)
        if excess > 0:
            log.warning("MicTwin %s: audio written faster than real time, dropped %d samples", self.name, excess)

    @property
    def pending(self) -> int:
        """World samples written but not yet sent to the FIFO."""
        with self._lock:
            return self._queued

    def capture_time(self, world_index: int) -> float:
        """Host monotonic time at which the ADC captured world sample `world_index` (0 = first written)."""
        with self._lock:
            if not 0 <= world_index < self._emitted:
                raise ValueError(f"world sample {world_index} has not been captured (have {self._emitted})")
            k = bisect.bisect_right(self._runs_world, world_index) - 1
            adc = self._runs_adc[k] + world_index - self._runs_world[k]
        return self.start_time + adc / self.sample_rate

    # -- the ADC thread --------------------------------------------------------------------
    def _run(self) -> None:
        """The ADC clock: one chunk into the FIFO per chunk period of wall clock."""
        period = self.chunk / self.sample_rate
        k = 0  # chunks sent; chunk k holds ADC samples [k chunk, (k + 1) chunk)
        while True:
            # A chunk leaves once its last sample is captured. A late thread catches up at once,
            # as a sound card's buffer would, so ADC index and host time stay locked together.
            wait = self.start_time + (k + 1) * period - time.monotonic()
            if (wait > 0 and self._stop.wait(wait)) or self._stop.is_set():
                return
            data = self._take_chunk(k * self.chunk)
            self._drain_backlog()
            try:
                os.write(self._device.fd, data.tobytes())
            except BlockingIOError:
                self.dropped += self.chunk  # the pipe is full; max_backlog keeps this from happening
            except OSError as exc:
                log.error("MicTwin %s: writing the FIFO failed: %s", self.name, exc)
                return
            k += 1

    def _take_chunk(self, adc_index: int) -> np.ndarray:
        """The next chunk of world audio, or silence when the world has not supplied a whole one.

        Silence comes in whole chunks, so each underrun delays the world's audio by one chunk
        and leaves that much more margin for the next write: the queue settles at a depth that
        absorbs the writer's jitter. A remainder shorter than a chunk is sent, padded with
        silence, once nothing has been written for IDLE_FLUSH.
        """
        out = np.zeros(self.chunk, dtype="<f4")
        with self._lock:
            n = self._queued
            if n < self.chunk and not (n and time.monotonic() - self._last_write >= IDLE_FLUSH):
                if self._flowing:
                    self.underruns += 1
                self._flowing = False
                return out
            n = min(n, self.chunk)
            if not self._flowing:
                self._runs_world.append(self._emitted)
                self._runs_adc.append(adc_index)
            out[:n] = self._pop(n)
            self._emitted += n
            self._flowing = n == self.chunk
        return out

    def _pop(self, n: int) -> np.ndarray:
        """Take the oldest `n` queued samples (the caller holds the lock)."""
        parts = []
        while n:
            head = self._queue[0]
            if head.size <= n:
                parts.append(self._queue.popleft())
                n -= head.size
            else:
                parts.append(head[:n])
                self._queue[0] = head[n:]
                n = 0
        got = np.concatenate(parts)
        self._queued -= got.size
        return got

    def _discard_queued(self, n: int) -> None:
        """Drop the oldest `n` queued samples: audio that came faster than real time."""
        self._pop(n)
        self._emitted += n  # they count as world samples that were never heard
        self._flowing = False
        self.queue_dropped += n

    def _drain_backlog(self) -> None:
        """Keep at most max_backlog in the FIFO by draining its oldest whole chunks."""
        buf = array.array("i", [0])
        fcntl.ioctl(self._device.fd, termios.FIONREAD, buf)
        chunk_bytes = self.chunk * _BYTES_PER_SAMPLE
        excess = buf[0] // chunk_bytes + 1 - self._max_backlog_chunks
        if excess <= 0:
            return
        try:
            got = os.read(self._device.fd, excess * chunk_bytes)
        except BlockingIOError:
            return  # the reader emptied it meanwhile
        self.dropped += len(got) // _BYTES_PER_SAMPLE
