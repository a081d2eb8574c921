"""``avoidctl radar``: print the frames of a radar port or of a recorded capture.

::

    avoidctl radar --port /dev/ttyUSB1 --protocol ti-mmwave [--baud N] [--json]
                   [--frames N] [--duration S]
    avoidctl radar --file capture.dat --protocol ti-mmwave [--json] [--raw-points]

One line per frame: readable text, or with ``--json`` one object per line,
``{"t", "seq", "targets": [{"range_m", "azimuth_deg", "elevation_deg", "velocity_mps",
"snr_db"}]}`` with ``null`` for unknown values; ``t`` is seconds since the command started
(receipt time for a port, decoding time for a file). The counts come last (frames printed;
the decoder's accepted, rejected and dropped frames and skipped bytes): a text line, or with
``--json`` one ``{"summary": {...}}`` object, so every line stays JSON. ``--port`` runs until
Ctrl-C, ``--frames`` or ``--duration``; the reader reopens a lost port by itself (watch the
``radar.port_lost`` warnings on stderr).

Exit codes: 0 done, 2 usage (unknown protocol included), 1 the port or file cannot be read.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from avoidd._aio import wait_for
from avoidd.cli._common import positive_float, positive_int
from avoidd.errors import SensorError
from avoidd.sensors.radar import RadarFrame, RadarReader, RadarTarget, decoder_for, protocol_names

_FILE_CHUNK = 65536


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "radar", help="print the frames of a radar port or capture",
        description="Decode a radar serial port (or a recorded capture) and print its frames.",
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--port", help="serial port to read, e.g. /dev/ttyUSB0")
    source.add_argument("--file", type=Path, metavar="CAPTURE",
                        help="decode a recording of the raw UART bytes instead of a port")
    parser.add_argument("--protocol", required=True, choices=protocol_names(),
                        help="radar protocol")
    parser.add_argument("--baud", type=positive_int,
                        help="baud rate (default: the protocol's usual rate)")
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    parser.add_argument("--frames", type=positive_int, metavar="N", help="stop after N frames")
    parser.add_argument("--duration", type=positive_float, metavar="S",
                        help="stop after S seconds")
    parser.add_argument("--raw-points", action="store_true",
                        help="ti-mmwave: one target per point instead of per cluster")
    parser.set_defaults(handler=run)




def run(args: argparse.Namespace) -> int:
    options: dict[str, Any] = {}
    if args.raw_points:
        if args.protocol != "ti-mmwave":
            print("avoidctl radar: --raw-points applies to ti-mmwave only", file=sys.stderr)
            return 2
        options["cluster_eps_m"] = None
    printer = _Printer(json_lines=args.json, t0=time.monotonic())
    if args.file is not None:
        return _run_file(args, options, printer)
    return _run_port(args, options, printer)


def _run_file(args: argparse.Namespace, options: dict[str, Any], printer: _Printer) -> int:
    decoder = decoder_for(args.protocol, **options)
    deadline = None if args.duration is None else printer.t0 + args.duration
    try:
        with args.file.open("rb") as capture:
            while chunk := capture.read(_FILE_CHUNK):
                for frame in decoder.feed(chunk, time.monotonic()):
                    printer.frame(frame)
                    if args.frames is not None and printer.count >= args.frames:
                        break
                if (args.frames is not None and printer.count >= args.frames) or (
                    deadline is not None and time.monotonic() >= deadline
                ):
                    break
    except OSError as err:
        print(f"avoidctl radar: cannot read {args.file}: {err.strerror or err}", file=sys.stderr)
        return 1
    stats = decoder.stats
    printer.summary(accepted=stats.accepted, rejected=stats.rejected, dropped=stats.dropped,
                    skipped_bytes=stats.skipped_bytes, undecoded_bytes=decoder.buffered)
    return 0


def _run_port(args: argparse.Namespace, options: dict[str, Any], printer: _Printer) -> int:
    readers: list[RadarReader] = []
    try:
        asyncio.run(_stream(args, options, printer, readers.append))
    except SensorError as err:
        print(f"avoidctl radar: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        pass  # Ctrl-C is the normal way to stop; the reader closed on the way out
    if readers:
        stats = readers[0].stats
        printer.summary(accepted=stats.decoder.accepted, rejected=stats.decoder.rejected,
                        dropped=stats.decoder.dropped, skipped_bytes=stats.decoder.skipped_bytes,
                        queue_dropped=stats.queue_dropped, port_lost=stats.port_lost)
    return 0


async def _stream(
    args: argparse.Namespace,
    options: dict[str, Any],
    printer: _Printer,
    keep: Callable[[RadarReader], None],
) -> None:
    reader = RadarReader(args.port, args.protocol, baud=args.baud, decoder_options=options)
    async with reader:
        keep(reader)

        async def consume() -> None:
            async for frame in reader:
                printer.frame(frame)
                if args.frames is not None and printer.count >= args.frames:
                    return

        with contextlib.suppress(asyncio.TimeoutError):  # --duration elapsed
            await wait_for(consume(), timeout=args.duration)


class _Printer:
    def __init__(self, *, json_lines: bool, t0: float) -> None:
        self.json_lines = json_lines
        self.t0 = t0
        self.count = 0

    def frame(self, frame: RadarFrame) -> None:
        self.count += 1
        t = frame.t_rx - self.t0
        if self.json_lines:
            line = json.dumps({"t": round(t, 6), "seq": frame.seq,
                               "targets": [_target_json(x) for x in frame.targets]})
        else:
            described = "; ".join(_target_text(x) for x in frame.targets)
            line = f"#{frame.seq} t={t:.3f}s {len(frame.targets)} target(s)"
            line += f": {described}" if described else ""
        print(line, flush=True)

    def summary(self, **counts: int) -> None:
        counts = {"printed": self.count, **counts}
        if self.json_lines:
            print(json.dumps({"summary": counts}), flush=True)
        else:
            print(", ".join(f"{k.replace('_', ' ')}: {v}" for k, v in counts.items()), flush=True)


def _deg(rad: float | None) -> float | None:
    return None if rad is None else round(math.degrees(rad), 4)


def _round(value: float | None) -> float | None:
    return None if value is None else round(value, 6)


def _target_json(t: RadarTarget) -> dict[str, float | None]:
    return {
        "range_m": _round(t.range_m),
        "azimuth_deg": _deg(t.azimuth_rad),
        "elevation_deg": _deg(t.elevation_rad),
        "velocity_mps": _round(t.velocity_mps),
        "snr_db": _round(t.snr_db),
    }


def _target_text(t: RadarTarget) -> str:
    def fmt(value: float | None, spec: str, unit: str) -> str:
        return "?" if value is None else f"{value:{spec}}{unit}"

    return (f"{t.range_m:.2f} m az {math.degrees(t.azimuth_rad):+.1f}° "
            f"el {fmt(_deg(t.elevation_rad), '+.1f', '°')} "
            f"v {fmt(t.velocity_mps, '+.2f', ' m/s')} snr {fmt(t.snr_db, '.1f', ' dB')}")
