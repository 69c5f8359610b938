"""The 3D scenes' cost in a session file: bytes per message and the size of a session.

Writes simulated 20 Hz sessions with daqd's own session writer (zstd chunks closed every
``chunk_seconds``, 0.75 s, as the recorder does) and compares the file of today's
channels with the same file plus ``/shoulder/scene`` (the static shoulder at the start,
the legs at 1 Hz and at 5 Hz) and, for a capture session during a live job, plus
``/calibration/guide`` (the ghost and the arrow with the legs, the map every
``GUIDE_MAP_PERIOD_S``). The scene channels are registered on demand, as the recorder
registers ``/calibration/progress``. Run ``python -m bench.bench_scene [--seconds S]
[--write]``; ``--write`` rewrites the ``## 3D scenes in sessions`` section of
docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import tempfile
from pathlib import Path

import numpy as np

from calib.guide import PoseGuide
from calib.model import default_model
from calib.simulate import SimulatedShoulder
from daq import scene
from daq.daemon.calibration_in_force import ActiveCalibration
from daq.daemon.derive import derive
from daq.session.writer import SessionContext, SessionWriter
from drivers.base import Sample

from .publish import machine, write_section

SECTION = "## 3D scenes in sessions"
RATE = 20
CHUNK = 15                      # samples per 0.75 s chunk at 20 Hz
T0 = 1_797_000_000_000_000_000
TRUTH = default_model().with_values({"d03": 100.7})


def session(seconds: float, legs_hz: float | None, guide: bool) -> tuple[int, dict[str, int]]:
    """A session's file size, and the largest message per scene kind (bytes)."""
    model = TRUTH
    cal = ActiveCalibration(model, 1, json.dumps({"version": 1}), "bench")
    sim = SimulatedShoulder(model, seed=1)
    g = PoseGuide(model, "offsets") if guide else None
    sizes: dict[str, int] = {}

    def put(w: SessionWriter, topic: str, kind: str, t: int, msg: dict) -> None:
        sizes[kind] = max(sizes.get(kind, 0), len(scene.to_bytes(msg)))
        w.write_message(topic, t, msg)

    with tempfile.TemporaryDirectory() as d:
        w = SessionWriter(Path(d), "bench", SessionContext("bench", "", "sim", "", 1, "{}"),
                          fsync="none", start_ns=T0)
        w.open()
        start, last_leg, last_map, seq = None, None, None, 0
        if legs_hz:
            put(w, scene.SCENE_TOPIC, "shoulder (static)", T0, scene.shoulder_update(model, T0, 1))
        for _ in range(int(seconds * RATE) // CHUNK):
            s = sim.take(CHUNK)
            derived, start = derive(cal, s.counts, start)
            t = T0 + np.round(s.t_s * 1e9).astype(np.int64)
            for k in range(CHUNK):
                w.write_sample(Sample(tuple(int(c) for c in s.counts[k]), seq & 0xFFFF, 0,
                                      int(t[k]), int(t[k])), derived[k])
                seq += 1
            if g is not None:
                g.add(s.counts)
                state = g.state()
            if legs_hz:
                for k in scene.due(t, legs_hz, last_leg):
                    v, tk = derived[k], int(t[k])
                    put(w, scene.SCENE_TOPIC, "legs", tk,
                        scene.legs_update(model, v.quaternion, v.lengths_mm, v.residual_mm, tk,
                                          lifetime_s=scene.legs_lifetime_s(legs_hz)))
                    last_leg = tk
                    if g is not None:
                        view = scene.guide_view(g, state, model)
                        put(w, scene.GUIDE_TOPIC, "guide ghost + arrow", tk,
                            scene.guide_target_update(model, view, v.quaternion, tk))
                        if last_map is None or tk - last_map >= scene.GUIDE_MAP_PERIOD_S * 1e9:
                            put(w, scene.GUIDE_TOPIC, f"guide map ({state.kept} kept poses)",
                                tk, scene.guide_map_update(model, view, tk))
                            last_map = tk
            w.flush()
        info = w.close()
        return sum((Path(d) / f).stat().st_size for f in info.files), sizes



def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--job-seconds", type=float, default=120.0)
    ap.add_argument("--write", action="store_true")
    a = ap.parse_args()
    base, _ = session(a.seconds, None, False)
    rows = [("today's channels", base, {})]
    for hz in (scene.RECORDED_LEGS_HZ, scene.LIVE_LEGS_HZ):
        size, kinds = session(a.seconds, hz, False)
        rows.append((f"+ /shoulder/scene, legs at {hz:g} Hz", size, kinds))
    job_base, _ = session(a.job_seconds, None, False)
    job, job_kinds = session(a.job_seconds, scene.RECORDED_LEGS_HZ, True)
    per: dict[str, int] = {}
    for _, _, kinds in rows + [("", 0, job_kinds)]:
        per.update(kinds)
    maps = [k for k in per if k.startswith("guide map")]       # the first and the largest
    for k in maps[1:-1]:
        del per[k]
    lines = [SECTION, "",
             f"{machine()}, {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC; "
             f"`bench/bench_scene.py --seconds {a.seconds:g} --job-seconds {a.job_seconds:g}`: "
             "simulated 20 Hz sessions written by daqd's session writer (zstd, a chunk "
             "every 0.75 s), the scene channels registered on demand as the recorder does "
             "(a real daemon's session: the next section).", "",
             f"| session ({a.seconds:g} s) | file size | ratio |", "|---|---|---|"]
    lines += [f"| {name} | {size / 1e6:.3f} MB | {size / base:.3f} |" for name, size, _ in rows]
    lines += ["", f"A capture session during a live job ({a.job_seconds:g} s): today's channels "
              f"{job_base / 1e6:.3f} MB; with the legs at 1 Hz and `/calibration/guide` (ghost "
              f"and arrow at 1 Hz, the map every {scene.GUIDE_MAP_PERIOD_S:g} s) "
              f"{job / 1e6:.3f} MB, {job / job_base:.3f}x.", "",
              "| message | JSON bytes (largest) |", "|---|---|"]
    lines += [f"| {k} | {v:,} |" for k, v in per.items()]
    text = "\n".join(lines) + "\n"
    print(text)
    if a.write:
        write_section(SECTION, text)


if __name__ == "__main__":
    main()
