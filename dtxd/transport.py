"""The Zenoh session of the daemon and of its clients: the zenoh.Config that the [zenoh] section makes."""

from __future__ import annotations

import json
import re
from pathlib import Path

import zenoh

from dtxd.config import ZenohConfig

# Config keys that name files, which Zenoh reads at open (and panics or fails on, without the path).
FILE_KEYS = {
    "transport/auth/usrpwd/dictionary_file": "user file",
    "transport/auth/pubkey/public_key_file": "public key file",
    "transport/auth/pubkey/private_key_file": "private key file",
    "transport/auth/pubkey/known_keys_file": "known keys file",
    "transport/link/tls/root_ca_certificate": "TLS root CA certificate",
    "transport/link/tls/listen_private_key": "TLS listen private key",
    "transport/link/tls/listen_certificate": "TLS listen certificate",
    "transport/link/tls/connect_private_key": "TLS connect private key",
    "transport/link/tls/connect_certificate": "TLS connect certificate",
}


class BridgeError(RuntimeError):
    """The Zenoh session cannot be set up (an endpoint in use, a bad config); the message is one line."""


class ZenohConfigError(BridgeError, ValueError):
    """A Zenoh config file, or a file it names, that is missing, unreadable or malformed."""


def one_line(exc: BaseException | str) -> str:
    """A Zenoh error (or its text) in one line: without the Rust source locations
    (`... at /root/.cargo/.../orchestrator.rs:447.`), a JSON5 error as line and column."""
    text = re.sub(r"\s*\bat \S+\.rs:\d+(:\d+)?\.?", "", str(exc))
    if m := re.search(r'msg: "(.*?)", location: Some\(Location \{ line: (\d+), column: (\d+)', text):
        return f"line {m[2]}, column {m[3]}: {m[1]}"
    if (m := re.search(r"-->\s*(\d+):(\d+)", text)) and (msg := re.search(r"=\s*(.+)", text)):
        return f"line {m[1]}, column {m[2]}: {msg[1].strip()}"
    return " ".join(text.split()) or (type(exc).__name__ if isinstance(exc, BaseException) else "")


def load_file(path: str) -> zenoh.Config:
    """A Zenoh JSON5 config file (zenohd's format); ZenohConfigError (one line) when missing or malformed."""
    if not Path(path).is_file():
        raise ZenohConfigError(f"zenoh config file {path} does not exist")
    try:
        return zenoh.Config.from_file(path)
    except zenoh.ZError as exc:
        raise ZenohConfigError(f"zenoh config file {path} is not valid: {one_line(exc)}") from None


def check_files(conf: zenoh.Config, source: str) -> None:
    """Every file the config names can be read; else one line naming it (Zenoh's own error does not)."""
    for key, what in FILE_KEYS.items():
        try:
            path = json.loads(conf.get_json(key))  # the value as JSON text
        except (zenoh.ZError, ValueError, TypeError):
            continue
        if not isinstance(path, str) or not path:
            continue
        try:
            Path(path).open("rb").close()
        except OSError as exc:
            raise ZenohConfigError(f"zenoh {what} {path} ({key} in {source}): {exc.strerror}") from None


def _endpoints(conf: zenoh.Config, key: str) -> list:
    try:
        value = json.loads(conf.get_json(key))
    except (zenoh.ZError, ValueError, TypeError):
        return []
    return value if isinstance(value, list) else []


def session_config(cfg: ZenohConfig, client: bool = False) -> zenoh.Config:
    """A zenoh.Config: the file (if any), then our keys. `client` makes the CLI's side of it.

    The daemon in mode "client" (a router's client, `connect` naming the router) listens on
    nothing; the CLI's side connects to `connect`, or to `listen` where that is empty.

    A config file that is missing or malformed, or that names a file (users, keys, certificates)
    that cannot be read, raises ZenohConfigError with one line naming the file.
    """
    conf = load_file(cfg.config_file) if cfg.config_file else zenoh.Config()
    source = cfg.config_file or "the [zenoh] config"
    try:
        if client:
            conf.insert_json5("mode", '"client"')
            conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect or cfg.listen)))
        else:
            conf.insert_json5("mode", json.dumps(cfg.mode))
            # A Zenoh client listens on what it is given (checked with 1.10): a daemon that is a
            # router's client listens on nothing, whatever `listen` (or its default) says.
            listen = [] if cfg.mode == "client" else list(cfg.listen)
            conf.insert_json5("listen/endpoints", json.dumps(listen))
            if cfg.connect:
                conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
            elif cfg.mode == "client" and not _endpoints(conf, "connect/endpoints"):
                raise ZenohConfigError(f'zenoh mode "client" needs connect = [...] (a router\'s endpoints) in {source}')
        conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
        conf.insert_json5("scouting/gossip/enabled", "false")
    except zenoh.ZError as exc:
        raise ZenohConfigError(f"zenoh config {source}: {one_line(exc)}") from None
    check_files(conf, source)
    return conf
