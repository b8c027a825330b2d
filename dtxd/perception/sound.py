"""Task state from sound (paper Sec. II-E-1): the FFT band peak v in the drum's band."""

from __future__ import annotations

import functools

import numpy as np

DRUM_BAND = (270.0, 310.0)  # Hz, the band where the Wadaiko's strike is strongest (paper)


def band_peak(window: np.ndarray, sample_rate: float, band: tuple[float, float] = DRUM_BAND) -> float:
    """Largest FFT magnitude in `band` of a Hann-windowed audio window, in signal amplitude.

    The spectrum is scaled by 2 / sum(hann), so a steady sine of amplitude A centred on a bin
    reads A: v is then comparable across window lengths and sample rates.
    """
    x = np.asarray(window, dtype=float)
    if x.ndim != 1 or x.size < 2:
        raise ValueError(f"audio window must be 1-D with at least 2 samples, got shape {x.shape}")
    return float(np.abs(_band_dft(x.size, float(sample_rate), tuple(band)) @ x).max())


@functools.lru_cache(maxsize=16)
def _band_dft(n: int, sample_rate: float, band: tuple[float, float]) -> np.ndarray:
    """The rows of the scaled, Hann-windowed DFT for the rfft bins in `band` (k x n complex).

    Only the band's few bins are needed, so this costs a tenth of a full FFT per window; the
    planners evaluate thousands of windows a tick.
    """
    hann, freqs = np.hanning(n), np.fft.rfftfreq(n, 1.0 / sample_rate)
    bins = np.flatnonzero((freqs >= band[0]) & (freqs <= band[1]))
    if not bins.size:
        raise ValueError(f"a {n}-sample window at {sample_rate} Hz has no bin in {band} Hz")
    return np.exp(-2j * np.pi * np.outer(bins, np.arange(n)) / n) * hann * (2.0 / hann.sum())
