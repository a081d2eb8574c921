"""The simulator's main loop: fixed-step physics paced against the wall clock.

Simulated time advances in steps of ``STEP_S`` (20 ms, 50 Hz); step ``k`` is due at wall time
``k · STEP_S / speed_factor`` after start. Between steps the loop waits on the UDP socket
(and on stdin with ``--exit-on-stdin-eof``) with :mod:`selectors`; datagrams are handled at
once, so their effect starts with the next step. Hence every PX4 timeout expressed in
simulated time (offboard loss, auto-disarm, hold times) scales with the speed factor, and a
run is deterministic given the seed and the step at which each command arrived.

If the machine cannot keep up (more than ``MAX_CATCH_UP`` steps behind) the backlog is
dropped and simulated time slips against the wall clock; the status file counts the slips
(``lag_events``) so that a test can tell.

The status file is rewritten atomically (``os.replace``) about ten times a second of wall
time and once more at exit; SIGTERM and SIGINT end the loop cleanly.

With a world (``RunOptions.world``: ``--scene``) the world's sensors
(:class:`sitl.world.sim_world.SimWorld`) are made before the first status write, so its
``"world"`` entry (radar link, camera URL and ``[camera]`` table) is there as soon as the
process listens, and are stepped after every physics step with ``ap.t`` and the true pose
(``ap.body``): what they see is where the vehicle is at that step. ``track_path`` records the
true trajectory at 10 Hz of simulated time (:class:`sitl.world.truth.TrackRecorder`).
"""

from __future__ import annotations

import json
import os
import selectors
import signal
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

from sitl.vehicle.autopilot import Autopilot, SimConfig
from sitl.vehicle.dynamics import PointMass
from sitl.vehicle.link import Link

if TYPE_CHECKING:  # the world imports numpy, OpenCV and avoidd: only when asked for
    from sitl.world.options import WorldOptions
    from sitl.world.pose import Pose
    from sitl.world.sim_world import SimWorld

STEP_S = 0.02
MAX_CATCH_UP = 50
STATUS_PERIOD_S = 0.1


@dataclass(frozen=True, slots=True)
class RunOptions:
    """How to run one simulator process."""

    sim: SimConfig
    port: int = 0
    bind: str = "127.0.0.1"
    remotes: tuple[tuple[str, int], ...] = ()
    speed_factor: float = 1.0
    max_stream_hz: float = 50.0
    status_path: Path | None = None
    exit_on_stdin_eof: bool = False
    duration_s: float | None = None
    world: WorldOptions | None = None
    track_path: Path | None = None


class _Stop:
    def __init__(self) -> None:
        self.requested = False

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        self.requested = True


def _write_status(path: Path | None, data: dict[str, Any]) -> None:
    if path is None:
        return
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, allow_nan=False, default=str), encoding="utf-8")
    os.replace(tmp, path)


def _say(event: str, **fields: Any) -> None:
    print(json.dumps({"event": event, **fields}), flush=True)


def _true_pose(body: PointMass) -> Pose:
    from sitl.world.pose import Pose

    roll, pitch, yaw = body.attitude()
    (n, e, d), (vn, ve, vd) = body.pos, body.vel
    return Pose(n, e, d, yaw, pitch, roll, vn, ve, vd)


def _make_world(opts: RunOptions, ap: Autopilot) -> SimWorld | None:
    """The world of ``opts.world`` (None without one); its events go to stdout and into the
    autopilot's event log (the status file's ``events``)."""
    if opts.world is None:
        return None
    from sitl.world.sim_world import SimWorld

    def event(line: dict[str, Any]) -> None:
        fields = {k: v for k, v in line.items() if k != "event"}
        _say(line["event"], **fields)
        ap.event(line["event"], **fields)

    return SimWorld(opts.world, event)


def run(opts: RunOptions) -> int:
    """Run until signalled (or ``duration_s`` of simulated time); returns the exit status."""
    stop = _Stop()
    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((opts.bind, opts.port))
    sock.setblocking(False)
    port = sock.getsockname()[1]
    ap = Autopilot(opts.sim)
    link = Link(ap, sock, speed_factor=opts.speed_factor, max_stream_hz=opts.max_stream_hz,
                remotes=opts.remotes)
    try:
        world = _make_world(opts, ap)
    except BaseException:
        sock.close()
        raise
    track = None
    if opts.track_path is not None:
        from sitl.world.truth import TrackRecorder

        track = TrackRecorder(opts.track_path)
    sel = selectors.DefaultSelector()
    sel.register(sock, selectors.EVENT_READ, "udp")
    if opts.exit_on_stdin_eof:
        sel.register(sys.stdin.fileno(), selectors.EVENT_READ, "stdin")
    lag_events = 0
    announced_ready = False

    def status(final: bool = False) -> dict[str, Any]:
        return {"pid": os.getpid(), "port": port, "speed_factor": opts.speed_factor,
                "seed": opts.sim.seed, "final": final, "lag_events": lag_events,
                "peers": len(link.peers), "rx_counts": dict(link.rx_counts),
                "rx_commands": {str(k): v for k, v in sorted(link.rx_commands.items())},
                **ap.snapshot(), **({} if world is None else {"world": world.info()})}

    _say("listening", port=port, pid=os.getpid())
    if world is not None:
        _say("world", **{k: v for k, v in world.info().items() if k != "obstacles"})
    _write_status(opts.status_path, status())
    wall0 = time.monotonic()
    steps = 0
    last_status = wall0
    try:
        while not stop.requested:
            due = wall0 + (steps + 1) * STEP_S / opts.speed_factor
            for key, _ in sel.select(max(0.0, due - time.monotonic())):
                if key.data == "udp":
                    _drain(sock, link)
                elif not os.read(sys.stdin.fileno(), 4096):
                    stop.requested = True  # the harness that started us is gone
            now = time.monotonic()
            done = 0
            while wall0 + (steps + 1) * STEP_S / opts.speed_factor <= now:
                if done == MAX_CATCH_UP:
                    wall0 = now - steps * STEP_S / opts.speed_factor
                    lag_events += 1
                    break
                ap.step(STEP_S)
                steps += 1
                done += 1
                body = ap.body
                if world is not None:
                    world.step(ap.t, _true_pose(body), airborne=ap.armed and not ap.landed)
                if track is not None:
                    track.sample(ap.t, body.pos[0], body.pos[1], body.pos[2], body.yaw)
                link.after_step(now)
            if ap.ready and not announced_ready:
                announced_ready = True
                _say("ready", t_sim=round(ap.t, 3))
            if now - last_status >= STATUS_PERIOD_S:
                last_status = now
                _write_status(opts.status_path, status())
            if opts.duration_s is not None and ap.t >= opts.duration_s:
                break
    finally:
        if track is not None:
            track.close()
        if world is not None:
            world.close()
        _write_status(opts.status_path, status(final=True))
        sel.close()
        sock.close()
    _say("exit", t_sim=round(ap.t, 3))
    return 0


def _drain(sock: socket.socket, link: Link) -> None:
    while True:
        try:
            data, addr = sock.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return  # ICMP port unreachable from a peer that left; nothing to read
        link.receive(data, addr, time.monotonic())
