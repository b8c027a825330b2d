"""The band-peak measure and the drum synthesiser, on signals whose answer is known."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from dtxd.perception.sound import band_peak
from dtxd.sim.params import SoundParams
from dtxd.sim.sound import DrumSynth

pytestmark = pytest.mark.batch  # lockstep and computation only: no clock, no time bound

FS = 48_000
N = FS // 15


def _sine(freq: float, amp: float) -> np.ndarray:
    return amp * np.sin(2 * np.pi * freq * np.arange(N) / FS)


@pytest.mark.parametrize("amp", [0.01, 0.5])
def test_band_peak_reads_the_amplitude_of_a_sine_in_band(amp: float) -> None:
    # 285 Hz sits on a bin of a 3200-sample window at 48 kHz (15 Hz spacing).
    assert band_peak(_sine(285.0, amp), FS) == pytest.approx(amp, rel=0.01)
    # Between bins the Hann window loses at most 1.5 dB.
    assert 0.84 * amp < band_peak(_sine(292.5, amp), FS) <= amp


def test_band_peak_ignores_tones_outside_the_band() -> None:
    assert band_peak(_sine(150.0, 0.5) + _sine(450.0, 0.5), FS) < 0.01


@pytest.mark.parametrize("bad", [np.zeros(1), np.zeros((2, 100))])
def test_band_peak_names_a_bad_window(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match="audio window"):
        band_peak(bad, FS)


def test_band_peak_refuses_a_window_too_short_to_resolve_the_band() -> None:
    with pytest.raises(ValueError, match="no bin"):
        band_peak(np.zeros(16), FS)


def test_a_strike_rings_with_a_partial_in_band_and_decays() -> None:
    synth = DrumSynth(SoundParams(room_noise=0.0, motor_noise_per_speed=0.0), np.random.default_rng(0))
    synth.strike(0.0, 1.0)
    blocks = [synth.block(N, np.zeros(2), np.zeros(2)) for _ in range(4)]
    peaks = [band_peak(b, FS) for b in blocks]
    assert peaks[0] > 0.05
    assert all(b < a for a, b in itertools.pairwise(peaks))  # the head rings down
    spectrum = np.abs(np.fft.rfft(blocks[0] * np.hanning(N)))
    strongest = np.fft.rfftfreq(N, 1 / FS)[np.argmax(spectrum)]
    assert 270.0 <= strongest <= 310.0


def test_a_strike_lands_on_its_sample() -> None:
    synth = DrumSynth(SoundParams(room_noise=0.0, motor_noise_per_speed=0.0), np.random.default_rng(0))
    synth.strike(1000 / FS, 1.0)
    block = synth.block(N, np.zeros(2), np.zeros(2))
    assert not block[:1001].any()
    assert block[1001] != 0.0


def test_the_partials_ring_as_the_two_pole_resonators_of_scipys_lfilter() -> None:
    from scipy.signal import lfilter

    params = SoundParams(room_noise=0.0, motor_noise_per_speed=0.0)
    synth = DrumSynth(params, np.random.default_rng(0))
    strikes = [(0.0, 1.0), (0.3, 0.4), (0.31, 2.0), (1.2, 0.05)]  # s, m/s: two close, one soft
    for t, speed in strikes:
        synth.strike(t, speed)
    out = np.concatenate([synth.block(N + k % 2, np.zeros(2), np.zeros(2)) for k in range(30)])
    x = np.zeros(len(out))
    for t, speed in strikes:
        x[round(t * FS)] += params.gain_per_speed * speed
    want = np.zeros(len(out))
    for f, tau, g in params.modes:  # g r^n sin(w n): b = (0, g r sin w), a = (1, -2 r cos w, r^2)
        w, r = 2 * np.pi * f / FS, np.exp(-1.0 / (tau * FS))
        want += lfilter([0.0, g * r * np.sin(w)], [1.0, -2 * r * np.cos(w), r * r], x)
    np.testing.assert_allclose(out, want, atol=1e-6)  # float32 output
    assert np.abs(want).max() > 0.1
