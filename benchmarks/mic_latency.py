"""Microphone path latency: from MicTwin.write() to the driver's listener, through ALSA and PortAudio."""

from __future__ import annotations

import threading
import time

import numpy as np

from dtxd.drivers.base import Sample
from dtxd.drivers.mic import MicConfig, MicDriver
from dtxd.sim.mic_twin import MicTwin

BLOCKS = 1000  # 10 s of 10 ms blocks
QUICK_BLOCKS = 50  # a smoke run, for the tests
_SETTLE = 0.05  # s, for the last block to cross the FIFO and PortAudio


def run(quick: bool = False) -> dict:
    """Per block: write() -> listener, and the twin's ADC capture of its last sample -> listener."""
    blocks = QUICK_BLOCKS if quick else BLOCKS
    config = MicConfig()
    n, fs = config.block_size, config.sample_rate
    received: dict[float, float] = {}  # block's marker value -> host time the listener got it
    lock = threading.Lock()

    def listen(sample: Sample) -> None:
        """Note when the block named by its marker value arrived."""
        marker = float(sample.value.samples[0])
        if marker:
            with lock:
                received.setdefault(marker, sample.host_time)

    written = np.empty(blocks)
    with MicTwin(fs, chunk=n) as twin:
        mic = MicDriver(MicConfig(device=twin.device_name))
        mic.add_listener(listen)
        try:
            mic.configure()
            mic.activate()
            time.sleep(0.2)  # past the burst of what waited in the FIFO before the stream began
            start = time.monotonic()
            for k in range(blocks):
                # A constant block (k + 1) / 4096 is exact in float32: it names the block downstream.
                time.sleep(max(0.0, start + k * n / fs - time.monotonic()))
                written[k] = time.monotonic()
                twin.write(np.full(n, (k + 1) / 4096, dtype=np.float32))
            time.sleep(_SETTLE + 2 * n / fs)
            captured = np.array([twin.capture_time(k * n + n - 1) for k in range(blocks)])
            counters = mic.counters()
            underruns = twin.underruns
        finally:
            mic.close()
    got = np.array([received.get((k + 1) / 4096, np.nan) for k in range(blocks)])
    ok = np.isfinite(got)
    write_ms = 1e3 * (got[ok] - written[ok])
    capture_ms = 1e3 * (got[ok] - captured[ok])
    return {
        "blocks": blocks,
        "block_size": n,
        "sample_rate": fs,
        "received": int(ok.sum()),
        "write_to_listener_ms_median": float(np.median(write_ms)),
        "write_to_listener_ms_p99": float(np.percentile(write_ms, 99)),
        "capture_to_listener_ms_median": float(np.median(capture_ms)),
        "capture_to_listener_ms_p99": float(np.percentile(capture_ms, 99)),
        "twin_underruns": underruns,
        "driver_gaps": counters["gaps"],
        "driver_overflows": counters["overflows"],
        "notes": (
            "write_to_listener includes the wait for the twin's next 10 ms ADC slot; "
            "capture_to_listener is FIFO + ALSA + PortAudio + callback after the block's last sample"
        ),
    }
