"""The live view: daqd on the sim driver, daqd-foxglove fed by it, and a WebSocket client
speaking the Foxglove protocol, which must receive what the session records."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import pytest
import websockets

from daq import scene
from daq.schemas import CHANNELS, ON_DEMAND_CHANNELS, schema_bytes
from daq.harness import Daqd
from support import messages

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class BridgeProcess:
    """``daqd-foxglove`` on a configuration; ready once it logs its server address."""

    def __init__(self, config: Path, log: Path):
        self.log = log
        with open(log, "ab") as f:
            self.proc = subprocess.Popen([sys.executable, "-m", "daq.liveview",
                                          "--config", str(config)], stdout=f, stderr=f,
                                         cwd=ROOT)
        deadline = time.monotonic() + 30
        while "forwarding daqd's live stream" not in log.read_text():
            assert self.proc.poll() is None, log.read_text()
            assert time.monotonic() < deadline, log.read_text()
            time.sleep(0.05)

    def stop(self) -> int:
        self.proc.terminate()
        return self.proc.wait(10)


@contextmanager
def live_view(tmp_path: Path) -> Iterator[tuple[Daqd, BridgeProcess, int]]:
    """daqd (sim driver) with ``[foxglove] listen`` on a free port and daqd-foxglove fed
    by it: (daqd, the bridge, the port); the bridge must stop cleanly."""
    port = free_port()
    d = Daqd(tmp_path, extra=f'\n[foxglove]\nlisten = "127.0.0.1:{port}"\n')
    bridge = None
    try:
        d.start()
        bridge = BridgeProcess(d.config, tmp_path / "bridge.log")
        yield d, bridge, port
        assert bridge.stop() == 0
    finally:
        d.close()
        if bridge is not None and bridge.proc.poll() is None:
            bridge.proc.kill()


async def _collect(port: int, topic: str, until: "asyncio.Future[None]",
                   subprotocol: str) -> tuple[dict, list[tuple[int, dict]]]:
    """Subscribe to ``topic``; (its advertised channel, [(log_time, message)]) until
    ``until`` is done."""
    got: list[tuple[int, dict]] = []
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[subprotocol],
                                  max_size=None) as ws:
        assert ws.subprotocol == subprotocol
        channels: dict[str, dict] = {}
        while topic not in channels:
            msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
            if msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        await ws.send(json.dumps({"op": "subscribe",
                                  "subscriptions": [{"id": 5, "channelId":
                                                     channels[topic]["id"]}]}))
        while not until.done():
            try:
                frame = await asyncio.wait_for(ws.recv(), 0.2)
            except asyncio.TimeoutError:
                continue
            if isinstance(frame, bytes) and frame[0] == 0x01:      # MessageData
                sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                assert sub_id == 5
                got.append((log_time, json.loads(frame[13:])))
    return channels, got


async def _advertised(port: int, seconds: float = 1.5) -> set[str]:
    """The topics a client that connects now is told of within ``seconds``."""
    topics: set[str] = set()
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                  max_size=None) as ws:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            try:
                msg = await asyncio.wait_for(ws.recv(), 0.2)
            except asyncio.TimeoutError:
                continue
            if isinstance(msg, str) and json.loads(msg)["op"] == "advertise":
                topics |= {c["topic"] for c in json.loads(msg)["channels"]}
    return topics


def test_a_foxglove_client_receives_the_samples_being_recorded(tmp_path):
    subprotocol = "foxglove.sdk.v1"          # what current Foxglove and Lichtblick speak
    with live_view(tmp_path) as (d, bridge, port):

        async def scenario() -> tuple[dict, list, dict]:
            loop = asyncio.get_running_loop()
            done: asyncio.Future[None] = loop.create_future()
            task = asyncio.create_task(_collect(port, "/lvdt/raw", done, subprotocol))
            await asyncio.sleep(1.0)                       # subscribed and streaming
            info = await loop.run_in_executor(None, lambda: d.call("record_start",
                                                                   name="live"))
            await asyncio.sleep(2.0)
            await loop.run_in_executor(None, lambda: d.call("record_stop"))
            await asyncio.sleep(0.5)                       # the last batch arrives
            done.set_result(None)
            channels, got = await task
            return channels, got, info

        channels, got, info = asyncio.run(scenario())
    # every channel a session has, with the session's schema, JSON; with no calibration
    # job running no /calibration/progress (it comes with a job: the test below)
    scenes = {scene.SCENE_TOPIC, scene.GUIDE_TOPIC}      # advertised before a job too
    assert set(channels) == {c.topic for c in CHANNELS} | scenes
    assert not set(channels) & {c.topic for c in ON_DEMAND_CHANNELS} - scenes
    for c in CHANNELS:
        adv = channels[c.topic]
        assert (adv["encoding"], adv["schemaName"], adv["schemaEncoding"]) == \
            ("json", c.schema_name, "jsonschema")
        assert adv["schema"].encode() == schema_bytes(c)
    recorded = [m for _, m in messages(Path(info["path"]))["/lvdt/raw"]]
    assert len(recorded) >= 30                              # 2 s at 20 Hz
    live = {m["seq"]: m for _, m in got}
    assert len(live) == len(got)                            # each sample once
    seqs = [m["seq"] for _, m in got]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # in order, none lost
    for m in recorded:                                      # all recorded, all alike
        assert live[m["seq"]]["counts"] == m["counts"]
        assert live[m["seq"]]["status"] == m["status"] and live[m["seq"]]["gap"] == m["gap"]
    times = [t for t, _ in got]
    assert times == sorted(times) and abs(times[-1] / 1e9 - time.time()) < 60


def test_a_viewer_that_connects_later_sees_the_shoulder_and_its_legs_in_3d(tmp_path):
    """/shoulder/scene on foxglove.sdk.v1: the static shoulder sent again to a viewer
    subscribing after the stream began, the legs at 5 Hz; every message a valid
    foxglove.SceneUpdate, every entity in a frame of /shoulder/tf."""
    import jsonschema
    with live_view(tmp_path) as (d, bridge, port):

        async def scenario() -> tuple[list, list]:
            await asyncio.sleep(1.5)                 # the bridge has drawn the shoulder
            loop = asyncio.get_running_loop()
            done: asyncio.Future[None] = loop.create_future()
            tasks = [asyncio.create_task(_collect(port, t, done, "foxglove.sdk.v1"))
                     for t in (scene.SCENE_TOPIC, "/shoulder/tf")]
            await asyncio.sleep(3.0)
            done.set_result(None)
            (_, got), (_, tfs) = [await t for t in tasks]
            return got, tfs

        got, tfs = asyncio.run(scenario())
    validator = jsonschema.Draft202012Validator(scene.SCENE_UPDATE)
    for _, m in got:
        assert not [e.message for e in validator.iter_errors(m)], m
    ids = [[e["id"] for e in m["entities"]] for _, m in got]
    assert ["base", "end_plate"] in ids[:3]          # sent again on subscribing
    legs = [t for (t, _), i in zip(got, ids) if i == ["legs"]]
    span_s = (legs[-1] - legs[0]) / 1e9
    assert span_s > 2.0 and abs((len(legs) - 1) / span_s - scene.LIVE_LEGS_HZ) < 1.0
    frames = {f for _, tf in tfs for f in (tf["parent_frame_id"], tf["child_frame_id"])}
    assert frames == {"base", "end_plate"}
    assert {e["frame_id"] for _, m in got for e in m["entities"]} <= frames


def test_the_bridge_refuses_a_configuration_without_listen(tmp_path):
    cfg = tmp_path / "daqd.toml"
    cfg.write_text('[paths]\nstate_dir = "s"\nruntime_dir = "r"\n', encoding="utf-8")
    r = subprocess.run([sys.executable, "-m", "daq.liveview", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 78
    assert r.stderr.strip() == (f"daqd-foxglove: {cfg} has no [foxglove] listen = "
                                '"HOST:PORT"; the live view is off')


@pytest.mark.parametrize("listen, why", [
    ("localhost:8765", "expected an IP address before the port"),
    ("127.0.0.1:70000", "expected a port in [1, 65535]"),
])
def test_a_bad_listen_is_refused_by_daqd_and_the_bridge(tmp_path, listen, why):
    cfg = tmp_path / "daqd.toml"
    cfg.write_text(f'[paths]\nstate_dir = "s"\nruntime_dir = "r"\n[foxglove]\nlisten = '
                   f'"{listen}"\n', encoding="utf-8")
    for module in ("daq.liveview", "daq.daemon"):
        r = subprocess.run([sys.executable, "-m", module, "--config", str(cfg)],
                           capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert r.returncode == 78, (module, r.stderr)
        assert f"key foxglove.listen: {why}" in r.stderr, (module, r.stderr)
    assert not (tmp_path / "s").exists()


FINAL = ("accepted", "refused", "cancelled", "failed")


def test_calibration_progress_is_live_during_a_guided_recalibration(tmp_path):
    """recalibrate --live's progress reaches a Foxglove client as it happens, each record
    valid against the topic's schema, the final one saying how the job ended; and the
    guide in 3D (/calibration/guide), cleared at the end."""
    import jsonschema

    from daq.schemas import TOPICS
    port = free_port()
    d = Daqd(tmp_path, driver='name = "sim"\nseed = 5\nspeed = 10.0',   # 10x real time
             extra=f'\n[foxglove]\nlisten = "127.0.0.1:{port}"\n')
    bridge = None
    try:
        d.start()
        bridge = BridgeProcess(d.config, tmp_path / "bridge.log")

        async def scenario() -> list:
            loop = asyncio.get_running_loop()
            done: asyncio.Future[None] = loop.create_future()
            task = asyncio.create_task(_collect(port, "/calibration/progress", done,
                                                "foxglove.sdk.v1"))
            drawn = asyncio.create_task(_collect(port, scene.GUIDE_TOPIC, done,
                                                 "foxglove.sdk.v1"))
            await asyncio.sleep(1.0)
            await loop.run_in_executor(None, lambda: d.call("recalibrate_start",
                                                            duration_s=120.0))
            deadline = time.monotonic() + 90
            while (await loop.run_in_executor(None, lambda: d.call("recalibrate_status"))
                   )["state"] not in FINAL:
                assert time.monotonic() < deadline, "the job did not end"
                await asyncio.sleep(0.2)
            await asyncio.sleep(0.5)
            done.set_result(None)
            _, got = await task
            _, guide = await drawn
            return got, guide

        assert "/calibration/progress" not in asyncio.run(_advertised(port))   # no job yet
        got, guide = asyncio.run(scenario())
        after = asyncio.run(_advertised(port))              # the job over: gone again
        assert "/calibration/progress" not in after and "/lvdt/raw" in after
        assert bridge.stop() == 0
    finally:
        d.close()
        if bridge is not None and bridge.proc.poll() is None:
            bridge.proc.kill()
    schema = TOPICS["/calibration/progress"].schema
    for _, m in got:
        jsonschema.validate(m, schema)
    states = [m["state"] for _, m in got]
    assert "running" in states and states[-1] in FINAL, states
    assert len({m["job"] for _, m in got}) == 1
    # the guide in 3D, live: valid scenes in frame base, cleared as the job ended
    validator = jsonschema.Draft202012Validator(scene.SCENE_UPDATE)
    for _, m in guide:
        assert not [e.message for e in validator.iter_errors(m)], m
    ids = {e["id"] for _, m in guide for e in m["entities"]}
    assert {"ghost", "cells", "kept"} <= ids
    assert {e["frame_id"] for _, m in guide for e in m["entities"]} == {"base"}
    assert guide[-1][1]["deletions"][0]["type"] == 1 and not guide[-1][1]["entities"]
    # the capture session recorded the same records (those published while it was open)
    from daq.session import list_sessions
    capture = list_sessions(d.sessions)[-1]
    recorded = [m for f in capture.files
                for _, m in messages(d.sessions / f).get("/calibration/progress", [])]
    # from the first the client got on: the first advertises the topic and a client
    # subscribes on seeing it, so the one or two published meanwhile (the daemon's
    # "starting" and, with a worker up at once, "running") may come before that
    live = [g for _, g in got]
    first = recorded.index(live[0])
    assert first <= 2 and len(recorded) - first > 2
    assert all(m in live for m in recorded[first:])


def _free_port(family: int = socket.AF_INET, host: str = "127.0.0.1") -> int:
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


@pytest.mark.parametrize("listen, url, warned", [
    ("0.0.0.0:{port}", "ws://0.0.0.0:{port}", True),
    ("[::]:{port}", "ws://[::]:{port}", True),
    ("127.0.0.1:{port}", "ws://127.0.0.1:{port}", False),
])
def test_a_listen_beyond_loopback_is_warned_and_ipv6_is_bracketed(tmp_path, listen, url,
                                                                  warned):
    port = _free_port()
    listen, url = listen.format(port=port), url.format(port=port)
    cfg = tmp_path / "daqd.toml"
    cfg.write_text(f'[paths]\nstate_dir = "s"\nruntime_dir = "r"\n[foxglove]\nlisten = '
                   f'"{listen}"\n', encoding="utf-8")
    proc = subprocess.Popen([sys.executable, "-m", "daq.liveview", "--config", str(cfg)],
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)
    assert proc.stderr is not None
    lines = []
    try:
        for line in proc.stderr:
            lines.append(line.rstrip("\n"))
            if "Foxglove WebSocket server on" in line:
                break
    finally:
        proc.terminate()
        proc.wait(30)
    assert lines[-1] == f"daqd-foxglove: Foxglove WebSocket server on {url}", lines
    warning = [ln for ln in lines if "no authentication" in ln]
    if warned:
        assert warning == [f"daqd-foxglove: the live view listens on {url}, beyond this "
                           "machine: the Foxglove protocol has no authentication, anyone who "
                           "reaches that address sees every sample; keep listen on 127.0.0.1 "
                           "and reach it through an SSH tunnel (docs/daemon.md)"]
    else:
        assert warning == []
