"""A Zenoh client that floods a daemon's key at a rate, from the project root:

    python -m benchmarks.flood ENDPOINT KEY SECONDS RATE put|get [PAYLOAD]

A process of its own, so that the flood costs the daemon's process only what the daemon does
with it. It prints "flooding" once its session is open (the measured window starts then) and,
at the end, how many it sent. Used by the fault suite and tests/test_floods.py.
"""

from __future__ import annotations

import sys
import time

import zenoh

from dtxd.config import ZenohConfig
from dtxd.transport import session_config


def flood(endpoint: str, key: str, seconds: float, rate: float, kind: str, payload: bytes | None) -> int:
    """Put (or get) on `key` at `rate` a second on average, in bursts of a few ms, for `seconds`; the count."""
    with zenoh.open(session_config(ZenohConfig(listen=(endpoint,)), client=True)) as s:
        pub = s.declare_publisher(key) if kind == "put" else None
        print("flooding", flush=True)
        start, n = time.monotonic(), 0
        while (now := time.monotonic() - start) < seconds:
            while n < int(now * rate):
                if pub is not None:
                    pub.put(payload)
                else:
                    list(s.get(key, timeout=2.0))
                n += 1
            time.sleep(0.002)  # pacing: the rate is the average over these bursts
    return n


if __name__ == "__main__":
    endpoint, key, seconds, rate, kind = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4]), sys.argv[5]
    print(flood(endpoint, key, seconds, rate, kind, sys.argv[6].encode() if len(sys.argv) > 6 else None), flush=True)
