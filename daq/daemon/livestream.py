"""The live stream: every sample's session messages, as they happen, for subscribers of
the control socket (the Foxglove bridge, :mod:`daq.liveview.bridge`).

The daemon's sandbox allows no IP socket, so the WebSocket server runs in its own
process; it subscribes here with ``{"cmd": "subscribe"}`` on the control socket. The
reply's ``result`` lists the channels (topic, schema name, JSON schema: those of a
session file, :mod:`daq.schemas`), then the connection carries one line per message,
``TOPIC<TAB>LOG_TIME_NS<TAB>JSON``: the same payload bytes a session stores
(:mod:`daq.payloads`), so a viewer sees live exactly what a recording holds.

Never a cost to acquisition: the loop hands each subscriber's :class:`Mailbox` one item
(a C call); the subscriber's connection thread derives the live values in batches every
:attr:`LiveStream.period_s` and writes them. A subscriber whose mailbox fills loses
the overflow (counted); one that does not read for ``send_timeout_s`` is dropped and
may subscribe again.

The shoulder in 3D (``/shoulder/scene``, :mod:`daq.scene`) is drawn here too, in the
subscriber's thread from the values it derives anyway: the static shoulder when the
subscription begins and when another calibration comes into force, the legs at
:data:`daq.scene.LIVE_LEGS_HZ` (5 Hz). The bridge sends the static one again to each
viewer that subscribes later.
"""

from __future__ import annotations

import socket
import threading
import json
from typing import Any, Union

import numpy as np

from .. import scene
from ..control import ControlError, Stream
from .listeners import Listener, LogEvent, Mailbox, TaggedSample
from ..payloads import SAMPLE_TOPICS, log_message, sample_messages
from .recorder import TopicMessage
from ..schemas import CHANNELS, ON_DEMAND_CHANNELS, schema_bytes

__all__ = ["LiveStream", "Subscription"]


_Item = Union[TaggedSample, LogEvent, TopicMessage]


class LiveStream(Listener):
    """The acquisition loop's listener that fans samples and events out to subscribers."""

    name = "live stream"

    def __init__(self, *, period_s: float = 0.1, capacity: int = 1200,
                 send_timeout_s: float = 2.0, max_subscribers: int = 2) -> None:
        self.period_s = period_s
        self.capacity = capacity                 # items: 1200 is a minute at 20 Hz
        self.send_timeout_s = send_timeout_s
        self.max_subscribers = max_subscribers
        self.dropped = 0                         # by subscribers that went or were too slow
        self._subs: tuple[Subscription, ...] = ()
        self._lock = threading.Lock()

    # -- the loop's side: one append per subscriber ----------------------------------------
    def on_sample(self, item: TaggedSample) -> None:
        for sub in self._subs:
            sub.box.put(item)

    def on_event(self, event: LogEvent) -> None:
        for sub in self._subs:
            sub.box.put(event)

    def publish(self, message: TopicMessage) -> None:
        """A message on a topic other than a sample's (``/calibration/progress``), from
        any thread; encoded in the subscribers' threads."""
        for sub in self._subs:
            sub.box.put(message)

    # -- subscribers --------------------------------------------------------------------
    def subscribe(self) -> "Subscription":
        """A new subscriber (the control request's result); refused past the limit."""
        with self._lock:
            if len(self._subs) >= self.max_subscribers:
                raise ControlError(f"already {self.max_subscribers} live-stream subscribers")
            sub = Subscription(self)
            self._subs = self._subs + (sub,)
        return sub

    def _remove(self, sub: "Subscription") -> None:
        with self._lock:
            self._subs = tuple(s for s in self._subs if s is not sub)
            self.dropped += sub.box.overflows + len(sub.box)     # and what it never got

    def status(self) -> dict[str, Any]:
        subs = self._subs
        return {"subscribers": len(subs),
                "dropped": self.dropped + sum(s.box.overflows for s in subs)}


def _header() -> dict[str, Any]:
    return {"format": "TOPIC\\tLOG_TIME_NS\\tJSON",
            "channels": [{"topic": c.topic, "schema_name": c.schema_name,
                          "schema": schema_bytes(c).decode()}
                         for c in CHANNELS + ON_DEMAND_CHANNELS]}


class Subscription(Stream):
    """One subscriber: its mailbox, and the loop that derives and writes its lines."""

    def __init__(self, stream: LiveStream) -> None:
        self.stream = stream
        self.box: Mailbox[_Item] = Mailbox(stream.capacity)
        self.header = _header()
        self._start: np.ndarray | None = None      # the last orientation, a warm start
        self._topics = [t.encode() for t in SAMPLE_TOPICS]
        self._drawn: object = None                 # the calibration the shoulder shows
        self._legs_ns: int | None = None           # the last legs drawn

    def run(self, conn: socket.socket, closing: threading.Event) -> None:
        conn.settimeout(self.stream.send_timeout_s)
        try:
            while not closing.wait(self.stream.period_s):
                items = self.box.drain()
                if items:
                    conn.sendall(self._lines(items))
        except OSError:            # gone, or not reading for send_timeout_s: dropped
            pass
        finally:
            self.stream._remove(self)

    def _lines(self, items: list[_Item]) -> bytes:
        out: list[bytes] = []
        batch: list[TaggedSample] = []
        for item in items:
            if isinstance(item, TaggedSample):
                if batch and item.cal is not batch[0].cal:
                    self._samples(batch, out)
                    batch = []
                batch.append(item)
                continue
            self._samples(batch, out)
            batch = []
            if isinstance(item, LogEvent):
                out.append(b"/daq/log\t%d\t%s\n" % (
                    item.t_wall_ns, log_message(item.level, item.message, item.t_wall_ns)))
            else:
                data = json.dumps(item.payload, separators=(",", ":")).encode()
                out.append(b"%s\t%d\t%s\n" % (item.topic.encode(), item.t_wall_ns, data))
        self._samples(batch, out)
        return b"".join(out)

    def _samples(self, batch: list[TaggedSample], out: list[bytes]) -> None:
        """The five messages of each sample, derived in one call (as the recorder does)."""
        if not batch:
            return
        from .derive import derive
        cal = batch[0].cal
        values, self._start = derive(cal, np.array([b.sample.counts for b in batch]),
                                     self._start)
        times = [int(b.sample.t_wall_ns) for b in batch]
        legs = set(scene.due(times, scene.LIVE_LEGS_HZ, self._legs_ns))
        for i, (item, derived) in enumerate(zip(batch, values)):
            s = item.sample
            t = times[i]
            for topic, data in zip(self._topics, sample_messages(
                    s.seq, s.counts, s.status, s.gap, t, derived, s.delay_ns)):
                out.append(b"%s\t%d\t%s\n" % (topic, t, data))
            if self._drawn is not cal:
                self._drawn = cal
                self._scene(out, t, scene.shoulder_update(cal.model, t, cal.version))
            if i in legs:
                self._legs_ns = t
                self._scene(out, t, scene.legs_update(
                    cal.model, derived.quaternion, derived.lengths_mm, derived.residual_mm, t,
                    lifetime_s=scene.legs_lifetime_s(scene.LIVE_LEGS_HZ)))

    @staticmethod
    def _scene(out: list[bytes], t: int, message: dict[str, Any]) -> None:
        out.append(b"%s\t%d\t%s\n" % (scene.SCENE_TOPIC.encode(), t, scene.to_bytes(message)))
