"""Bad input on the wire (issue 23): huge integers, a boolean schema version, Rust paths in client errors."""

from __future__ import annotations

import pytest

from dtxd.clients.client import ClientError, request
from dtxd.config import ZenohConfig
from dtxd.wire import CommandError, parse_clear, parse_estop, parse_pattern, parse_target
from tests.support.loopback import free_port

HUGE = "9" * 400  # a JSON integer past any float: float() of it raises OverflowError


@pytest.mark.parametrize(
    ("payload", "field"),
    [
        ('{"v": 1, "volume": %s, "in": 1}', "'volume'"),
        ('{"v": 1, "volume": -%s, "in": 1}', "'volume'"),
        ('{"v": 1, "volume": 1, "in": %s}', "'in'"),
        ('{"v": 1, "volume": 1, "at": %s}', "'at'"),
        ('{"v": 1, "hits": [{"volume": 1, "in": %s}]}', "'in'"),
    ],
)
def test_a_400_digit_integer_in_a_target_is_refused_by_its_field(payload: str, field: str) -> None:
    with pytest.raises(CommandError) as err:
        parse_target((payload % HUGE).encode())
    message = str(err.value)
    assert field in message and HUGE not in message and len(message) < 200


@pytest.mark.parametrize("seed", [HUGE, "-" + HUGE, str(2**64)])
def test_a_seed_outside_64_bits_is_refused_by_name(seed: str) -> None:
    with pytest.raises(CommandError, match='"seed"') as err:
        parse_pattern(f'{{"v": 1, "pattern": "random", "seed": {seed}}}'.encode())
    assert HUGE not in str(err.value)
    assert parse_pattern(b'{"v": 1, "pattern": "random", "seed": 18446744073709551615}').seed == 2**64 - 1


@pytest.mark.parametrize("v", ["true", "1.0", "false", '"1"', HUGE])
@pytest.mark.parametrize(
    "parse, rest",
    [
        (parse_target, '"volume": 1, "in": 1'),
        (parse_pattern, '"pattern": "off"'),
        (parse_estop, '"estop": true'),
        (parse_clear, '"sender": "a"'),
    ],
)
def test_the_schema_version_is_the_integer_1_and_nothing_equal_to_it(parse, rest: str, v: str) -> None:
    with pytest.raises(CommandError, match='"v": 1') as err:
        parse(f'{{"v": {v}, {rest}}}'.encode())
    assert HUGE not in str(err.value)
    parse(f'{{"v": 1, {rest}}}'.encode())  # the same command with the schema version is taken


def test_a_clear_takes_a_sender_or_nothing() -> None:
    assert parse_clear(b'{"v": 1}').sender is None
    assert parse_clear(b'{"v": 1, "sender": "operator-1"}').sender == "operator-1"
    for bad in (b'{"v": 1, "sender": ""}', b'{"v": 1, "sender": 7}', b'{"v": 1, "sender": "a/b"}'):
        with pytest.raises(CommandError, match='"sender"'):
            parse_clear(bad)
    with pytest.raises(CommandError, match="unknown field"):
        parse_clear(b'{"v": 1, "all": true}')


def test_a_target_keeps_its_sender_in_either_form() -> None:
    (one,) = parse_target(b'{"v": 1, "volume": 1, "in": 1, "sender": "me"}')
    assert one.sender == "me"
    batch = parse_target(b'{"v": 1, "sender": "me", "hits": [{"volume": 1, "in": 1}, {"volume": 2, "in": 2}]}')
    assert [t.sender for t in batch] == ["me", "me"]
    assert parse_target(b'{"v": 1, "volume": 1, "in": 1}')[0].sender == ""
    with pytest.raises(CommandError, match="hits"):  # one sender per command, at the top
        parse_target(b'{"v": 1, "hits": [{"volume": 1, "in": 1, "sender": "x"}]}')


def test_deep_nesting_is_still_measured_outside_strings() -> None:
    with pytest.raises(CommandError, match="nests too deeply: 2000 levels"):
        parse_target(b"[" * 2000 + b"]" * 2000)
    doc = b'{"v": 1, "volume": 1, "in": 1, "sender": "a"}'
    assert parse_target(doc)  # brackets inside a string are not nesting:
    with pytest.raises(CommandError, match="unknown field"):
        parse_target(b'{"v": 1, "volume": 1, "in": 1, "pad": "' + b"[[[[{{{{" * 4 + b'"}')


def test_a_client_error_has_no_rust_source_path() -> None:
    nobody = ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port()}",))
    with pytest.raises(ClientError) as err:
        request(nobody, "sim", "status", None)
    message = str(err.value)
    assert "cannot reach a dtxd daemon" in message
    assert ".rs:" not in message and "/.cargo/" not in message, message
