"""Two arms, one score, over a Zenoh router (issue 26); the router, its configs and its ACL.

The two-arm test runs the rig of benchmarks/fleet.py: `dtxd router` and two `dtxd run --sim`
daemons, `arm1` and `arm2`, as its clients on loopback, arm2's twin clock 0.3 s ahead;
`dtxd play` plays a two-part score written with mido (26 s at 120 bpm, 13 bars): `left`
(arm1) on beat 1 of every bar, `right` (arm2) on beat 1 of the odd bars, together with arm1,
and on beat 2 of the even bars, alone. It plays with no batch test beside it (`cores.quiet`).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh

from benchmarks.fleet import OFFSETS, PARTS, PERIOD, part_result, play, running_fleet, spread
from dtxd.clients.client import status_all
from dtxd.config import ZenohConfig
from dtxd.daemon.bridge import Bridge
from dtxd.router import open_router, router_config
from dtxd.transport import ZenohConfigError, session_config
from tests.support import cores
from tests.support.loopback import free_port, listening, wait_for, wait_subscribed

BARS = 13  # 2 s each at 120 bpm: 7 notes shared


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """The router and the two daemons as its clients, all in mode run."""
    with running_fleet(tmp_path_factory.mktemp("fleet")) as f:
        yield f


@pytest.mark.slow
@pytest.mark.cores(3)  # two daemons on the 15 Hz clock, a router, the player: on 2 cores every slot
def test_two_arms_play_one_score_in_time_over_a_router(fleet, tmp_path: Path) -> None:
    rows = {r["robot"]: r for r in status_all(fleet.zenoh)}  # `dtxd status --all` sees arm2's clock 0.3 s ahead
    assert all("offset" in r for r in rows.values()), rows
    assert abs(rows["arm2"]["offset"] - 0.3) <= rows["arm2"]["uncertainty"] + 1e-3, rows
    assert abs(rows["arm1"]["offset"]) <= rows["arm1"]["uncertainty"] + 1e-3, rows

    with cores.quiet():  # beside a batch test the arms rebound onto the head several times a play
        p = play(fleet, tmp_path, BARS)
    assert p.synced["arm2"] == pytest.approx(0.3, abs=0.002) and p.synced["arm1"] == pytest.approx(0.0, abs=0.002)
    kept = {"start": p.start, "parts": p.parts, "hits": p.seen.hits, "ticks": p.seen.ticks, "play": p.stdout}
    (tmp_path / "telemetry.json").write_text(json.dumps(kept))  # for a failure's post-mortem
    results = {robot: part_result(p, robot) for robot in OFFSETS}
    report = [
        f"{robot}: F1 {r.f1:.2f} (precision {r.precision:.2f}, recall {r.recall:.2f}, {r.hits} hits; "
        f"{p.seen.overruns(robot, *p.window)} overruns in the play)"
        for robot, r in results.items()
    ]
    for robot, other in (("arm1", "arm2"), ("arm2", "arm1")):
        # The daemon put no target on the other part's notes, and struck none.
        mine, theirs = p.parts[PARTS[robot]], p.parts[PARTS[other]]
        alone = [p.start + t for t in theirs if t not in mine]
        assert not {p.seen.tick_at(robot, t) for t in alone} & set(p.seen.targeted(robot)), f"{robot} asked: other part"
        struck = {k for k, t in p.seen.hits[robot] if p.window[0] < t < p.window[1]}
        assert not {p.seen.tick_at(robot, t) + d for t in alone for d in (-1, 0, 1)} & struck, (
            f"{robot} struck on the other part's notes"
        )
        assert results[robot].f1 >= 0.9, report
    apart = spread(results)
    # The two grids are locked to the player's clock: onsets are whole ticks apart, give or take a wake-up.
    within = sum(abs(d) < 1.5 * PERIOD for d in apart)
    shared = set(p.parts["left"]) & set(p.parts["right"])
    report.append(
        f"together: {len(apart)} of {len(shared)} notes landed on both, {within} of them within +-1 tick of "
        f"each other; arm2 - arm1 onset {1e3 * np.mean(apart):+.1f} ms mean, "
        f"{1e3 * np.median(np.abs(apart)):.1f} ms median, {1e3 * np.max(np.abs(apart)):.1f} ms worst"
    )
    print("\n".join(report))
    assert len(apart) >= 6 and within == len(apart), report
    for robot in OFFSETS:
        assert "Traceback" not in fleet.logs[robot].read_text()


def test_a_router_client_listens_on_nothing_and_needs_a_router() -> None:
    conf = session_config(ZenohConfig(mode="client", connect=("tcp/127.0.0.1:7999",)))
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7999"]
    with pytest.raises(ZenohConfigError, match="needs connect"):
        session_config(ZenohConfig(mode="client"))
    cli = session_config(ZenohConfig(mode="client", connect=("tcp/127.0.0.1:7999",)), client=True)
    assert json.loads(cli.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7999"]


def test_the_router_config_file_holds_unless_listen_is_given(tmp_path: Path) -> None:
    file = tmp_path / "router.json5"
    file.write_text('{ mode: "router", listen: { endpoints: ["tcp/127.0.0.1:7111"] } }')
    assert json.loads(router_config((), str(file)).get_json("listen/endpoints")) == ["tcp/127.0.0.1:7111"]
    conf = router_config(("tcp/127.0.0.1:7222",), str(file))
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7222"]
    assert json.loads(router_config().get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    with pytest.raises(ZenohConfigError, match="does not exist"):
        router_config((), str(tmp_path / "missing.json5"))


def test_a_second_daemon_of_the_same_robot_id_on_a_router_is_refused() -> None:
    import asyncio

    from dtxd.transport import BridgeError

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    loop = asyncio.new_event_loop()
    cfg = ZenohConfig(mode="client", connect=(endpoint,))
    with open_router(router_config((endpoint,))):
        first = Bridge(cfg, "twin", loop, {}, dict)
        first.open()
        try:
            other = Bridge(cfg, "other", loop, {}, dict)
            other.open()  # another id joins
            other.close()
            with pytest.raises(BridgeError, match="dtxd/twin/alive is alive already"):
                Bridge(cfg, "twin", loop, {}, dict).open()
        finally:
            first.close()
    loop.close()


def test_dtxd_router_runs_until_sigterm_and_routes(tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    log = tmp_path / "router.log"
    with log.open("w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "dtxd.cli", "router", "--listen", endpoint], stderr=err)
    try:
        assert wait_for(lambda: listening(port), 20), log.read_text()
        zcfg = ZenohConfig(mode="client", connect=(endpoint,))
        got = threading.Event()
        with zenoh.open(session_config(zcfg, client=True)) as a, zenoh.open(session_config(zcfg, client=True)) as b:
            a.declare_subscriber("dtxd/x/state", lambda _s: got.set())
            pub = b.declare_publisher("dtxd/x/state")
            assert wait_for(lambda: pub.matching_status.matching, 10)
            pub.put(b"{}")
            assert got.wait(5)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
    text = log.read_text()
    assert f"listening on {endpoint}" in text and "stopped (SIGTERM)" in text


FLEET_DOC = Path(__file__).resolve().parents[1] / "docs" / "fleet.md"


def _router_block() -> str:
    """The router config of docs/fleet.md: the json5 block after its marker comment."""
    text = FLEET_DOC.read_text()
    after = text.split("tests/test_fleet.py runs this block on loopback -->", 1)[1]
    return after.split("```json5\n", 1)[1].split("```", 1)[0]


def test_the_fleet_acl_lets_each_robot_publish_only_under_its_own_key(tmp_path: Path) -> None:
    import asyncio

    users = tmp_path / "fleet-users.txt"
    users.write_text("arm1:a1-secret\narm2:a2-secret\noperator:op-secret\n")
    router_file = tmp_path / "router.json5"
    router_file.write_text(_router_block().replace("/etc/dtxd/fleet-users.txt", str(users)))
    endpoint = f"tcp/127.0.0.1:{free_port()}"

    def login(user: str, password: str) -> ZenohConfig:
        file = tmp_path / f"{user}.json5"
        file.write_text(json.dumps({"transport": {"auth": {"usrpwd": {"user": user, "password": password}}}}))
        return ZenohConfig(mode="client", connect=(endpoint,), config_file=str(file))

    loop = asyncio.new_event_loop()
    serving = threading.Thread(target=loop.run_forever, daemon=True)
    serving.start()
    targets: list[bytes] = []
    with open_router(router_config((endpoint,), str(router_file))):
        arm1 = Bridge(login("arm1", "a1-secret"), "arm1", loop, {"cmd/target": lambda p: targets.append(p) or {}}, dict)
        arm1.open()  # its own keys: telemetry, commands, status, clock, token (and the check that arm1 is free)
        try:
            with (
                zenoh.open(session_config(login("operator", "op-secret"), client=True)) as op,
                zenoh.open(session_config(login("arm1", "a1-secret"), client=True)) as rogue,
                zenoh.open(session_config(login("arm2", "a2-secret"), client=True)) as arm2,
            ):
                seen: list[str] = []
                for key in ("dtxd/arm1/state", "dtxd/arm2/state"):  # key by key, as `dtxd watch` subscribes
                    op.declare_subscriber(key, lambda s: seen.append(f"{s.key_expr} {s.payload.to_bytes().decode()}"))
                overheard: list[str] = []
                arm2.declare_subscriber("dtxd/arm1/**", lambda s: overheard.append(str(s.key_expr)))
                assert wait_subscribed(arm1, "state")
                arm1.publish("state", {"tick": 1})
                assert wait_for(lambda: 'dtxd/arm1/state {"v":1,"tick":1}' in seen, 10), seen
                # arm1 (the user) fakes arm2's telemetry and token, then publishes under its own key: that
                # comes, after the fake on the same link, so the fake was dropped.
                token = rogue.liveliness().declare_token("dtxd/arm2/alive")
                rogue.put("dtxd/arm2/state", b"fake")
                rogue.put("dtxd/arm1/state", b"after the fake")
                assert wait_for(lambda: "dtxd/arm1/state after the fake" in seen, 10), seen
                assert not [x for x in seen if x.startswith("dtxd/arm2/")]
                alive = [str(r.ok.key_expr) for r in op.liveliness().get("dtxd/*/alive", timeout=5) if r.ok]
                assert alive == ["dtxd/arm1/alive"]
                # The operator's command reaches arm1; arm2 sees none of it, nor arm1's telemetry.
                op.put("dtxd/arm1/cmd/target", b'{"v": 1, "volume": 1.0, "in": 1.0}')
                assert wait_for(lambda: targets, 10)
                replies = [r for r in op.get("dtxd/arm1/status", timeout=5) if r.ok is not None]
                assert len(replies) == 1  # answered through the router
                assert not overheard
                # arm1 asks the operator's clock (cmd/sync's query), and nobody answers for arm2 but arm2.
                op.declare_queryable("dtxd/clock/play-1", lambda q: (q.reply(q.key_expr, b"{}"), q.drop()))
                # The queryable reaches the router asynchronously: ask until it answers.
                asked = lambda: any(r.ok is not None for r in rogue.get("dtxd/clock/play-1", timeout=1))  # noqa: E731
                assert wait_for(asked, 10)
                rogue.declare_queryable("dtxd/arm2/status", lambda q: (q.reply(q.key_expr, b"fake"), q.drop()))
                assert not [r for r in op.get("dtxd/arm2/status", timeout=2) if r.ok is not None]
                token.undeclare()
        finally:
            arm1.close()
    loop.call_soon_threadsafe(loop.stop)
    serving.join(5)
    loop.close()
