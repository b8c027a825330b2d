"""Zenoh command payloads: what is accepted, and errors that name every kind of bad input."""

from __future__ import annotations

import json

import pytest

from dtxd.wire import CommandError, parse_estop, parse_pattern, parse_target


def _p(doc) -> bytes:
    return json.dumps(doc).encode()


def test_a_hit_in_some_seconds_is_scheduled_on_the_monotonic_clock() -> None:
    (hit,) = parse_target(_p({"v": 1, "volume": 1.2, "in": 0.8}), now_mono=100.0, now_wall=5000.0)
    assert (hit.time, hit.volume) == (100.8, 1.2)


def test_a_hit_at_a_unix_time_is_converted() -> None:
    (hit,) = parse_target(_p({"v": 1, "volume": 0.5, "at": 5002.5}), now_mono=100.0, now_wall=5000.0)
    assert hit.time == pytest.approx(102.5)


def test_several_hits_in_one_command() -> None:
    hits = parse_target(_p({"v": 1, "hits": [{"volume": 1, "in": 1}, {"volume": 2, "in": 2}]}), 0.0, 0.0)
    assert [h.time for h in hits] == [1.0, 2.0]


@pytest.mark.parametrize(
    ("payload", "named"),
    [
        (b"\xff\xfe", "not JSON"),
        (b"[1, 2]", "JSON object"),
        (_p({"volume": 1, "in": 1}), '"v": 1'),
        (_p({"v": 2, "volume": 1, "in": 1}), '"v": 1'),
        (_p({"v": 1, "in": 1}), "'volume' must be a finite number"),
        (_p({"v": 1, "volume": "loud", "in": 1}), "'volume' must be a finite number"),
        (b'{"v": 1, "volume": NaN, "in": 1}', "finite"),
        (_p({"v": 1, "volume": 2.5, "in": 1}), "'volume' must be in [0.0, 2.0]"),
        (_p({"v": 1, "volume": True, "in": 1}), "'volume' must be a finite number"),
        (_p({"v": 1, "volume": 1}), "exactly one of"),
        (_p({"v": 1, "volume": 1, "in": 1, "at": 1}), "exactly one of"),
        (_p({"v": 1, "volume": 1, "in": -1}), "'in' must be in"),
        (_p({"v": 1, "volume": 1, "at": 4000}), "in the past"),
        (_p({"v": 1, "volume": 1, "in": 1, "colour": "red"}), "unknown field"),
        (_p({"v": 1, "hits": []}), "non-empty list"),
        (_p({"v": 1, "hits": [{"volume": 1, "in": 1}] * 65}), "at most 64"),
        (_p({"v": 1, "hits": [{"volume": 9, "in": 1}]}), "hits: 'volume'"),
        (b" " * 5000, "exceeds 4096"),
        # Nesting: deeper than json's recursion (a RecursionError), and just past the limit.
        (b'{"v": 1, "hits": ' + b"[" * 2000 + b"]" * 2000 + b"}", "payload nests too deeply"),
        (b'{"v": 1, "volume": 1, "in": 1, "x": ' + b'{"a":' * 8 + b"0" + b"}" * 8 + b"}", "9 levels"),
        (b"[" * 4000, "nests too deeply"),
        # Brackets inside strings are text, not nesting.
        (_p({"v": 1, "volume": 1, "in": 1, "colour": "[[[[[[[[[[{{{{{{{{{{"}), "unknown field"),
        (_p({"v": 1, "volume": 1, "in": 1, "c": '\\"[[[[[[[[[['}), "unknown field"),
    ],
)
def test_bad_targets_are_refused_with_the_reason(payload: bytes, named: str) -> None:
    with pytest.raises(CommandError) as err:
        parse_target(payload, now_mono=0.0, now_wall=5000.0)
    assert named in str(err.value)


def test_patterns_and_their_errors() -> None:
    assert parse_pattern(_p({"v": 1, "pattern": "random", "seed": 3})).seed == 3
    with pytest.raises(CommandError, match="constant, random, off"):
        parse_pattern(_p({"v": 1, "pattern": "jazz"}))
    with pytest.raises(CommandError, match="seed"):
        parse_pattern(_p({"v": 1, "pattern": "random", "seed": -1}))


def test_estop_needs_a_boolean() -> None:
    assert parse_estop(_p({"v": 1, "estop": True})).engage
    assert not parse_estop(_p({"v": 1, "estop": False})).engage
    with pytest.raises(CommandError, match="true or false"):
        parse_estop(_p({"v": 1, "estop": "yes"}))


def test_a_payload_at_the_nesting_limit_is_read() -> None:
    """8 levels of objects and arrays (commands.MAX_DEPTH) are fine; the hits use 3."""
    deep = b'{"v": 1, "pattern": "off", "x": ' + b"[" * 7 + b"]" * 7 + b"}"
    assert parse_pattern(deep).pattern == "off"
