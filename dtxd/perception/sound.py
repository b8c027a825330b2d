"""Task state from sound (paper Sec. II-E-1): the FFT band peak v in the drum's band."""

from __future__ import annotations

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
    hann = np.hanning(x.size)
    spectrum = np.abs(np.fft.rfft(x * hann)) * 2.0 / hann.sum()
    freqs = np.fft.rfftfreq(x.size, 1.0 / sample_rate)
    in_band = (freqs >= band[0]) & (freqs <= band[1])
    if not in_band.any():
        raise ValueError(f"a {x.size}-sample window at {sample_rate} Hz has no bin in {band} Hz")
    return float(spectrum[in_band].max())
