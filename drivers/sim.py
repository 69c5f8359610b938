"""The ``sim`` driver: the simulated shoulder (calib.simulate) streamed in real time.

Sample ``k`` is due at ``t0 + k / rate_hz`` on the monotonic clock (deadlines, not
sleeps, so the rate does not drift); ``seq`` counts every sample the board would have
made, dropped ones included, and wraps at 65536. Everything a sample holds (counts,
drops, spikes) is a function of ``seed`` alone, not of how the stream is cut into the
blocks it is generated in; only the arrival times are real. A block holds 5 s of
samples (at most 1000), so the simulation's per-call overhead is paid every 5 s, and
it is generated before the wait for its first sample, out of the idle time rather
than that sample's latency.

``[driver]`` keys: ``seed`` (0), ``rate_hz`` (the model's), ``truth`` (a table of
spec parameter names -> true values, a replaced sensor), ``model`` (a model TOML path;
default the blueprint), ``noise_V_rms`` (the model's), ``realtime`` (true; false
streams as fast as read() is called), ``speed`` (1: with ``realtime``, the stream runs
this many times faster than real time; the samples are the same), ``start_seq`` (0),
``motion`` (``"hand"``: an operator's random moves; ``"task"``: a robot's cycle through
``waypoints``, a list of [tilt, direction, swivel] in degrees, default
calib.simulate.TASK_WAYPOINTS) and ``faults``:

========================  ==================================================================
``drop_rate``             probability a sample is lost (seq still advances)
``dead_channel``          1..4: that channel reads 0 (open coil)
``saturated_channel``     1..4: that channel reads 4095 (over-range)
``flag_status``           true: dead/saturated channels set their status bit, as the board does
``spike_rate``            probability a sample has one channel off by ``spike_counts``
``spike_counts``          size of a spike (400), clipped to 0..4095
``hang_after_s``          read() blocks (until close) once this much stream time has passed
========================  ==================================================================
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Mapping, Sequence

import numpy as np

from .base import DriverConfigError, Driver, Frame, check_keys

if TYPE_CHECKING:
    from calib.model import ShoulderModel

__all__ = ["SimFaults", "SimDriver"]

_SEQ_MODULUS = 65536
#: Samples generated at a time: this many seconds' worth, at most ``_BLOCK_MAX``.
_BLOCK_S = 5.0
_BLOCK_MAX = 1000
#: Waits up to this long (s) sleep instead of waiting on the close lock: a wake-up from
#: ``time.sleep`` costs about 30-45 us less CPU than one from ``Lock.acquire(timeout=)``
#: (108 vs 137 us in bench/bench_driver_cpu.py's floors on a 2-core VM), 20 times a second.
_SHORT_WAIT_S = 0.1


@dataclass(frozen=True)
class SimFaults:
    """Fault injection for the ``sim`` driver; see the module docstring."""

    drop_rate: float = 0.0
    dead_channel: int | None = None
    saturated_channel: int | None = None
    flag_status: bool = True
    spike_rate: float = 0.0
    spike_counts: int = 400
    hang_after_s: float | None = None

    KEYS: ClassVar[dict[str, type | tuple[type, ...]]] = {
        "drop_rate": (int, float), "dead_channel": int, "saturated_channel": int,
        "flag_status": bool, "spike_rate": (int, float), "spike_counts": int,
        "hang_after_s": (int, float)}

    @classmethod
    def from_config(cls, table: Mapping[str, Any]) -> "SimFaults":
        """Check the ``[driver.faults]`` table; errors name ``driver.faults.<key>``."""
        if not isinstance(table, Mapping):
            raise DriverConfigError(f"driver.faults: expected a table, got {table!r}")
        check_keys("sim", table, cls.KEYS, prefix="driver.faults")
        for key in ("drop_rate", "spike_rate"):
            v = table.get(key, 0.0)
            if not 0.0 <= v < 1.0:
                raise DriverConfigError(f"driver.faults.{key}: {v!r} is not a probability in [0, 1)")
        for key in ("dead_channel", "saturated_channel"):
            if key in table and table[key] not in (1, 2, 3, 4):
                raise DriverConfigError(f"driver.faults.{key}: {table[key]!r} is not a channel 1..4")
        if "spike_counts" in table and not 0 < table["spike_counts"] <= 4095:
            raise DriverConfigError(
                f"driver.faults.spike_counts: {table['spike_counts']!r} outside 1..4095")
        hang = table.get("hang_after_s")
        if hang is not None and not (math.isfinite(hang) and hang >= 0):
            raise DriverConfigError(f"driver.faults.hang_after_s: {hang!r} is not a time >= 0")
        values: dict[str, Any] = {k: (float(v) if cls.KEYS[k] == (int, float) else v)
                                  for k, v in table.items()}
        return cls(**values)

    def apply(self, counts: np.ndarray, rng: np.random.Generator
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Faulty copies of ``counts`` (n, 4): (counts, status (n,), kept mask (n,)).

        Draws three uniforms per sample, in sample order, whatever the settings: enabling
        one fault does not change where another strikes, and applying it to a stream
        in blocks of any size gives what applying it to the whole stream gives.
        """
        n = len(counts)
        counts = counts.copy()
        status = np.zeros(n, dtype=np.int64)
        u = rng.random((n, 3))
        drop_u, spike_u = u[:, 0], u[:, 1]
        pick = (u[:, 2] * 8).astype(np.int64)          # 8 equally likely: channel and sign
        spike_ch, spike_sign = pick >> 1, 2 * (pick & 1) - 1
        hit = spike_u < self.spike_rate
        counts[hit, spike_ch[hit]] += spike_sign[hit] * self.spike_counts
        np.clip(counts, 0, 4095, out=counts)
        for ch, value in ((self.dead_channel, 0), (self.saturated_channel, 4095)):
            if ch is not None:
                counts[:, ch - 1] = value
                if self.flag_status:
                    status |= 1 << (ch - 1)
        return counts, status, drop_u >= self.drop_rate


def _motion_of(config: Mapping[str, Any]) -> tuple[str, list[list[float]] | None]:
    """``motion`` and ``waypoints`` checked (their shape; reachability is the motion's);
    errors name ``driver.motion`` or ``driver.waypoints[i]``."""
    from calib.simulate import MOTIONS

    motion = config.get("motion", "hand")
    if motion not in MOTIONS:
        raise DriverConfigError(f"driver.motion: {motion!r} is not a motion (expected one "
                                f"of: {', '.join(MOTIONS)})")
    if "waypoints" not in config:
        return motion, None
    if motion != "task":
        raise DriverConfigError('driver.waypoints: only with motion = "task"')
    waypoints = config["waypoints"]
    if len(waypoints) < 2:
        raise DriverConfigError(f"driver.waypoints: expected at least two waypoints, got "
                                f"{len(waypoints)}")
    for i, w in enumerate(waypoints):
        if not (isinstance(w, list) and len(w) == 3 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                for v in w)):
            raise DriverConfigError(f"driver.waypoints[{i}]: expected [tilt, direction, "
                                    f"swivel] in degrees, got {w!r}")
    return motion, [[float(v) for v in w] for w in waypoints]


class SimDriver(Driver):
    """The simulated shoulder (calib.simulate), streamed in real time as the board would."""

    name = "sim"
    seq_modulus = _SEQ_MODULUS
    KEYS: dict[str, type | tuple[type, ...]] = {
        "seed": int, "rate_hz": (int, float), "truth": dict, "model": str,
        "noise_V_rms": (int, float), "realtime": bool, "speed": (int, float),
        "start_seq": int, "faults": dict, "motion": str, "waypoints": list}

    def __init__(self, *, seed: int = 0, rate_hz: float | None = None,
                 truth: Mapping[str, float] | None = None,
                 model: "ShoulderModel | str | None" = None,
                 noise_V_rms: float | None = None, realtime: bool = True, speed: float = 1.0,
                 start_seq: int = 0, faults: SimFaults | None = None, motion: str = "hand",
                 waypoints: "Sequence[Sequence[float]] | None" = None) -> None:
        from calib.model import default_model, load_file
        from calib.simulate import SimulatedShoulder

        if model is None:
            base = default_model()
        else:
            base = load_file(model) if isinstance(model, str) else model
        self.truth = dict(truth or {})
        self._shoulder = SimulatedShoulder(base.with_values(self.truth), seed=seed,
                                           rate_hz=rate_hz, noise_V_rms=noise_V_rms,
                                           motion=motion, waypoints=waypoints)
        self.motion = motion
        self.seed = seed
        self.faults = faults or SimFaults()
        self.realtime = realtime
        self.speed = float(speed)
        self._rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5EED]))
        self._seq0 = start_seq
        self._block = max(1, min(_BLOCK_MAX, int(_BLOCK_S * self._shoulder.rate_hz)))
        self._queue: list[tuple[Frame, bool]] = []
        self._k = 0                      # samples generated so far (dropped ones too)
        self._t0: float | None = None
        # held until close() releases it: a long wait, acquire(timeout=...), is a sleep
        # that close() ends at once (short ones are plain sleeps, see _sleep)
        self._closed = threading.Lock()
        self._closed.acquire()
        super().__init__(rate_hz=self._shoulder.rate_hz)

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> "SimDriver":
        from calib.model import ModelError, default_model, load_file

        check_keys(cls.name, config, cls.KEYS)
        rate = config.get("rate_hz")
        if rate is not None and not (math.isfinite(rate) and 0 < rate <= 100_000):
            raise DriverConfigError(f"driver.rate_hz: {rate!r} is not a rate in (0, 100000] Hz")
        noise = config.get("noise_V_rms")
        if noise is not None and not (math.isfinite(noise) and noise >= 0):
            raise DriverConfigError(f"driver.noise_V_rms: {noise!r} is not a voltage >= 0")
        speed = config.get("speed", 1.0)
        if not (math.isfinite(speed) and 0 < speed <= 1000):
            raise DriverConfigError(f"driver.speed: {speed!r} is not a factor in (0, 1000]")
        if not 0 <= config.get("start_seq", 0) < _SEQ_MODULUS:
            raise DriverConfigError(f"driver.start_seq: {config['start_seq']!r} outside 0..65535")
        truth = config.get("truth", {})
        for name, value in truth.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise DriverConfigError(f"driver.truth.{name}: expected a number, got {value!r}")
        faults = SimFaults.from_config(config.get("faults", {}))
        motion, waypoints = _motion_of(config)
        try:
            model = load_file(config["model"]) if "model" in config else default_model()
        except ModelError as exc:
            raise DriverConfigError(f"driver.model: {exc}") from None
        try:
            model.with_values(truth)
        except ModelError as exc:
            raise DriverConfigError(f"driver.truth: {exc}") from None
        try:
            return cls(seed=config.get("seed", 0), rate_hz=rate, truth=truth, model=model,
                       noise_V_rms=noise, realtime=config.get("realtime", True), speed=speed,
                       start_seq=config.get("start_seq", 0), faults=faults, motion=motion,
                       waypoints=waypoints)
        except ValueError as exc:        # waypoints outside the true model's workspace
            raise DriverConfigError(f"driver.{exc}") from None

    def describe(self) -> str:
        truth = ",".join(f"{k}={v:g}" for k, v in self.truth.items())
        return (f"sim seed={self.seed} rate={self.rate_hz:g} Hz"
                + (f" x{self.speed:g}" if self.speed != 1.0 else "")
                + (f" {self.motion} motion" if self.motion != "hand" else "")
                + (f" truth {truth}" if truth else ""))

    def _refill(self) -> None:
        sim = self._shoulder.take(self._block)
        counts, status, kept = self.faults.apply(sim.counts, self._rng)
        self._queue = [
            (Frame((c[0], c[1], c[2], c[3]), (self._seq0 + self._k + j) % _SEQ_MODULUS, s), keep)
            for j, (c, s, keep) in enumerate(zip(counts.tolist(), status.tolist(), kept.tolist()))]
        self._queue.reverse()            # pop() from the end is O(1)

    def _sleep(self, seconds: float | None) -> bool:
        """Wait ``seconds`` (None: until close); True if the driver was closed.

        A wait of at most :data:`_SHORT_WAIT_S` (the pacing at 10 Hz and up) is a plain
        ``time.sleep``, which close() ends at its end; a longer one blocks on the held
        lock, which close() releases at once."""
        if seconds is not None and seconds <= _SHORT_WAIT_S:
            time.sleep(max(seconds, 0.0))
            return self._is_shutdown
        if seconds is None:
            closed = self._closed.acquire()
        else:
            closed = self._closed.acquire(timeout=max(seconds, 0.0))
        if closed:
            self._closed.release()      # closed stays closed for any other waiter
        return closed

    def _read_internal(self, timeout: float | None) -> Frame | None:
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = now
        deadline = None if timeout is None else now + timeout
        hang = self.faults.hang_after_s
        while not self._is_shutdown:
            rel = self._k / self.rate_hz
            if hang is not None and rel >= hang:
                self.emit("warning", f"sim: hang_after_s={hang:g} fault: read() now blocks")
                self._sleep(None)
                return None
            if not self._queue:
                self._refill()           # before the wait: it delays no sample
            if self.realtime:
                due = self._t0 + rel / self.speed
                now = time.monotonic()
                if deadline is not None and due > deadline:
                    self._sleep(deadline - now)
                    return None
                if due > now and self._sleep(due - now):
                    return None          # closed while waiting
            frame, kept = self._queue.pop()
            self._k += 1
            if kept:
                return frame
        return None

    def _close_internal(self) -> None:
        self._closed.release()
