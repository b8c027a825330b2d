"""The Zenoh bridge's settings, importable without zenoh (for the config file)."""

from __future__ import annotations

from dataclasses import dataclass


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
