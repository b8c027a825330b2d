"""The view in rerun: which entity each panel shows, fed document by document, and the layout.

`dtxd view` feeds a `Scene` the daemon's Zenoh documents (`state`, `control`, `event/hit`,
`error`, `view/camera`, `view/dtxnet`); the `.rrd` recordings of `dtxd eval` and `dtxd collect`
feed it the same documents made from their tick records, so a recording looks like the live view.

Entities (timelines `tick` and `time`, UNIX s; recordings add `clock`, the task's clock):
    camera                          the camera frame (JPEG)
    dtxnet/silhouette, dtxnet/flow  DTXNET's 64x64 input: the mask, and the flow colour-coded
    joints/{angle,velocity,torque,command}/<motor>   rad, rad/s, N m, N m sent
    o/target, o/predicted, o/measured, o/hits        the task state per tick, hits as points
    plan/target, plan/predicted     the whole horizon of this tick, o(1..T_control), as bars
    sound/band_peak                 v
    timing/{compute_ms,slack_ms,sensor_to_command_ms,overruns}
    mode                            run, safe, estop, error (a state lane)
    log                             mode changes with their reason, hits and errors
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

APP = "dtxd"
MOTORS = ("shoulder", "elbow")
COLOURS = {"target": (230, 159, 0), "predicted": (86, 180, 233), "measured": (0, 158, 115), "hits": (213, 94, 0)}
TIMING = ("compute_ms", "slack_ms", "sensor_to_command_ms")
MODES = {"run": (0, 158, 115), "safe": (240, 228, 66), "estop": (213, 94, 0), "error": (204, 121, 167)}
WINDOW = 10.0  # s of history the time series show around the cursor


def motor_names(n: int) -> tuple[str, ...]:
    """Names of n motors: shoulder and elbow for the arm."""
    return MOTORS[:n] if n <= len(MOTORS) else tuple(f"motor{i}" for i in range(n))


def _num(x: object) -> float:
    """A payload number as a float; None (JSON's no value) is NaN."""
    return math.nan if x is None else float(x)


def flow_colour(flow: np.ndarray) -> np.ndarray:
    """Flow (2 x H x W, flow_scale units) as RGB: hue is the direction, brightness the speed (full at 1 unit)."""
    fx, fy = np.nan_to_num(flow[0]), np.nan_to_num(flow[1])
    hsv = np.empty((*fx.shape, 3), np.uint8)
    hsv[..., 0] = ((np.arctan2(fy, fx) + np.pi) * (90 / np.pi)).astype(np.uint8) % 180  # OpenCV hue is 0..179
    hsv[..., 1] = 255
    hsv[..., 2] = np.clip(np.hypot(fx, fy) * 255, 0, 255).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


class Scene:
    """One rerun recording stream, fed the daemon's documents."""

    def __init__(self, stream: rr.RecordingStream) -> None:
        self.rr = stream
        self._previous: dict | None = None  # the last control document: its horizon's first step is this tick's
        self._mode: str | None = None
        self._style()

    def _style(self) -> None:
        log = self.rr.log
        for name in ("target", "predicted", "measured"):
            log(f"o/{name}", rr.SeriesLines(colors=[COLOURS[name]], names=[name], widths=[2.0]), static=True)
        log("o/hits", rr.SeriesPoints(colors=[COLOURS["hits"]], names=["hit"], markers=["diamond"]), static=True)
        for quantity in ("angle", "velocity", "torque", "command"):
            for name, colour in zip(MOTORS, ((0, 114, 178), (230, 159, 0)), strict=True):
                log(f"joints/{quantity}/{name}", rr.SeriesLines(colors=[colour], names=[name]), static=True)
        log("mode", rr.StateConfiguration(values=list(MODES), colors=list(MODES.values())), static=True)

    def at(self, tick: int, time: float, clock: float | None = None) -> None:
        """Put what follows at this tick: UNIX `time`, and `clock` (the task's) for recordings."""
        self.rr.set_time("tick", sequence=int(tick))
        self.rr.set_time("time", timestamp=float(time))
        if clock is not None:
            self.rr.set_time("clock", duration=float(clock))

    def _scalar(self, path: str, value: object) -> None:
        v = _num(value)
        if math.isfinite(v):
            self.rr.log(path, rr.Scalars(v))

    def _motors(self, quantity: str, values: list | None) -> None:
        for name, v in zip(motor_names(len(values or [])), values or [], strict=True):
            self._scalar(f"joints/{quantity}/{name}", v)

    def state(self, doc: dict) -> None:
        """A `state` document: the joints and the band peak."""
        self.at(doc["tick"], doc["time"])
        for quantity in ("angle", "velocity", "torque"):
            self._motors(quantity, doc.get(quantity))
        self._scalar("sound/band_peak", doc.get("band_peak"))

    def control(self, doc: dict) -> None:
        """A `control` document: target, predicted and measured o, the horizon, the command, timing, mode."""
        self.at(doc["tick"], doc["time"])
        prev, self._previous = self._previous, doc
        if prev is not None and prev["tick"] == doc["tick"] - 1:  # what the tick before asked and expected of this one
            self._scalar("o/target", (prev.get("target") or [None])[0])
            self._scalar("o/predicted", (prev.get("predicted") or [None])[0])
        self._scalar("o/measured", doc.get("measured"))
        for name in ("target", "predicted"):
            horizon = [_num(x) for x in doc.get(name) or []]
            if horizon:
                steps = np.arange(1, len(horizon) + 1, dtype=float)
                self.rr.log(f"plan/{name}", rr.BarChart(np.nan_to_num(horizon), abscissa=steps, color=COLOURS[name]))
            else:  # nothing planned this tick (outside run): no stale plan on show
                self.rr.log(f"plan/{name}", rr.Clear(recursive=False))
        self._motors("command", doc.get("command"))
        for key in TIMING:
            self._scalar(f"timing/{key}", doc.get(key))
        self._scalar("timing/overruns", doc.get("overruns"))
        mode, reason = str(doc.get("mode", "")), str(doc.get("reason") or "")
        if mode != self._mode:  # not on each new reason: a stale frame's reason has its age in it
            self._mode = mode
            self.rr.log("mode", rr.StateChange(state=[mode]))
            level = "INFO" if mode == "run" else "WARN"
            self.rr.log("log", rr.TextLog(f"mode {mode}" + (f": {reason}" if reason else ""), level=level))

    def hit(self, doc: dict) -> None:
        """An `event/hit` document: a point on the o plot and a log line."""
        self.at(doc["tick"], doc["time"])
        self._scalar("o/hits", doc.get("volume"))
        self.rr.log("log", rr.TextLog(f"hit, volume {_num(doc.get('volume')):.2f}", level="INFO"))

    def error(self, doc: dict) -> None:
        """An `error` document, as a log line at the time it came."""
        self.rr.set_time("time", timestamp=_num(doc.get("time")))
        where = doc.get("key") or doc.get("source") or ""
        self.rr.log("log", rr.TextLog(f"{where}: {doc.get('error')}", level="ERROR"))

    def camera(self, tick: int, time: float, jpeg: bytes) -> None:
        """A camera frame, JPEG as published (rerun decodes it)."""
        self.at(tick, time)
        self.rr.log("camera", rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))

    def dtxnet(self, tick: int, time: float, mask: np.ndarray, flow: np.ndarray) -> None:
        """DTXNET's image input: the silhouette (0/1) and its flow."""
        self.at(tick, time)
        self.rr.log("dtxnet/silhouette", rr.Image(np.asarray(mask, np.uint8) * 255))
        self.rr.log("dtxnet/flow", rr.Image(flow_colour(flow)))


def blueprint(timeline: str = "time") -> rrb.Blueprint:
    """The layout: images on the left, o and the plan in the middle, joints, mode and timing on the right.

    The time series show the last WINDOW seconds of `timeline` before the cursor.
    """
    recent = rrb.VisibleTimeRange(
        timeline,
        start=rrb.TimeRangeBoundary.cursor_relative(seconds=-WINDOW),
        end=rrb.TimeRangeBoundary.cursor_relative(),
    )

    def series(origin: str, name: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(origin=origin, name=name, time_ranges=recent)

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin="camera", name="camera"),
                rrb.Horizontal(
                    rrb.Spatial2DView(origin="dtxnet/silhouette", name="silhouette (DTXNET, 64x64)"),
                    rrb.Spatial2DView(origin="dtxnet/flow", name="flow (hue: direction)"),
                ),
                rrb.TextLogView(origin="log", name="mode, hits, errors"),
                row_shares=[3, 2, 2],
            ),
            rrb.Vertical(
                series("o", "task state o: target, predicted, measured, hits"),
                rrb.BarChartView(origin="plan", name="this tick's plan: o over the horizon"),
                series("joints/angle", "joint angle (rad)"),
                series("joints/velocity", "joint velocity (rad/s)"),
            ),
            rrb.Vertical(
                rrb.StateTimelineView(origin="mode", name="mode", time_ranges=recent),
                series("joints/torque", "measured torque (N m)"),
                series("joints/command", "command sent (N m)"),
                series("timing", "timing (ms) and overruns"),
                row_shares=[1, 2, 2, 2],
            ),
            column_shares=[3, 3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed"),  # the play bar stays; the streams' panel opens with a click
    )


def open_stream(name: str, recording_id: str | None = None) -> rr.RecordingStream:
    """A new recording stream of the application `dtxd`, named `name`."""
    import uuid

    stream = rr.RecordingStream(APP, recording_id=recording_id or str(uuid.uuid4()))
    stream.send_recording_name(name)
    return stream
