"""The camera twin across a process boundary: frames over a Unix socket into a software D435.

A librealsense `software_device` lives in the process that made it, so a stand-alone twin
(`sim.robot`) cannot hand its camera to a daemon in another process. Instead the twin serves
its rendered frames on a Unix socket (`FrameServer`), and the daemon hosts the software device
(`RemoteCamera`), fed with exactly those frames, numbers and timestamps. The D435 driver opens
that device as it opens a plugged-in camera; nothing else crosses over: no background, no
calibration. A daemon names the socket as the camera's address, `[d435] serial = "twin:PATH"`.

Wire format: on connecting, the server sends one JSON line (width, height, fps, fovy); then
each frame is a header (`<dq`: timestamp in s, frame number) and height x width x 3 bytes of
RGB. A client that falls behind loses the oldest frames, as a USB camera does, and the driver
sees the gap in the frame numbers.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import socket
import struct
import threading
from collections import deque
from pathlib import Path

import numpy as np

from dtxd.sim.params import CameraParams

log = logging.getLogger(__name__)

PREFIX = "twin:"  # a D435 serial that names a twin camera's socket instead
HEADER = struct.Struct("<dq")  # timestamp (s), frame number
BACKLOG = 2  # frames queued for one client before the oldest is dropped


def socket_of(serial: str | None) -> Path | None:
    """The socket path a `[d435] serial` of the form `twin:PATH` names; None for a real camera's serial."""
    if serial is None or not serial.startswith(PREFIX):
        return None
    return Path(serial[len(PREFIX) :])


class _Client:
    """One connected reader: its own sender thread, so a slow reader never stalls the world."""

    def __init__(self, conn: socket.socket, hello: bytes) -> None:
        self.conn = conn
        self.frames: deque[bytes] = deque(maxlen=BACKLOG)
        self.cond = threading.Condition()
        self.open = True
        conn.sendall(hello)
        threading.Thread(target=self._send, name="rs-link send", daemon=True).start()

    def offer(self, frame: bytes) -> None:
        with self.cond:
            self.frames.append(frame)
            self.cond.notify()

    def _send(self) -> None:
        try:
            while True:
                with self.cond:
                    self.cond.wait_for(lambda: self.frames or not self.open)
                    if not self.open:
                        return
                    frame = self.frames.popleft()
                self.conn.sendall(frame)
        except OSError:
            pass  # the reader went away: it is dropped at the next push
        finally:
            self.close()

    def close(self) -> None:
        with self.cond:
            self.open = False
            self.cond.notify()
        with contextlib.suppress(OSError):
            self.conn.close()


class FrameServer:
    """Serves pushed RGB frames to every process connected to a Unix socket at `path`."""

    def __init__(self, path: Path, camera: CameraParams | None = None, fps: int = 30) -> None:
        self.path, self.camera, self.fps = Path(path), camera or CameraParams(), fps
        self.path.unlink(missing_ok=True)
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.bind(str(self.path))
        self._sock.listen()
        self._hello = (json.dumps(dataclasses.asdict(self.camera) | {"fps": fps}) + "\n").encode()
        self._clients: list[_Client] = []
        self._lock = threading.Lock()
        self.next_frame_number = 0
        self.pushed = 0
        threading.Thread(target=self._accept, name="rs-link accept", daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._sock.accept()
            except OSError:
                return  # closed
            with self._lock:
                self._clients.append(_Client(conn, self._hello))

    def push(self, image: np.ndarray, timestamp_s: float) -> int:
        """Send one HxWx3 uint8 frame taken at `timestamp_s` to every reader; returns its frame number."""
        number = self.next_frame_number
        frame = HEADER.pack(timestamp_s, number) + np.ascontiguousarray(image, dtype=np.uint8).tobytes()
        with self._lock:
            self._clients = [c for c in self._clients if c.open]
            for c in self._clients:
                c.offer(frame)
        self.next_frame_number += 1
        self.pushed += 1
        return number

    def close(self) -> None:
        """Stop serving and disconnect every reader; idempotent."""
        with contextlib.suppress(OSError):
            self._sock.close()
        with self._lock:
            for c in self._clients:
                c.close()
            self._clients = []
        self.path.unlink(missing_ok=True)


def _read_exactly(f, n: int) -> bytes | None:
    """n bytes from the stream, or None at its end."""
    data = f.read(n)
    return data if data is not None and len(data) == n else None


class RemoteCamera:
    """A software D435 in this process, fed with the frames a `FrameServer` serves at `path`."""

    def __init__(self, path: Path, timeout: float = 5.0) -> None:
        from dtxd.sim.rs_twin import RealSenseTwin  # pyrealsense2: only where a twin camera is opened

        self.path = Path(path)
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            self._sock.settimeout(timeout)
            self._sock.connect(str(self.path))
            self._stream = self._sock.makefile("rb")
            hello = json.loads(self._stream.readline() or b"null")
            self._sock.settimeout(None)
            fps = int(hello.pop("fps"))
            camera = CameraParams(**{k: tuple(v) if isinstance(v, list) else v for k, v in hello.items()})
        except (OSError, ValueError, TypeError, KeyError, AttributeError) as exc:
            self._sock.close()
            raise ConnectionError(f"no twin camera answers at {self.path}: {exc}") from None
        self.twin = RealSenseTwin(camera, fps=fps, serial=f"{PREFIX}{self.path}")
        self.device = self.twin.device
        self._frame_bytes = camera.height * camera.width * 3
        self._thread = threading.Thread(target=self._receive, name="rs-link receive", daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        cam = self.twin.camera
        try:
            while (header := _read_exactly(self._stream, HEADER.size)) is not None:
                pixels = _read_exactly(self._stream, self._frame_bytes)
                if pixels is None:
                    break
                timestamp, number = HEADER.unpack(header)
                image = np.frombuffer(pixels, np.uint8).reshape(cam.height, cam.width, 3)
                self.twin.push(image, timestamp, number)
        except (OSError, ValueError):
            pass
        log.info("twin camera at %s: the stream ended", self.path)  # the driver then sees stale frames

    def close(self) -> None:
        """Disconnect; the software device gets no more frames."""
        with contextlib.suppress(OSError):
            self._sock.shutdown(socket.SHUT_RDWR)
        self._sock.close()
        self._thread.join(timeout=2.0)

    def __enter__(self) -> RemoteCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
