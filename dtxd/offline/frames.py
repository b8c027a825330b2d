"""The camera of a lockstep collection, rendered in worker processes behind the control task.

Babbling never looks at the image, so a lockstep collection need not wait for it. At each tick
the world's pose (every geom's position and orientation) goes to a worker process that renders
the D435 view and takes its silhouette and flow, and the recorder
gets each tick once its frame is back, in order. The frames are those the loop itself would
render (tests/test_frames.py compares them bit for bit). Rendering and perception are four
fifths of a lockstep tick: `[collect] camera_workers` processes (two by default) share them
with the physics, on two cores 1.6x as fast as rendering in the loop.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import multiprocessing
import os
import queue
import signal
import threading
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING

import numpy as np

from dtxd.perception.image import ImageConfig, ImagePipeline

if TYPE_CHECKING:  # the workers import this module: without the control task's torch, 2 s each
    from dtxd.control.recorder import Recorder
    from dtxd.control.robot import Observation
    from dtxd.control.task import TickRecord

log = logging.getLogger(__name__)

BLOCK = 16  # consecutive ticks per worker: each block costs one extra render, of the tick before it
AHEAD = 64  # ticks the recorder may lag the control task (two blocks per worker): bounds memory and the end


def _serve(conn: Connection, params, background: np.ndarray, image: ImageConfig) -> None:
    """A worker process: (pose, keep_image, pose of the tick before or None) in, (mask, flow, frame) out.

    The pose of the tick before comes with the first tick of each block, to take the flow from;
    the frame is None unless asked for. A thread takes the requests off the pipe as they come, so
    that the collection never waits to send one while this worker waits to send a result.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is for the collection, which drains and closes
    # The workers are the parallelism: llvmpipe rasterises in the worker's own thread (0 threads),
    # the same pixels as with threads of its own, without handing each frame over to one.
    os.environ.setdefault("LP_NUM_THREADS", "0")
    from dtxd.sim.world import World

    requests: queue.SimpleQueue = queue.SimpleQueue()
    threading.Thread(target=_take_requests, args=(conn, requests), daemon=True).start()
    world, pipeline = World(params), ImagePipeline(background, image)
    try:
        while (request := requests.get()) is not None:
            pose, keep_image, before = request
            if before is not None:
                pipeline.track(pipeline.silhouette(world.render_pose(before)))
            frame = world.render_pose(pose)
            mask, flow = pipeline.track(pipeline.silhouette(frame))
            conn.send((mask, flow, frame.copy() if keep_image else None))
    finally:
        world.close()


def _take_requests(conn: Connection, requests: queue.SimpleQueue) -> None:
    try:
        while True:
            requests.put(conn.recv())
    except (EOFError, OSError):  # the collection closed its end: finish what was asked, then stop
        requests.put(None)


class DeferredCamera:
    """A tick listener: renders each tick's frame in a worker, then hands the tick to the recorder in order.

    Blocks of `BLOCK` ticks go to the workers in turn, each over its own pipe, so the results come
    back in order and each worker takes the flow within its blocks. Only the
    ticks whose raw frame the recorder keeps bring it back; the others bring back the 64x64 mask
    alone. `close()` waits for every frame, closes the recorder and raises if a worker failed, so
    a collection never ends with frames silently missing.
    """

    def __init__(self, world, background: np.ndarray, image: ImageConfig, recorder: Recorder, processes: int) -> None:
        self.world, self.recorder = world, recorder
        spawn = multiprocessing.get_context("spawn")  # no forked GL context or driver threads
        self._conns: list[Connection] = []
        self._workers = []
        for _ in range(processes):
            mine, theirs = spawn.Pipe()
            worker = spawn.Process(target=_serve, args=(theirs, world.params, background, image), daemon=True)
            worker.start()
            theirs.close()
            self._conns.append(mine)
            self._workers.append(worker)
        self._sent = 0
        self._before: np.ndarray | None = None  # the pose of the tick sent last
        self._pending: collections.deque[tuple[TickRecord, Observation | None, Connection | None]] = collections.deque()
        self.failure: BaseException | None = None

    def __call__(self, record: TickRecord, obs: Observation | None) -> None:
        conn = None
        if obs is not None and self.failure is None:
            block, first = divmod(self._sent, BLOCK)
            conn = self._conns[block % len(self._conns)]
            pose = self.world.pose()
            try:
                conn.send((pose, self.recorder.keeps_image(record), self._before if first == 0 else None))
            except OSError as exc:
                self._fail(record, exc)
            self._sent, self._before = self._sent + 1, pose
        self._pending.append((record, obs, conn))
        while self._pending and (len(self._pending) > AHEAD or _ready(self._pending[0][2])):
            self._deliver()

    def _deliver(self) -> None:
        record, obs, conn = self._pending.popleft()
        if conn is not None and self.failure is None:
            try:
                mask, flow, image = conn.recv()
            except (EOFError, OSError) as exc:
                self._fail(record, exc)
            else:
                obs = dataclasses.replace(obs, mask=mask, flow=flow, image=image)
        self.recorder(record, obs if self.failure is None else None)

    def _fail(self, record: TickRecord, exc: BaseException) -> None:
        self.failure = exc
        log.error("camera worker failed at tick %d: %r", record.tick, exc)

    def close(self) -> None:
        """Hand over every tick still waiting for its frame, stop the workers and close the recorder."""
        try:
            while self._pending:
                self._deliver()
        finally:
            for conn in self._conns:
                conn.close()  # the worker's recv ends: it closes its world and exits
            for worker in self._workers:
                worker.join(timeout=10)
                if worker.is_alive():
                    worker.kill()
            self.recorder.close()
        if self.failure is not None:
            raise RuntimeError(f"a camera render worker failed: {self.failure!r}") from self.failure


def _ready(conn: Connection | None) -> bool:
    try:
        return conn is None or conn.poll()
    except OSError:  # a closed pipe: deliver now, and the recv says why
        return True
