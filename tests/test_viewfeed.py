"""The daemon's feed for `dtxd view`: the control loop never waits on it, its caps hold, and its frames decode."""

from __future__ import annotations

import json
import threading
import time

import cv2
import numpy as np
import pytest

from dtxd.config import ViewConfig
from dtxd.control.robot import Observation
from dtxd.control.task import TickRecord
from dtxd.daemon.viewfeed import CAMERA, DTXNET, ViewFeed
from dtxd.wire import FLOW_STEP, camera_jpeg, dtxnet_doc, read_dtxnet, unpack
from tests.support.loopback import wait_for

RNG = np.random.default_rng(0)
IMAGE = RNG.integers(0, 255, (480, 640, 3), dtype=np.uint8)
MASK = (RNG.random((64, 64)) > 0.8).astype(np.uint8)
FLOW = RNG.normal(0, 0.5, (2, 64, 64)).astype(np.float32)


class FakeBridge:
    """The bridge's publishing side: it keeps what is sent, and can be slow or have no subscribers."""

    def __init__(self, delay: float = 0.0, subscribed: bool = True) -> None:
        self.delay, self.anyone = delay, subscribed
        self.sent: list[tuple[str, object]] = []
        self.lock = threading.Lock()

    def publish(self, name: str, doc: dict) -> None:
        with self.lock:
            self.sent.append((name, json.loads(json.dumps(doc))))

    def publish_bytes(self, name: str, payload: bytes, attachment: bytes) -> None:
        time.sleep(self.delay)  # the slow link under test
        with self.lock:
            self.sent.append((name, (payload, json.loads(attachment))))

    def subscribed(self, name: str) -> bool:
        return self.anyone

    def on(self, name: str) -> list:
        with self.lock:
            return [x for n, x in self.sent if n == name]


def _tick(k: int) -> tuple[TickRecord, Observation]:
    z = np.zeros(2)
    rec = TickRecord(
        k, k / 15, time.time(), "run", "", [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], 0.0, 0.0, False,
        [0.0] * 8, [0.0] * 8, 0.0, 1.0, 50.0, 10.0, 0, 0.0,
    )  # fmt: skip
    obs = Observation(k / 15, z, z, z, k / 15, MASK, FLOW, k / 15 - 0.03, IMAGE, 0.0, 0.0, 0.0, 0)
    return rec, obs


def test_a_slow_viewer_never_holds_up_the_control_loop() -> None:
    bridge = FakeBridge(delay=0.2)  # a link that takes 200 ms a frame
    with ViewFeed(bridge, ViewConfig(rate=30)) as feed:
        took = []
        for k in range(30):
            rec, obs = _tick(k)
            started = time.perf_counter()
            feed(rec, obs)
            took.append(time.perf_counter() - started)
            time.sleep(1 / 30)  # the ticks' pace, 30 Hz
        # The listener only fills a slot; never does it wait on the link (a preempted call on a busy
        # machine may take a few ms, one that waited would take the link's 200 ms).
        assert np.median(took) < 0.005 and max(took) < 0.2 / 10, took
        assert feed.dropped > 10  # the frames the slow link could not take were dropped, newest kept
    assert 1 <= len(bridge.on(CAMERA)) <= 8


def test_the_rate_cap_holds_at_the_rate_asked() -> None:
    bridge = FakeBridge()
    with ViewFeed(bridge, ViewConfig(rate=5)) as feed:
        for k in range(30):  # 2 s of 15 Hz ticks
            feed(*_tick(k))
            time.sleep(1 / 15)  # the ticks' pace, 15 Hz
        assert wait_for(lambda: len(bridge.on(DTXNET)) == feed.published)
    assert 9 <= len(bridge.on(CAMERA)) <= 12  # 5 Hz for 2 s, and the first comes at once


def test_nothing_is_encoded_or_sent_while_no_one_subscribes() -> None:
    bridge = FakeBridge(subscribed=False)
    with ViewFeed(bridge, ViewConfig(rate=15)) as feed:
        for k in range(5):
            feed(*_tick(k))
        time.sleep(0.2)  # three ticks' time in which nothing may be sent: a duration, not a wait
    assert bridge.sent == [] and feed.published == 0


def test_rate_zero_publishes_nothing_and_starts_no_thread() -> None:
    bridge = FakeBridge()
    with ViewFeed(bridge, ViewConfig(rate=0)) as feed:
        feed(*_tick(0))
        assert not feed._thread.is_alive()
    assert bridge.sent == []


def test_the_frames_decode_to_what_dtxnet_saw() -> None:
    bridge = FakeBridge()
    with ViewFeed(bridge, ViewConfig(rate=15, width=320, quality=70)) as feed:
        feed(*_tick(3))
        assert wait_for(lambda: len(bridge.sent) == 2)
    (jpeg, meta), (doc,) = bridge.on(CAMERA)[0], bridge.on(DTXNET)
    assert meta["v"] == 1 and meta["tick"] == 3 and meta["frame_age_ms"] == pytest.approx(30, abs=1)
    frame = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert frame.shape == (240, 320, 3) and len(jpeg) < 60_000
    mask, flow = read_dtxnet(doc)
    np.testing.assert_array_equal(mask, MASK)
    np.testing.assert_allclose(flow, np.clip(FLOW, -127 * FLOW_STEP, 127 * FLOW_STEP), atol=FLOW_STEP / 2 + 1e-6)
    assert len(json.dumps(doc)) < 12_000


def test_a_document_that_is_not_a_packed_array_is_refused_with_its_reason() -> None:
    with pytest.raises(ValueError, match="not a packed array"):
        unpack({"dtype": "uint8", "shape": [2], "zlib": "not base64!"})
    doc = dtxnet_doc(0, 0.0, MASK, FLOW)
    doc["mask"]["shape"] = [65, 64]
    with pytest.raises(ValueError, match="does not hold uint8"):
        read_dtxnet(doc)
    with pytest.raises(ValueError, match="RGB frame"):
        camera_jpeg(MASK, 320, 70)


def test_bad_view_settings_are_named() -> None:
    with pytest.raises(ValueError, match=r"view\.width"):
        ViewConfig(width=8)
    with pytest.raises(ValueError, match=r"view\.quality"):
        ViewConfig(quality=0)
