"""`.rrd` recordings of a run (`dtxd eval --rerun`, `dtxd collect --rerun`): what `dtxd view` would show.

A `RunRecording` is a tick listener. Each tick becomes the documents the daemon would publish
(`dtxd.wire.tick_documents`) and the view's frames, through the same `Scene`, so
a recording opens in the rerun viewer with the live view's panels (`rerun FILE.rrd`). The
encoding and logging run in a thread of their own: in real time the control thread only queues
the tick (and a tick the thread cannot take in time is dropped and counted, never waited for);
in lockstep, where no deadline is missed, the task waits instead, so the recording is complete.
"""

from __future__ import annotations

import logging
import queue
import threading
from pathlib import Path

from dtxd.config import ViewConfig
from dtxd.control.robot import Observation
from dtxd.control.task import TickRecord
from dtxd.wire import camera_jpeg, tick_documents

log = logging.getLogger(__name__)
BACKLOG = 64  # ticks queued for the recording's thread (about 4 s at 15 Hz)


def rrd_path(arg: str, default: Path, name: str) -> Path:
    """Where `--rerun ARG` writes the recording `name`: ARG if it ends in .rrd, else ARG/<name>.rrd ('': `default`).

    `default` is a folder, or a file ending in .rrd; a path that is a file of another kind is refused.
    """
    path = Path(arg) if arg else default
    if path.suffix != ".rrd":
        if path.exists() and not path.is_dir():
            raise ValueError(f"--rerun {path}: not a folder, nor a file ending in .rrd")
        path = path / f"{name}.rrd"
    if path.is_dir():
        raise ValueError(f"--rerun {path}: is a folder; give a file name ending in .rrd or a folder")
    return path


class RunRecording:
    """A tick listener that writes a run into an .rrd file, with the view's panels; close() finishes the file."""

    def __init__(self, path: Path, name: str, view: ViewConfig | None = None, wait: bool = True) -> None:
        from dtxd.view.scene import Scene, blueprint, open_stream  # rerun only for a run that records

        self.path, self.view, self.wait = Path(path), view or ViewConfig(), wait
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.stream = open_stream(name)
        # The task's clock: in lockstep a run goes by faster than the wall clock.
        self.stream.save(str(self.path), default_blueprint=blueprint(timeline="clock"))
        self.scene = Scene(self.stream)
        self.ticks = self.dropped = self.failed = 0
        self._queue: queue.Queue = queue.Queue(maxsize=BACKLOG)
        self._thread = threading.Thread(target=self._serve, name="rerun-recording", daemon=True)
        self._thread.start()

    def __call__(self, rec: TickRecord, obs: Observation | None) -> None:
        """Queue the tick for the recording's thread: wait for room with `wait`, else drop it."""
        if self.wait:
            self._queue.put((rec, obs))
            return
        try:
            self._queue.put_nowait((rec, obs))
        except queue.Full:
            self.dropped += 1

    def _serve(self) -> None:
        while (item := self._queue.get()) is not None:
            try:
                self._write(*item)
            except Exception:  # a tick it cannot record is not worth stopping the run for
                self.failed += 1
                if self.failed == 1:
                    log.exception("rerun recording %s: a tick could not be written (counting the rest)", self.path)

    def _write(self, rec: TickRecord, obs: Observation | None) -> None:
        docs = tick_documents(rec.as_dict())
        self.scene.at(rec.tick, rec.time, rec.t)
        self.scene.state(docs["state"])
        self.scene.control(docs["control"])
        if "event/hit" in docs:
            self.scene.hit(docs["event/hit"])
        if obs is not None and obs.image is not None:
            self.scene.camera(rec.tick, rec.time, camera_jpeg(obs.image, self.view.width, self.view.quality))
        if obs is not None and obs.mask is not None and obs.flow is not None:
            self.scene.dtxnet(rec.tick, rec.time, obs.mask, obs.flow)
        self.ticks += 1

    def keeps_image(self, record: TickRecord) -> bool:
        """Whether it wants this tick's camera frame: every one (collect's render workers send it back)."""
        return True

    def close(self) -> None:
        """Record what is queued, then write the file's footer: the .rrd is complete after this."""
        self._queue.put(None)
        self._thread.join()
        self.stream.flush()
        self.stream.disconnect()
        if self.dropped or self.failed:
            log.warning("rerun recording %s: %d ticks dropped, %d failed", self.path, self.dropped, self.failed)


class Tee:
    """The dataset recorder and a recording as one recorder, for collect (its camera workers feed both)."""

    def __init__(self, recorder, recording: RunRecording) -> None:
        self.recorder, self.recording = recorder, recording

    def __call__(self, rec: TickRecord, obs: Observation | None) -> None:
        self.recorder(rec, obs)
        self.recording(rec, obs)

    def keeps_image(self, record: TickRecord) -> bool:
        """A frame is sent back if either wants it; the dataset still stores only its own."""
        return self.recorder.keeps_image(record) or self.recording.keeps_image(record)

    def close(self) -> None:
        try:
            self.recorder.close()
        finally:
            self.recording.close()
