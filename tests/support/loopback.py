"""Helpers of the Zenoh tests: a free loopback port, and waiting for a condition (a subscription
that has reached its publisher, among others) instead of sleeping for a guess at it."""

from __future__ import annotations

import zenoh

from benchmarks.loopback import free_port, listening, wait_for

__all__ = ["answered", "free_port", "listening", "wait_for", "wait_matched", "wait_routed", "wait_subscribed"]


def wait_matched(publisher: zenoh.Publisher, seconds: float = 10.0) -> bool:
    """Until `publisher`'s session knows a subscriber that matches it: a put on it reaches one from then on.

    A subscriber declared by another session reaches this one a few ms later (more on a loaded
    machine); a sample published before is lost, so a test waits for this, not a guess of a sleep.
    """
    return wait_for(lambda: publisher.matching_status.matching, seconds)


def wait_routed(session: zenoh.Session, key: str, seconds: float = 10.0) -> bool:
    """Until `session` knows a subscriber (of its own or another session's) that a put on `key` reaches."""
    publisher = session.declare_publisher(key)
    try:
        return wait_matched(publisher, seconds)
    finally:
        publisher.undeclare()


def wait_subscribed(bridge, *names: str, seconds: float = 10.0) -> bool:
    """Until the Bridge's session knows a subscriber of each of its keys dtxd/<robot>/<name> ("control", ...).

    It reads the Bridge's own publishers: the Bridge says so only for its view keys (`subscribed`).
    """
    publishers = [bridge._pubs[name] for name in names]
    return wait_for(lambda: all(p.matching_status.matching for p in publishers), seconds)


def answered(session: zenoh.Session, key: str, seconds: float = 5.0) -> bool:
    """A get on `key` (a daemon's status) that is answered: a barrier for what `session` sent before it.

    Zenoh keeps the order of one link, and the Bridge handles its status queries in the lane of
    its commands: once the reply is here, the router has routed every put and declaration this
    session made before the get, and the daemon has handled the commands among them.
    """
    return any(r.ok is not None for r in session.get(key, timeout=seconds))
