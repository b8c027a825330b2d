"""Microphone signal of the twin: a modal Wadaiko excited by impacts, plus room and motor noise."""

from __future__ import annotations

import functools

import numpy as np

from dtxd.sim.params import SoundParams

# A partial's amplitude below this is inaudible (-140 dB full scale): skip synthesising a silent head.
_SILENT = 1e-7


class DrumSynth:
    """Synthesises the 48 kHz microphone signal block by block from strikes and motor activity.

    Each partial of the head is a two-pole resonator whose impulse response is
    g A r^n sin(w n), with r = exp(-1 / (tau fs)); a strike at speed v is an impulse of height
    A = gain_per_speed * v, so the sound grows linearly with the impact speed.
    """

    def __init__(self, params: SoundParams, rng: np.random.Generator) -> None:
        self.params = params
        self._rng = rng
        fs = params.sample_rate
        modes = np.array(params.modes, dtype=float)
        # The resonator as the imaginary part of a complex one-pole with pole p = r e^(iw):
        # z(n) = p z(n-1) + g x(n), y(n) = Im z(n); whole blocks at once in numpy, no filter loop.
        self._log_pole = tuple(-1.0 / (modes[:, 1] * fs) + 2j * np.pi * modes[:, 0] / fs)
        self._gain = modes[:, 2]
        self._ring = np.zeros(len(modes), dtype=complex)  # z of each partial after the last sample
        self._pending: list[tuple[int, float]] = []  # (sample index, impulse height)
        self._sample = 0  # index of the next sample to synthesise
        self._whine_phase = 0.0

    @property
    def time(self) -> float:
        """Stream time of the next sample, s."""
        return self._sample / self.params.sample_rate

    def strike(self, time: float, speed: float) -> None:
        """Excite the head at `time` (s) by a stick arriving at `speed` m/s along the head's normal."""
        index = max(round(time * self.params.sample_rate), self._sample)
        self._pending.append((index, self.params.gain_per_speed * abs(speed)))

    def block(self, n: int, joint_speed: np.ndarray, torque: np.ndarray) -> np.ndarray:
        """The next `n` samples (float32, full scale +-1) given the motors' speed and torque."""
        excitation = np.zeros(n)
        later = []
        for index, height in self._pending:
            if index < self._sample + n:
                excitation[index - self._sample] += height
            else:
                later.append((index, height))
        self._pending = later
        out = self._noise(n, joint_speed, torque)
        if excitation.any() or np.abs(self._ring).max() > _SILENT:
            out += self._resonate(excitation)
        self._sample += n
        return np.clip(out, -1.0, 1.0).astype(np.float32)

    def _resonate(self, excitation: np.ndarray) -> np.ndarray:
        """The partials summed over one block: the ringing carried in, plus each impulse's ring from its sample on."""
        n = len(excitation)
        powers = _powers(self._log_pole, n)
        z = self._ring[:, None] * powers[:, 1:]
        for k in np.flatnonzero(excitation):
            z[:, k:] += (self._gain * excitation[k])[:, None] * powers[:, : n - k]
        self._ring = z[:, -1]
        return z.imag.sum(axis=0)

    def _noise(self, n: int, joint_speed: np.ndarray, torque: np.ndarray) -> np.ndarray:
        """Room hiss, gear noise growing with joint speed, and PWM whine growing with torque."""
        p = self.params
        sigma = p.room_noise + p.motor_noise_per_speed * float(np.abs(joint_speed).sum())
        noise = sigma * self._rng.standard_normal(n)
        whine_amp = p.motor_whine_per_torque * float(np.abs(torque).sum())
        step = 2.0 * np.pi * p.motor_whine_hz / p.sample_rate
        phase = self._whine_phase + step * np.arange(n)
        self._whine_phase = float((phase[-1] + step) % (2.0 * np.pi))
        return noise + whine_amp * np.sin(phase)


@functools.lru_cache(maxsize=16)
def _powers(log_pole: tuple[complex, ...], n: int) -> np.ndarray:
    """p^0 .. p^n of each partial's pole, shared by every synth of these modes (a block is nearly always n long)."""
    powers = np.exp(np.array(log_pole)[:, None] * np.arange(n + 1))
    powers.flags.writeable = False
    return powers
