"""The Zenoh bridge: telemetry out, drum targets and commands in, on dtxd/<robot>/...

Keys (payloads are JSON with "v": 1, documented in the README):
    state, control, event/hit, error       published
    status                                 queryable
    cmd/target, cmd/pattern, cmd/estop     subscriber (put) and queryable (get, with a reply)
    alive                                  liveliness token

Zenoh calls its callbacks on its own threads; they only hand the sample or query to the
asyncio loop, which validates, acts and replies. A bad command never raises out of here.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from dtxd.commands import SCHEMA, CommandError

log = logging.getLogger(__name__)
COMMANDS = ("cmd/target", "cmd/pattern", "cmd/estop")
TELEMETRY = ("state", "control", "event/hit", "error")


@dataclass(frozen=True)
class ZenohConfig:
    """The daemon's Zenoh session (and, in client mode, the CLI's)."""

    mode: str = "peer"  # peer: no router needed
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)  # loopback only; a peer's default is every interface
    connect: tuple[str, ...] = ()  # routers or peers to join
    multicast_scouting: bool = False  # off: nothing is announced on the network
    config_file: str = ""  # a Zenoh JSON5 file (TLS, user/password, access control); keys above override it

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"zenoh mode must be peer, client or router, got {self.mode!r}")


def session_config(cfg: ZenohConfig, client: bool = False) -> zenoh.Config:
    """A zenoh.Config: the file (if any), then our keys. `client` makes the CLI's side of it."""
    conf = zenoh.Config.from_file(cfg.config_file) if cfg.config_file else zenoh.Config()
    if client:
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect or cfg.listen)))
    else:
        conf.insert_json5("mode", json.dumps(cfg.mode))
        conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
        if cfg.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    conf.insert_json5("scouting/gossip/enabled", "false")
    return conf


def dumps(doc: dict) -> str:
    """A payload: the document with the schema version first."""
    return json.dumps({"v": SCHEMA, **doc}, separators=(",", ":"))


class Bridge:
    """One Zenoh session and every key of one robot."""

    def __init__(
        self,
        cfg: ZenohConfig,
        robot: str,
        loop: asyncio.AbstractEventLoop,
        handlers: dict[str, Callable[[bytes], dict]],
        status: Callable[[], dict],
    ) -> None:
        self.prefix = f"dtxd/{robot}"
        self._cfg, self._loop, self._handlers, self._status = cfg, loop, handlers, status
        self._session: zenoh.Session | None = None
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._decls: list[object] = []
        self.rejected = 0  # bad commands, by put or get
        self.accepted = 0

    def open(self) -> None:
        s = self._session = zenoh.open(session_config(self._cfg))
        for name in TELEMETRY:
            key = f"{self.prefix}/{name}"
            self._pubs[name] = s.declare_publisher(key, encoding=zenoh.Encoding.APPLICATION_JSON)
        for name in COMMANDS:
            key = f"{self.prefix}/{name}"
            self._decls.append(s.declare_subscriber(key, self._from_zenoh(name, query=False)))
            self._decls.append(s.declare_queryable(key, self._from_zenoh(name, query=True), complete=True))
        status = self._from_zenoh("status", query=True)
        self._decls.append(s.declare_queryable(f"{self.prefix}/status", status, complete=True))
        self._decls.append(s.liveliness().declare_token(f"{self.prefix}/alive"))
        log.info("zenoh: %s on %s", self._cfg.mode, ", ".join(self._cfg.listen) or "-")

    def close(self) -> None:
        if self._session is not None:
            self._session.close()
            self._session = None

    def publish(self, name: str, doc: dict) -> None:
        if name in self._pubs:
            self._pubs[name].put(dumps(doc))

    def _from_zenoh(self, name: str, query: bool) -> Callable:
        def callback(item: zenoh.Sample | zenoh.Query) -> None:  # on a Zenoh thread
            payload = item.payload.to_bytes() if item.payload is not None else b""
            self._loop.call_soon_threadsafe(self._handle, name, payload, item if query else None)

        return callback

    def _handle(self, name: str, payload: bytes, query: zenoh.Query | None) -> None:
        try:
            if name == "status":
                reply = self._status()
            else:
                reply = self._handlers[name](payload)
                self.accepted += 1
            if query is not None:
                query.reply(query.key_expr, dumps({"ok": True, **reply}))
        except CommandError as exc:
            self.rejected += 1
            doc = {"ok": False, "key": f"{self.prefix}/{name}", "error": str(exc), "time": time.time()}
            if query is not None:
                query.reply_err(dumps(doc))
            else:
                log.warning("dropped a bad put on %s: %s", doc["key"], exc)
                self.publish("error", doc)
        except Exception:  # never let a command take the daemon down
            self.rejected += 1
            log.exception("command on %s failed", name)
            if query is not None:
                query.reply_err(dumps({"ok": False, "error": "internal error, see the daemon's log"}))
        finally:
            if query is not None:
                query.drop()
