"""`dtxd mics`: the audio input devices sounddevice (PortAudio) sees, and the one `[mic] device` selects.

One line per input device: PortAudio's index, its name, its input channels, its default
sample rate and its host API. The device `[mic] device` selects is marked `*`, found exactly as
the microphone driver finds it when it opens the stream (`drivers.mic.MicDriver`): an index,
a name or a unique part of one, or the default input when the key is not set.
"""

from __future__ import annotations

from dataclasses import dataclass

from dtxd.drivers.base import DeviceNotFound, DriverError
from dtxd.drivers.mic import MicConfig, MicDriver


@dataclass(frozen=True)
class Mic:
    """One PortAudio input device."""

    index: int
    name: str
    channels: int
    rate: float  # Hz, PortAudio's default sample rate for it
    host_api: str

    def line(self, selected: bool) -> str:
        mark = "*" if selected else " "
        return f"{mark} {self.index:3d}  {self.name!r}  {self.channels} ch  {self.rate:.0f} Hz  {self.host_api}"


def _sounddevice():
    try:
        import sounddevice as sd
    except OSError as exc:  # the PortAudio library is missing
        raise DriverError(f"sounddevice cannot load PortAudio ({exc}): install libportaudio2") from None
    return sd


def list_mics() -> list[Mic]:
    """Every device with an input channel, in PortAudio's order."""
    sd = _sounddevice()
    apis = [a["name"] for a in sd.query_hostapis()]
    inputs = [d for d in sd.query_devices() if d["max_input_channels"] > 0]
    return [
        Mic(d["index"], d["name"], d["max_input_channels"], d["default_samplerate"], apis[d["hostapi"]]) for d in inputs
    ]


def mics_command(cfg: MicConfig) -> int:
    """`dtxd mics`: one line per input device, `*` on the selected one; DeviceNotFound (69) when none is selected."""
    mics = list_mics()
    if not mics:
        raise DeviceNotFound("no audio input device found (is the microphone plugged in? `arecord -l` lists ALSA's)")
    wanted = "the default input" if cfg.device is None else f"[mic] device = {cfg.device!r}"
    try:
        selected, _ = MicDriver(cfg)._find_input(cfg.device)  # as the driver opens it
    except DriverError as exc:  # none, or more than one matches
        for mic in mics:
            print(mic.line(False))
        raise DriverError(f"{wanted} selects no single device of these: {exc}") from None
    for mic in mics:
        print(mic.line(mic.index == selected))
    print(f"the daemon opens the one marked *: {wanted}")
    return 0
