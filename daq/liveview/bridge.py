"""``daqd-foxglove``: the live view, a Foxglove WebSocket server fed by daqd.

Foxglove and Lichtblick connect to ``ws://HOST:PORT`` (``[foxglove] listen``) and see
the topics, schemas and JSON payloads of a recorded session, so the layout
``foxglove/shoulder-layout.json`` works live unchanged; ``/calibration/progress`` is
advertised while a guided recalibration runs (from its first record to its last, which
says how it ended), not before; ``/shoulder/scene`` and ``/calibration/guide`` (the 3D
scenes, :mod:`daq.scene`) always. The server is foxglove-sdk's (Rust core, the
``foxglove.sdk.v1`` subprotocol), in this process rather than in daqd: daqd's unit
allows no IP socket (``RestrictAddressFamilies``, ``IPAddressDeny=any``), and a viewer,
fast or slow, then costs the acquisition loop nothing but one mailbox append per
sample (:mod:`daq.daemon.livestream`). A slow viewer loses the oldest messages (the SDK's
per-client backlog); a bridge that stops reading is dropped by daqd and subscribes
again. ``/shoulder/scene``'s static shoulder (lifetime zero: a viewer keeps it) is kept
here and sent again whenever a viewer subscribes to the topic, so one that connects
later sees the joint too (the SDK logs to all of a channel's subscribers: the others
get the same entities again, which replace themselves). Exit codes: 0 on SIGTERM or SIGINT, 78 for a configuration without
``[foxglove] listen`` or an unusable one, 69 when the server cannot bind.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import signal
import sys
import threading
from typing import Any, Sequence

from ..config import ConfigError, load_config
from ..schemas import GUIDE_TOPIC, SCENE_TOPIC

__all__ = ["main", "Bridge", "ws_url"]

log = logging.getLogger("daqd-foxglove")

EX_UNAVAILABLE, EX_CONFIG = 69, 78


class Bridge:
    """The WebSocket server and its channels, fed by one subscription at a time."""

    def __init__(self, host: str, port: int, socket_path: Any) -> None:
        import foxglove                       # the [foxglove] extra, only when configured

        from ..schemas import CHANNELS, ON_DEMAND_CHANNELS
        self.socket_path = socket_path
        self.server = foxglove.start_server(name="daqd", host=host, port=port,
                                            server_listener=_listener(self))
        #: The sample topics and the scenes: the shoulder drawn all the time, the guide
        #: advertised before a job too, so a 3D panel is subscribed when its first
        #: drawing (the map, then only every few seconds) comes
        always = CHANNELS + tuple(c for c in ON_DEMAND_CHANNELS
                                  if c.topic in (SCENE_TOPIC, GUIDE_TOPIC))
        self.channels = {c.topic: self._channel(c) for c in always}
        #: Topics advertised only while they carry messages (a calibration job's).
        self.on_demand = {c.topic: c for c in ON_DEMAND_CHANNELS if c not in always}
        self.stopping = threading.Event()
        self.forwarded = 0
        self._shoulder: tuple[bytes, int] | None = None    # the last static shoulder
        self.resend_shoulder = threading.Event()             # a viewer subscribed to it

    @staticmethod
    def _channel(c: Any) -> Any:
        import foxglove

        from ..schemas import schema_bytes
        return foxglove.Channel(c.topic, message_encoding="json", schema=foxglove.Schema(
            name=c.schema_name, encoding="jsonschema", data=schema_bytes(c)))

    @property
    def port(self) -> int:
        return int(self.server.port)

    def run(self, retry_s: float = 1.0) -> None:
        """Forward daqd's stream until :meth:`stop`; reconnect when daqd restarts."""
        from ..control import ControlClient, ControlError
        said = False
        while not self.stopping.is_set():
            try:
                with ControlClient(self.socket_path) as c:
                    _, lines = c.subscribe("subscribe")
                    log.info("forwarding daqd's live stream from %s", self.socket_path)
                    said = False
                    self._forward(lines)
            except ControlError as exc:
                if not said:
                    log.warning("%s; retrying every %g s", exc, retry_s)
                    said = True
            if not self.stopping.is_set() and not said:
                log.warning("daqd closed the live stream; subscribing again")
            self.stopping.wait(retry_s)

    def _forward(self, lines: Any) -> None:
        channels = self.channels
        for line in lines:
            topic_b, t_ns, data = line.split(b"\t", 2)
            topic = topic_b.decode()
            ch = channels.get(topic)
            if ch is None and topic in self.on_demand:       # a job began: advertise it
                ch = channels[topic] = self._channel(self.on_demand[topic])
            if ch is not None:
                if topic == SCENE_TOPIC and _is_shoulder(data):
                    self._shoulder = (data, int(t_ns))
                    self.resend_shoulder.clear()
                elif self.resend_shoulder.is_set() and self._shoulder is not None:
                    self.resend_shoulder.clear()
                    scene_ch = channels.get(SCENE_TOPIC)
                    if scene_ch is not None:
                        scene_ch.log(self._shoulder[0], log_time=self._shoulder[1])
                ch.log(data, log_time=int(t_ns))
                self.forwarded += 1
                if topic in self.on_demand and _ends_job(data):   # unadvertised after its
                    channels.pop(topic).close()                   # last record
            if self.stopping.is_set():
                return

    def stop(self) -> None:
        self.stopping.set()
        self.server.stop()


def _listener(bridge: Bridge) -> Any:
    """The server's listener: a viewer subscribing to ``/shoulder/scene`` gets the
    static shoulder again, from the forwarding thread at its next message (the SDK
    calls this before the subscription takes effect)."""
    from foxglove.websocket import ChannelView, Client, ServerListener

    class Subscribed(ServerListener):
        def on_subscribe(self, client: Client, channel: ChannelView) -> None:
            if channel.topic == SCENE_TOPIC:
                bridge.resend_shoulder.set()

    return Subscribed()


def _is_shoulder(data: bytes) -> bool:
    """A ``/shoulder/scene`` message drawing the static shoulder (not the legs)."""
    import json
    try:
        return any(e.get("id") == "base" for e in json.loads(data).get("entities", []))
    except (ValueError, AttributeError):
        return False


def _ends_job(data: bytes) -> bool:
    """A ``/calibration/progress`` record in a final state."""
    import json

    from ..schemas import JOB_FINAL_STATES
    try:
        return json.loads(data).get("state") in JOB_FINAL_STATES
    except (ValueError, AttributeError):
        return False


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="daqd-foxglove",
        description="Serve daqd's live samples to Foxglove over WebSocket ([foxglove] listen "
                    "in the configuration), with the topics and schemas of a recorded "
                    "session. No authentication: keep it on loopback, reach it through an "
                    "SSH tunnel.")
    p.add_argument("--config", metavar="FILE",
                   help="the daemon's configuration (default: $DAQD_CONFIG or "
                        "/etc/daqd/daqd.toml if it exists)")
    return p


def ws_url(host: str, port: int) -> str:
    """``ws://HOST:PORT``, an IPv6 address in brackets (``ws://[::1]:8765``)."""
    return f"ws://[{host}]:{port}" if ":" in host else f"ws://{host}:{port}"


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="daqd-foxglove: %(message)s",
                        stream=sys.stderr)
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        log.error("%s", exc)
        return EX_CONFIG
    if cfg.foxglove.listen is None:
        log.error("%s has no [foxglove] listen = \"HOST:PORT\"; the live view is off",
                  cfg.source or "the default configuration")
        return EX_CONFIG
    host, port = cfg.foxglove.listen
    try:
        bridge = Bridge(host, port, cfg.paths.socket_path)
    except ImportError:
        log.error("foxglove-sdk is not installed (pip install 'shoulder-daq[foxglove]')")
        return EX_CONFIG
    except RuntimeError as exc:                 # the SDK's bind error
        log.error("cannot listen on %s:%d: %s", host, port, exc)
        return EX_UNAVAILABLE
    url = ws_url(host, bridge.port)
    if not ipaddress.ip_address(host).is_loopback:
        log.warning("the live view listens on %s, beyond this machine: the Foxglove "
                    "protocol has no authentication, anyone who reaches that address sees "
                    "every sample; keep listen on 127.0.0.1 and reach it through an SSH "
                    "tunnel (docs/daemon.md)", url)
    log.info("Foxglove WebSocket server on %s", url)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: bridge.stopping.set())
    worker = threading.Thread(target=bridge.run, name="forward", daemon=True)
    worker.start()
    bridge.stopping.wait()
    bridge.stop()
    return 0

