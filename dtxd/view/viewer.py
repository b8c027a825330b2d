"""`dtxd view`: a running daemon, local or remote, live in the rerun viewer (or into an .rrd file).

It is a Zenoh client like `dtxd watch` (the same endpoint, `--config` and `--robot`). It
subscribes key by key to `state`, `control`, `event/hit`, `error` and the frames the daemon
publishes for it (`view/camera`: JPEG; `view/dtxnet`: the silhouette and flow), and logs each
into a `Scene`. Where it shows them:
- `--save FILE.rrd`: into the file, headless (what the viewer would have shown);
- a display ($DISPLAY or $WAYLAND_DISPLAY): it spawns the native viewer;
- no display, or `--web`: it serves the web viewer (HTTP `--web-port`, data on `--grpc-port`)
  and prints the address to open.
When the daemon goes (stopped or killed: `dtxd.clients.client.Presence`) it says so and ends
with ClientError (exit 2); while serving the web viewer it keeps serving what it has until
Ctrl-C first.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import sys
import time
import urllib.parse
from collections import deque
from pathlib import Path

import rerun as rr

from dtxd.clients.client import TIMEOUT, ClientError, follow, open_session
from dtxd.config import ZenohConfig
from dtxd.view.scene import Scene, blueprint, open_stream
from dtxd.wire import read_dtxnet

log = logging.getLogger(__name__)
KEYS = ("state", "control", "event/hit", "error", "view/camera", "view/dtxnet")
BACKLOG = 512  # samples held while the viewer catches up; beyond, the oldest go


class Shown:
    """What a view has logged: a count per key since it started."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = dict.fromkeys(KEYS, 0)
        self.bad = 0  # samples it could not read
        self.started = time.monotonic()

    def summary(self) -> str:
        s = time.monotonic() - self.started
        rates = ", ".join(f"{k} {n} ({n / s:.1f}/s)" for k, n in self.counts.items() if n)
        return f"{s:.1f} s: {rates or 'nothing'}" + (f"; {self.bad} unreadable" if self.bad else "")


def view(
    cfg: ZenohConfig,
    robot: str | None,
    save: Path | None = None,
    seconds: float | None = None,
    web: bool = False,
    web_port: int = 9090,
    grpc_port: int = 9876,
    out=None,
) -> Shown:
    """Show the daemon until `seconds` have passed (or Ctrl-C, or it goes); what was shown."""
    out = out or sys.stdout
    if save is not None and save.suffix != ".rrd":
        raise ClientError(f"--save {save}: the recording's file name must end in .rrd")
    with open_session(cfg) as s:
        daemon = follow(s, robot)
        prefix = daemon.prefix
        inbox: deque[tuple[str, bytes, bytes | None]] = deque(maxlen=BACKLOG)

        def keep(key: str):
            def on_sample(smp) -> None:  # on a Zenoh thread: only hand it over
                extra = smp.attachment.to_bytes() if smp.attachment is not None else None
                inbox.append((key, smp.payload.to_bytes(), extra))

            return on_sample

        for key in KEYS:  # key by key: a locked config (ACL) lets a viewer subscribe to no more
            s.declare_subscriber(f"{prefix}/{key}", keep(key))
        stream = open_stream(f"{prefix} live")
        serving, where = _show(stream, save, web, web_port, grpc_port)
        scene, shown = Scene(stream), Shown()
        _greet(s, prefix, stream)
        print(f"viewing {prefix} {where} (Ctrl-C to stop)", file=out, flush=True)
        inbox.clear()  # what came while the viewer started: the view (and --seconds) starts now
        end = time.monotonic() + seconds if seconds else None
        try:
            while end is None or time.monotonic() < end:
                if inbox:
                    daemon.heard()
                    _log(scene, shown, *inbox.popleft())
                    continue
                if daemon.gone():
                    print(f"daemon {prefix} is gone", file=out, flush=True)
                    stream.log("log", rr.TextLog(f"daemon {prefix} is gone", level="ERROR"))
                    if serving:
                        print("still serving the web viewer; Ctrl-C to stop", file=out, flush=True)
                        _wait(end)
                    raise daemon.error()
                time.sleep(0.005)
        finally:
            print(f"shown {shown.summary()}", file=out, flush=True)
            try:
                stream.flush(timeout_sec=10.0)
                if save is not None:
                    stream.disconnect()  # writes the file's footer: the .rrd is complete
            except RuntimeError as exc:  # a viewer closed before the end: what it had, it keeps
                log.warning("rerun: %s", exc)
    return shown


def _show(stream: rr.RecordingStream, save: Path | None, web: bool, web_port: int, grpc_port: int):
    """Attach the stream to a file, the native viewer or the web viewer; (serving the web viewer, where)."""
    layout = blueprint()
    if save is not None:
        save.parent.mkdir(parents=True, exist_ok=True)
        stream.save(str(save), default_blueprint=layout)
        return False, f"into {save}"
    if not web and (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        # The viewer of this environment's rerun-sdk, found beside the interpreter (a venv not on PATH).
        here = Path(sys.executable).with_name("rerun")
        exe = str(here) if here.exists() else shutil.which("rerun")
        if exe is None:
            raise ClientError("no `rerun` viewer executable (pip install rerun-sdk); or use --web or --save")
        try:
            rr.spawn(port=grpc_port, connect=False, executable_path=exe, recording=stream)
        except Exception as exc:  # rerun could not even start it
            log.warning("cannot start the native viewer (%s); serving the web viewer instead", exc)
        else:
            if _listening(grpc_port):
                stream.connect_grpc(f"rerun+http://127.0.0.1:{grpc_port}/proxy", default_blueprint=layout)
                return False, "in the rerun viewer"
            # A display that cannot be opened, or no usable GPU: the viewer exits, the browser will do.
            log.warning("the native viewer did not start (is $DISPLAY reachable?); serving the web viewer instead")
    try:
        uri = stream.serve_grpc(grpc_port=grpc_port, default_blueprint=layout)
        rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=uri)
    except RuntimeError as exc:
        raise ClientError(f"cannot serve the web viewer on ports {web_port} and {grpc_port}: {exc}") from None
    return True, f"in the web viewer: open http://127.0.0.1:{web_port}/?url={urllib.parse.quote(uri, safe='')}"


def _listening(port: int) -> bool:
    """Whether something accepts connections on 127.0.0.1:port."""
    with socket.socket() as s:
        s.settimeout(1.0)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _greet(session, prefix: str, stream: rr.RecordingStream) -> None:
    """The daemon's controller, model and pattern as the first log line (from its status), if it answers."""
    try:
        for reply in session.get(f"{prefix}/status", timeout=TIMEOUT):
            if reply.ok is not None:
                st = json.loads(reply.ok.payload.to_bytes())
                model = (st.get("model") or {}).get("type") or "-"
                text = f"{prefix}: {st.get('controller')} (model {model}), pattern {st.get('pattern')}"
                stream.log("log", rr.TextLog(text + f", mode {st.get('mode')}", level="INFO"))
                return
    except Exception as exc:  # the view works without it (an ACL may deny the query)
        log.debug("no status from %s: %s", prefix, exc)


def _log(scene: Scene, shown: Shown, key: str, payload: bytes, attachment: bytes | None) -> None:
    """One sample into the scene; a payload it cannot read is counted and skipped."""
    try:
        if key == "view/camera":
            meta = json.loads(attachment or b"{}")
            scene.camera(meta["tick"], meta["time"], payload)
        else:
            doc = json.loads(payload)
            if key == "view/dtxnet":
                scene.dtxnet(doc["tick"], doc["time"], *read_dtxnet(doc))
            else:
                {"state": scene.state, "control": scene.control, "event/hit": scene.hit, "error": scene.error}[key](doc)
    except (ValueError, KeyError, TypeError, AttributeError, IndexError) as exc:
        shown.bad += 1
        if shown.bad == 1:
            log.warning("skipped a sample on %s it cannot read (%s); counting the rest", key, exc)
        return
    shown.counts[key] += 1


def _wait(end: float | None) -> None:
    while end is None or time.monotonic() < end:
        time.sleep(0.2)
