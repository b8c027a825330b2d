"""Two arms, one score, over a Zenoh router (issue 26).

`dtxd router` and two `dtxd run --sim` daemons, `arm1` and `arm2`, as its clients on loopback;
arm2's twin clock runs 0.3 s ahead (`--clock-offset 0.3`). `dtxd play` plays a two-part score
written with mido (30 s at 120 bpm, 15 bars): `left` (arm1) on beat 1 of every bar, `right`
(arm2) on beat 1 of the odd bars, together with arm1, and on beat 2 of the even bars, alone.

Both daemons run without the camera twin (`[d435] enabled = false`): the shipped default model
(type 1-) needs no image, and two daemons with their cameras do not fit beside the test on
this 2-core machine (the servo twin's replies come late and the bus errs).

The hits are taken from the daemons' own telemetry (`event/hit`, and `control` for the tick
grid), their times brought back onto this machine's clock with the offset the test injected,
not the one the daemons measured: what is checked is that the measured one did its job.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import mido
import numpy as np
import pytest
import zenoh

from dtxd.clients.client import status_all
from dtxd.config import ZenohConfig
from dtxd.daemon.bridge import Bridge
from dtxd.experiments.metrics import match
from dtxd.router import open_router, router_config
from dtxd.transport import ZenohConfigError, session_config
from tests.support.loopback import free_port, wait_for, wait_subscribed

RATE = 15.0  # Hz: the shipped model's control rate
PERIOD = 1 / RATE
OFFSETS = {"arm1": 0.0, "arm2": 0.3}  # s: the twin clocks' injected offsets
TPB = 480
BARS = 15  # 2 s each at 120 bpm
BEAT = 0.5  # s


def _score(path: Path) -> dict[str, list[float]]:
    """The two-part file; each part's note times, in s from the start."""
    beats = {"left": [4 * k for k in range(BARS)], "right": [4 * k + (1 if k % 2 else 0) for k in range(BARS)]}
    mid = mido.MidiFile(ticks_per_beat=TPB)
    conductor = [mido.MetaMessage("set_tempo", tempo=500_000, time=0)]
    conductor.append(mido.MetaMessage("time_signature", numerator=4, denominator=4, time=0))
    mid.tracks.append(mido.MidiTrack(conductor))
    for name, note in (("left", 36), ("right", 38)):
        track, now = [mido.MetaMessage("track_name", name=name, time=0)], 0
        for b in beats[name]:
            track.append(mido.Message("note_on", channel=9, note=note, velocity=70, time=b * TPB - now))
            track.append(mido.Message("note_on", channel=9, note=note, velocity=0, time=TPB // 4))
            now = b * TPB + TPB // 4
        mid.tracks.append(mido.MidiTrack(track))
    mid.save(str(path))
    return {name: [b * BEAT for b in bs] for name, bs in beats.items()}


def _listening(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


class Telemetry:
    """Every hit and control tick of the robots, on this machine's clock (the injected offsets taken out)."""

    def __init__(self, session: zenoh.Session, robots: list[str]) -> None:
        self.hits = {r: [] for r in robots}  # (tick, time)
        self.ticks = {r: [] for r in robots}  # (tick, time, target[0], overruns)
        self._subs = []
        for r in robots:
            self._subs.append(session.declare_subscriber(f"dtxd/{r}/event/hit", self._on(r, self.hits)))
            self._subs.append(session.declare_subscriber(f"dtxd/{r}/control", self._on(r, self.ticks)))

    @staticmethod
    def _on(robot: str, into: dict):
        def callback(sample: zenoh.Sample) -> None:
            doc = json.loads(sample.payload.to_bytes())
            t = doc["time"] - OFFSETS[robot]
            if "target" in doc:
                into[robot].append((doc["tick"], t, doc["target"][0], doc["overruns"]))
            else:
                into[robot].append((doc["tick"], t))

        return callback

    def tick_at(self, robot: str, t: float) -> int:
        """The tick of `robot` nearest to time t (this machine's clock)."""
        ticks = np.array([(k, s) for k, s, _, _ in self.ticks[robot]])
        return int(ticks[np.argmin(np.abs(ticks[:, 1] - t)), 0])

    def targeted(self, robot: str) -> list[int]:
        """The ticks the daemon put a target on (the first of the previous tick's horizon)."""
        return sorted(k + 1 for k, _, first, _ in self.ticks[robot] if first > 0)

    def overruns(self, robot: str, since: float, until: float) -> int:
        """Periods the daemon's control missed between two times (a loaded machine's)."""
        counts = [n for _, t, _, n in self.ticks[robot] if since <= t <= until]
        return counts[-1] - counts[0] if counts else 0


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """A router and the two daemons as its clients; the CLI's config file, and the logs."""
    tmp = tmp_path_factory.mktemp("fleet")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    zenoh_section = f'[zenoh]\nmode = "client"\nconnect = ["{endpoint}"]\n'
    (tmp / "cli.toml").write_text(zenoh_section)
    procs, logs = [], {}
    with contextlib.ExitStack() as stack:
        logs["router"] = tmp / "router.log"
        argv = [sys.executable, "-m", "dtxd.cli", "router", "--listen", endpoint]
        procs.append(subprocess.Popen(argv, stderr=stack.enter_context(logs["router"].open("w"))))
        assert wait_for(lambda: _listening(port), 20), logs["router"].read_text()
        for robot, offset in OFFSETS.items():
            cfg = tmp / f"{robot}.toml"
            state = tmp / "state"
            cfg.write_text(
                f'[robot]\nid = "{robot}"\n[daemon]\npattern = "off"\nstate_dir = "{state}"\n'
                f"[d435]\nenabled = false\n{zenoh_section}"
            )
            logs[robot] = tmp / f"{robot}.log"
            argv = [sys.executable, "-m", "dtxd.cli", "run", "--sim", "--config", str(cfg)]
            argv += ["--clock-offset", str(offset)] if offset else []
            procs.append(subprocess.Popen(argv, stderr=stack.enter_context(logs[robot].open("w"))))
        zcfg = ZenohConfig(mode="client", connect=(endpoint,))
        try:
            with zenoh.open(session_config(zcfg, client=True)) as s:

                def running() -> bool:
                    rows = []
                    with contextlib.suppress(Exception):
                        rows = status_all(zcfg)
                    # both clocks too: a new client's first query may reach the router before the route does
                    return len(rows) == 2 and all(r.get("mode") == "run" and "offset" in r for r in rows)

                ok = wait_for(running, 120)
                assert ok, "\n".join(f"{n}: {p.read_text()[-1500:]}" for n, p in logs.items())
                yield tmp / "cli.toml", zcfg, s, logs
        finally:
            for proc in reversed(procs):
                if proc.poll() is None:
                    proc.send_signal(signal.SIGTERM)
            for proc in procs:
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()


@pytest.mark.slow
def test_two_arms_play_one_score_in_time_over_a_router(fleet, tmp_path: Path) -> None:
    cli, zcfg, session, logs = fleet
    parts = _score(tmp_path / "duo.mid")
    rows = {r["robot"]: r for r in status_all(zcfg)}  # `dtxd status --all` sees arm2's clock 0.3 s ahead
    assert all("offset" in r for r in rows.values()), rows
    assert abs(rows["arm2"]["offset"] - 0.3) <= rows["arm2"]["uncertainty"] + 1e-3, rows
    assert abs(rows["arm1"]["offset"]) <= rows["arm1"]["uncertainty"] + 1e-3, rows

    seen = Telemetry(session, ["arm1", "arm2"])
    argv = [sys.executable, "-m", "dtxd.cli", "play", str(tmp_path / "duo.mid"), "--config", str(cli)]
    argv += ["--part", "left:arm1", "--part", "right:arm2"]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    start = float(re.search(r"start at (\d+\.\d+)", done.stdout)[1])
    synced = {m[1]: float(m[2]) for m in re.finditer(r"(arm\d): clock ([-+]\d+\.\d+) s", done.stdout)}
    assert synced["arm2"] == pytest.approx(0.3, abs=0.002) and synced["arm1"] == pytest.approx(0.0, abs=0.002)
    assert wait_for(lambda: all(seen.ticks[r][-1][1] > start + 31 for r in OFFSETS), 10)  # the last note's reach

    window = (start - 1.0, start + 2 * BARS + 0.5)  # the hits of the play
    kept = {"start": start, "parts": parts, "hits": seen.hits, "ticks": seen.ticks, "play": done.stdout}
    (tmp_path / "telemetry.json").write_text(json.dumps(kept))  # for a failure's post-mortem
    overruns = {r: seen.overruns(r, *window) for r in OFFSETS}
    landed: dict[str, dict[float, float]] = {}  # robot -> note time -> hit time
    report = []
    for robot, part, other in (("arm1", "left", "right"), ("arm2", "right", "left")):
        notes = [start + t for t in parts[part]]
        wanted = [seen.tick_at(robot, t) for t in notes]
        hits = [(k, t) for k, t in seen.hits[robot] if window[0] < t < window[1]]
        pairs = match(np.array(wanted), np.array([k for k, _ in hits]), tolerance=1)
        precision, recall = len(pairs) / max(1, len(hits)), len(pairs) / len(wanted)
        f1 = 2 * precision * recall / (precision + recall) if pairs else 0.0
        report.append(
            f"{robot}: F1 {f1:.2f} (precision {precision:.2f}, recall {recall:.2f}, {len(hits)} hits; "
            f"{overruns[robot]} overruns in the play)"
        )
        # The daemon put no target on the other part's notes, and struck none.
        targeted = set(seen.targeted(robot))
        alone = [start + t for t in parts[other] if t not in parts[part]]
        assert not {seen.tick_at(robot, t) for t in alone} & targeted, f"{robot} was asked for the other part"
        assert not {seen.tick_at(robot, t) + d for t in alone for d in (-1, 0, 1)} & {k for k, _ in hits}, (
            f"{robot} struck on the other part's notes"
        )
        by_tick, note_of = dict(hits), dict(zip(wanted, parts[part], strict=True))
        landed[robot] = {note_of[w]: by_tick[h] for w, h in pairs}  # note time in the score -> onset time
        assert f1 >= 0.9, report
    together = sorted(set(landed["arm1"]) & set(landed["arm2"]))
    spread = [landed["arm2"][t] - landed["arm1"][t] for t in together]
    within = sum(abs(d) <= PERIOD for d in spread)
    report.append(
        f"together: {len(together)} of {len(set(parts['left']) & set(parts['right']))} notes landed on both, "
        f"{within} of them within +-1 tick of each other; arm2 - arm1 onset {1e3 * np.mean(spread):+.1f} ms mean, "
        f"{1e3 * np.median(np.abs(spread)):.1f} ms median, {1e3 * np.max(np.abs(spread)):.1f} ms worst"
    )
    print("\n".join(report))
    # Each arm strikes on its own tick grid, whose phase is the daemon's: two onsets on their notes'
    # nearest ticks are less than a tick apart, one a tick early or late makes up to two.
    assert len(together) >= 6 and within >= 0.75 * len(together), report
    assert max(abs(d) for d in spread) <= 2 * PERIOD, report
    for robot in OFFSETS:
        assert "Traceback" not in logs[robot].read_text()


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
        assert wait_for(lambda: _listening(port), 20), log.read_text()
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
