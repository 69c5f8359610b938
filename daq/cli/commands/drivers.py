"""daqctl commands: ``drivers`` (what is installed) and ``emulate-board`` (a board on a pty)."""

from __future__ import annotations

import argparse
import json

from ...errors import CliError


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Add this module's commands to ``daqctl``."""
    p = sub.add_parser("drivers", help="list the installed driver plugins",
                       description="List the drivers of the entry-point group daq.drivers, "
                                   "whether each one loads, and its first docstring line.")
    p.add_argument("--json", action="store_true", help="one JSON object per driver, one per line")
    p.set_defaults(func=_cmd_drivers)

    e = sub.add_parser(
        "emulate-board", help="emulate the ADC board on a pseudo-terminal",
        description="Stream the board's frames (spec 5) on a pseudo-terminal reachable "
                    "through a symlink, from a simulated shoulder or a CSV/MCAP file of "
                    "counts, with fault injection; or act as an SLCAN serial-CAN adapter. "
                    "Runs until interrupted.")
    e.add_argument("--framing", choices=("binary", "ascii", "slcan"), default="binary",
                   help="binary (spec 5.1, default), ascii (5.2), or slcan: a LAWICEL "
                        "serial-CAN adapter carrying 5.3 frames")
    e.add_argument("--link", required=True, metavar="PATH",
                   help="symlink to create, pointing at the pty (like /dev/serial/by-id/...)")
    e.add_argument("--from", dest="source", metavar="FILE",
                   help="counts from a CSV (t_s,c1..c4) or MCAP session instead of a simulation")
    e.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="samples per second (default: the model's, 20)")
    e.add_argument("--seed", type=int, default=0, help="simulation and fault seed (0)")
    e.add_argument("--truth", default="", metavar="NAME=V,...",
                   help="true parameters of the simulated shoulder, e.g. d03=100.7,S3=3.731")
    e.add_argument("--model", metavar="FILE", help="model TOML for the simulation")
    e.add_argument("--count", type=int, metavar="N", help="stop sending after N samples")
    e.add_argument("--start-delay", type=float, default=0.0, metavar="S",
                   help="wait S seconds after creating the link before streaming (0)")
    e.add_argument("--baud", type=int, metavar="N",
                   help="pace bytes as a serial line of N baud would (8N1); default: "
                        "as fast as the pty takes them")
    e.add_argument("--frame-id", type=lambda s: int(s, 0), default=0x181, metavar="ID",
                   help="CAN identifier for --framing slcan (0x181)")
    g = e.add_argument_group("faults")
    g.add_argument("--garbage-rate", type=float, default=0.0, metavar="P",
                   help="probability of noise bytes before a frame")
    g.add_argument("--corrupt-rate", type=float, default=0.0, metavar="P",
                   help="probability a frame is sent with a byte altered")
    g.add_argument("--truncate-rate", type=float, default=0.0, metavar="P",
                   help="probability a frame is cut short (serial framings)")
    g.add_argument("--drop-rate", type=float, default=0.0, metavar="P",
                   help="probability a sample is never sent")
    g.add_argument("--unplug-after", type=float, metavar="S",
                   help="remove the pty and the link after S seconds of streaming")
    g.add_argument("--replug-after", type=float, default=1.0, metavar="S",
                   help="bring a new pty back behind the link S seconds later (1)")
    g.add_argument("--unplug-count", type=int, default=1, metavar="N",
                   help="how many times to unplug (1; 0 = every --unplug-after seconds)")
    e.add_argument("--sent-log", metavar="FILE",
                   help="write each sample's fate (sent/dropped/corrupted/truncated/unsent) "
                        "as JSON lines")
    e.set_defaults(func=_cmd_emulate)


def _cmd_drivers(args: argparse.Namespace) -> int:
    from drivers.base import DriverNotAvailable, available_drivers, load_driver

    found = available_drivers()
    if not found:
        raise CliError("no drivers installed (entry-point group daq.drivers is empty)")
    width = max(len(n) for n in found)
    twidth = max(len(t) for t in found.values())
    for name, target in sorted(found.items()):
        try:
            cls = load_driver(name)
            doc = (cls.__doc__ or "").strip().splitlines()
            status, summary = "ok", doc[0] if doc else ""
        except DriverNotAvailable as exc:
            status, summary = "unavailable", str(exc)
        if args.json:
            print(json.dumps({"name": name, "target": target, "status": status,
                              "summary": summary}))
        else:
            print(f"{name:<{width}}  {status:<11}  {target:<{twidth}}  {summary}")
    return 0


def _cmd_emulate(args: argparse.Namespace) -> int:
    from calib.simulate import parse_truth
    from drivers.emulator import (BoardEmulator, EmulatorFaults, frames_from_counts,
                                  frames_from_simulation, install_signal_handlers, report)

    for name in ("garbage_rate", "corrupt_rate", "truncate_rate", "drop_rate"):
        v = getattr(args, name)
        if not 0.0 <= v <= 1.0:
            raise CliError(f"--{name.replace('_', '-')}: {v} is not a probability in [0, 1]",
                           exit_code=2)
    if args.rate is not None and not args.rate > 0:
        raise CliError(f"--rate: {args.rate} must be > 0", exit_code=2)
    if args.baud is not None and not args.baud > 0:
        raise CliError(f"--baud: {args.baud} must be > 0", exit_code=2)
    try:
        truth = parse_truth(args.truth)
    except ValueError as exc:
        raise CliError(f"--truth: {exc}", exit_code=2) from None
    if args.source:
        from ...rawfile import RawFileError, read_raw
        try:
            raw = read_raw(args.source)
        except RawFileError as exc:              # file and line named
            raise CliError(str(exc)) from None
        frames = frames_from_counts(raw.counts, raw.seq, raw.status)
        rate = args.rate or 20.0
    else:
        from calib.model import default_model, load_file
        try:
            model = load_file(args.model) if args.model else default_model()
            rate = args.rate or model.rate_hz
            frames = frames_from_simulation(args.seed, rate, truth, model)
        except ValueError as exc:                # ModelError: file and key named
            raise CliError(str(exc)) from None
    faults = EmulatorFaults(garbage_rate=args.garbage_rate, corrupt_rate=args.corrupt_rate,
                            truncate_rate=args.truncate_rate,
                            drop_rate=args.drop_rate, unplug_after_s=args.unplug_after,
                            replug_after_s=args.replug_after, unplug_count=args.unplug_count)
    log = open(args.sent_log, "w", encoding="utf-8") if args.sent_log else None
    try:
        emu = BoardEmulator(frames, args.framing, args.link, rate, faults=faults,
                            seed=args.seed, sent_log=log, count=args.count,
                            frame_id=args.frame_id, start_delay_s=args.start_delay,
                            baud=args.baud)
        try:
            emu.open()
        except OSError as exc:                   # the link cannot be made
            raise CliError(f"--link {args.link}: {exc.strerror or exc}") from None
        install_signal_handlers(emu)
        report(f"{args.framing} at {emu.rate_hz:g} Hz on {args.link}"
               + (f" from {args.source}" if args.source else " (simulated shoulder)"))
        emu.run()
        report(f"stopped after {emu.sent} samples")
    finally:
        if log is not None:
            log.close()
    return 0
