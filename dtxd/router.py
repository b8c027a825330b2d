"""`dtxd router`: a Zenoh router for a fleet of daemons, eclipse-zenoh's own router mode.

The daemons join it as its clients (`[zenoh] mode = "client"`, `connect = [its endpoint]`),
and so do the CLI clients of those daemons (they connect to `connect`). The config file, if
given, is zenohd's JSON5 format (the same file serves `zenohd -c FILE`); `--listen`
endpoints replace its `listen/endpoints`. It runs until SIGINT or SIGTERM.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
from collections.abc import Callable, Sequence

import zenoh

from dtxd.transport import BridgeError, ZenohConfigError, check_files, load_file, one_line

DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)


def router_config(listen: Sequence[str] = (), config_file: str | None = None) -> zenoh.Config:
    """The router's zenoh.Config: the file (if any), mode router, and the endpoints.

    Without a file it listens on `listen` (default tcp/127.0.0.1:7447) with multicast scouting
    off; with one, the file's listen endpoints hold unless `listen` gives others, and the file
    says the rest (scouting, TLS, access control).
    """
    conf = load_file(config_file) if config_file else zenoh.Config()
    source = config_file or "the router's settings"
    try:
        conf.insert_json5("mode", '"router"')
        if listen or not config_file or not _listens(conf):
            conf.insert_json5("listen/endpoints", json.dumps(list(listen or DEFAULT_LISTEN)))
        if not config_file:
            conf.insert_json5("scouting/multicast/enabled", "false")
    except zenoh.ZError as exc:
        raise ZenohConfigError(f"zenoh config {source}: {one_line(exc)}") from None
    check_files(conf, source)
    return conf


def _listens(conf: zenoh.Config) -> bool:
    try:
        value = json.loads(conf.get_json("listen/endpoints"))
    except (zenoh.ZError, ValueError, TypeError):
        return False
    if isinstance(value, dict):  # per mode: {"router": [...], "peer": [...]}
        value = value.get("router")
    return bool(value)


def endpoints(conf: zenoh.Config) -> list[str]:
    """The endpoints the config listens on, for the start line."""
    try:
        value = json.loads(conf.get_json("listen/endpoints"))
    except (zenoh.ZError, ValueError, TypeError):
        return []
    if isinstance(value, dict):
        value = value.get("router", [])
    return [str(e) for e in value] if isinstance(value, list) else []


def open_router(conf: zenoh.Config) -> zenoh.Session:
    """The router's session; BridgeError with one line (an endpoint in use, say) when it cannot open."""
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        where = ", ".join(endpoints(conf)) or "-"
        text = str(exc)
        if "in use" in text or "os error 98" in text:
            raise BridgeError(f"{where} is in use: is another router or dtxd running?") from None
        raise BridgeError(f"cannot start the Zenoh router on {where}: {one_line(exc)}") from None


def run(listen: Sequence[str], config_file: str | None, out: Callable[[str], None] | None = None) -> int:
    """Run the router until SIGINT or SIGTERM (exit 0)."""
    out = out or (lambda text: print(text, file=sys.stderr, flush=True))
    conf = router_config(listen, config_file)
    stop = threading.Event()
    caught: list[int] = []

    def on_signal(signum: int, _frame) -> None:
        caught.append(signum)
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        session = open_router(conf)
        try:
            zid = session.info.zid()
            out(f"dtxd router {zid}: listening on {', '.join(endpoints(conf)) or '-'} (Ctrl-C to stop)")
            while not stop.wait(1.0):
                pass
        finally:
            session.close()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    out(f"dtxd router: stopped ({signal.Signals(caught[0]).name})" if caught else "dtxd router: stopped")
    return 0
