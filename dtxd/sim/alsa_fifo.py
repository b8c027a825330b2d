"""A virtual ALSA capture device fed from a FIFO, made visible to PortAudio in this process.

The ALSA configuration is a file in a temporary directory, added to the process's
`ALSA_CONFIG_PATH` after the system's `alsa.conf` (so the real devices stay visible):

    pcm.dtxd_twin_mic {
        type plug                       # converts to whatever PortAudio asks for
        slave {
            pcm {
                type file               # reads its samples from `infile`
                slave.pcm { type null } # the clock-less source under it
                file "/dev/null"        # the plugin must also write the stream somewhere
                infile "<tmp>/mic.fifo"
                format "raw"
            }
            format FLOAT_LE             # the bytes in the FIFO: float32, mono, 48 kHz
            rate 48000
            channels 1
        }
    }

Facts this rests on (alsa-lib 1.2.8, PortAudio 19.6, sounddevice 0.5, checked with strace):

- The file plugin reads `infile` only on the read/write path, not through mmap. On this
  device PortAudio uses that path: `snd_pcm_readi`, one host buffer per `read()` of the FIFO.
- Opening the PCM opens the FIFO for reading, which blocks until a writer has it open. The
  device therefore holds it open read-write from open to close, so PortAudio can enumerate and
  open the device at any time.
- PortAudio lists devices once, in `Pa_Initialize`. `open()` re-initialises it (sounddevice's
  `_terminate()` / `_initialize()`, the re-scan its maintainer recommends) when the device is
  not listed yet. That closes every open PortAudio stream: open the device before opening
  streams. alsa-lib itself reloads its configuration at the next open whenever
  `ALSA_CONFIG_PATH` or one of its files changed, so no variable has to be set in advance.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import threading
import weakref
from pathlib import Path

_CONFIG_VAR = "ALSA_CONFIG_PATH"
# Temporary directories are named <prefix><pid>-<random>: a killed process (SIGKILL, SIGTERM
# without a handler) leaves its directory behind, and the next device removes it.
_DIR_PREFIX = "dtxd-mic-"

_PCM_TEMPLATE = """\
# Written by dtxd's MicTwin for this process; removed when the twin closes.
pcm.{name} {{
    type plug
    slave {{
        pcm {{
            type file
            slave.pcm {{ type null }}
            file "/dev/null"
            infile "{fifo}"
            format "raw"
        }}
        format FLOAT_LE
        rate {rate}
        channels 1
    }}
}}
"""

# ALSA_CONFIG_PATH is per process: the devices alive in it, and the value from before the first.
_env_lock = threading.Lock()
_active_configs: dict[str, Path] = {}
_env_before: str | None = None


def _system_config() -> str | None:
    """The configuration ALSA reads when ALSA_CONFIG_PATH is unset, if it exists."""
    top = Path(os.environ.get("ALSA_CONFIG_DIR", "/usr/share/alsa")) / "alsa.conf"
    return str(top) if top.is_file() else None


def _apply_env() -> None:
    """Point ALSA_CONFIG_PATH at the system configuration plus every live device's file."""
    if not _active_configs:
        if _env_before is None:
            os.environ.pop(_CONFIG_VAR, None)
        else:
            os.environ[_CONFIG_VAR] = _env_before
        return
    base = _env_before if _env_before is not None else _system_config()
    parts = ([base] if base else []) + [str(p) for p in _active_configs.values()]
    os.environ[_CONFIG_VAR] = ":".join(parts)


def _register(name: str, config: Path) -> None:
    """Add a device's ALSA file to this process's ALSA_CONFIG_PATH."""
    global _env_before
    with _env_lock:
        if name in _active_configs:
            raise RuntimeError(f"MicTwin: an ALSA device named {name!r} is already live in this process")
        if not _active_configs:
            _env_before = os.environ.get(_CONFIG_VAR)
        _active_configs[name] = config
        _apply_env()


def _unregister(name: str) -> None:
    """Take a device's ALSA file out of ALSA_CONFIG_PATH again."""
    with _env_lock:
        if _active_configs.pop(name, None) is not None:
            _apply_env()


def _remove_stale_dirs() -> None:
    """Remove the temporary directories of devices whose process died without closing them."""
    for d in Path(tempfile.gettempdir()).glob(f"{_DIR_PREFIX}*-*"):
        pid = d.name[len(_DIR_PREFIX) :].split("-", 1)[0]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(d, ignore_errors=True)
        except PermissionError:
            pass  # alive, another user's


def _make_visible_to_portaudio(name: str) -> None:
    """Re-initialise PortAudio if its device list, made at initialisation, lacks `name`."""
    import sounddevice as sd  # imported here: its import enumerates devices, needs the env var set

    def listed() -> bool:
        """Whether PortAudio's device list has `name` as an input."""
        return any(d["name"] == name and d["max_input_channels"] > 0 for d in sd.query_devices())

    if listed():
        return
    if sd._initialized:
        sd._terminate()
    sd._initialize()
    if not listed():
        raise RuntimeError(
            f"MicTwin: PortAudio does not list {name!r} after re-initialising; "
            f"{_CONFIG_VAR}={os.environ.get(_CONFIG_VAR)!r}"
        )


class FifoCaptureDevice:
    """An ALSA capture PCM named `name` that reads float32 mono samples at `rate` Hz from a FIFO."""

    def __init__(self, name: str, rate: int) -> None:
        """A device not yet open; `name` must be letters, digits and _."""
        if not name.replace("_", "").isalnum():
            raise ValueError(f"ALSA device name must be letters, digits and _, got {name!r}")
        self.name = name
        self.rate = rate
        self.fd = -1  # the FIFO, open read-write and non-blocking while the device is open
        self._finalizer: weakref.finalize | None = None
        self._registered = False  # our file is in ALSA_CONFIG_PATH

    def open(self) -> None:
        """Create the FIFO and the ALSA device, and make PortAudio list it; closed again on failure."""
        _remove_stale_dirs()
        tmp = Path(tempfile.mkdtemp(prefix=f"{_DIR_PREFIX}{os.getpid()}-"))
        self._finalizer = weakref.finalize(self, shutil.rmtree, tmp, True)
        try:
            fifo = tmp / "mic.fifo"
            os.mkfifo(fifo, 0o600)
            # Read-write never blocks on a FIFO (Linux), and as a writer it lets ALSA's blocking
            # open for reading return at once; non-blocking so the writer never waits on it.
            self.fd = os.open(fifo, os.O_RDWR | os.O_NONBLOCK)
            config = tmp / "asoundrc"
            config.write_text(_PCM_TEMPLATE.format(name=self.name, fifo=fifo, rate=self.rate))
            _register(self.name, config)
            self._registered = True
            _make_visible_to_portaudio(self.name)
        except Exception:
            self.close()
            raise

    def close(self) -> None:
        """Remove the device, close the FIFO and delete the temporary files; idempotent."""
        if self._registered:
            _unregister(self.name)
            self._registered = False
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1
        if self._finalizer is not None:
            self._finalizer()
