"""The five messages of one sample, as the compact JSON bytes the session stores.

The session writer emits five messages for every sample (``/lvdt/raw`` and the four
derived channels of :mod:`daq.schemas`) at 20 Hz all day. Building five dicts and
encoding them costs about 18 us a sample; formatting the fixed shapes directly costs
about 5 us, and the writer runs with cold caches every chunk, where the difference
grows. The bytes are exactly what ``json.dumps(payload, separators=(",", ":"))``
gives for the same payload (floats by ``repr``, as the json module does), which
``tests/test_payloads.py`` checks field by field; the values come from
:func:`daq.daemon.derive.derive` and are finite.
"""

from __future__ import annotations

import json
from typing import Any, Sequence

from .schemas import LOG_LEVELS, RAW_TOPIC, time_obj

__all__ = ["SAMPLE_TOPICS", "sample_messages", "log_message"]

#: The channels of :func:`sample_messages`' payloads, in its order.
SAMPLE_TOPICS = (RAW_TOPIC, "/lvdt/length", "/shoulder/tf", "/shoulder/orientation",
                 "/shoulder/consistency")


def sample_messages(seq: int, counts: Sequence[int], status: int, gap: int, t_ns: int,
                    derived: Any, delay_ns: int = 0) -> tuple[bytes, bytes, bytes, bytes, bytes]:
    """The payloads of one sample on :data:`SAMPLE_TOPICS`, in that order.

    ``derived`` is a :class:`daq.daemon.derive.Derived`; ``t_ns`` the sample's log time (ns
    since the epoch), which the transform carries as its ``timestamp``; ``delay_ns``
    how much later than that the host read it (``Sample.delay_ns``): the raw message
    carries the arrival, ``t_ns + delay_ns``, as ``arrival``.
    """
    c1, c2, c3, c4 = (int(c) for c in counts)
    l1, l2, l3, l4 = derived.lengths_mm
    qx, qy, qz, qw = derived.quaternion
    a, b, g = derived.zyz_deg
    r1, r2, r3, r4 = derived.residual_mm
    version = derived.calibration_version
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    a_sec, a_nsec = divmod(int(t_ns) + int(delay_ns), 1_000_000_000)
    quat = f'{{"x":{qx!r},"y":{qy!r},"z":{qz!r},"w":{qw!r}}}'
    return (
        f'{{"seq":{seq},"counts":[{c1},{c2},{c3},{c4}],"status":{int(status)},'
        f'"gap":{int(gap)},"arrival":{{"sec":{a_sec},"nsec":{a_nsec}}}}}'.encode(),
        f'{{"seq":{seq},"lengths_mm":[{l1!r},{l2!r},{l3!r},{l4!r}]}}'.encode(),
        f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"parent_frame_id":"base",'
        f'"child_frame_id":"end_plate","translation":{{"x":0.0,"y":0.0,"z":0.0}},'
        f'"rotation":{quat}}}'.encode(),
        f'{{"seq":{seq},"quaternion":{quat},"zyz_deg":{{"alpha":{a!r},"beta":{b!r},'
        f'"gamma":{g!r}}},"converged":{"true" if derived.converged else "false"}}}'.encode(),
        f'{{"seq":{seq},"consistency_mm":{derived.consistency_mm!r},'
        f'"residual_mm":[{r1!r},{r2!r},{r3!r},{r4!r}],'
        f'"calibration_version":{"null" if version is None else int(version)}}}'.encode(),
    )


def log_message(level: str, message: str, t_ns: int, name: str = "daqd") -> bytes:
    """A ``/daq/log`` payload (``foxglove.Log``); ``level``: debug, info, warning, error,
    fatal."""
    return json.dumps({"timestamp": time_obj(t_ns), "level": LOG_LEVELS.get(level, 0),
                       "message": message, "name": name, "file": "", "line": 0},
                      separators=(",", ":")).encode()
