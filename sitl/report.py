"""What a closed-loop flight showed: a one-screen summary and a Fig. 11-style picture.

:func:`assess` puts avoidd's own account (its metrics JSON: tracks, detours, latencies, blind
holds) beside the simulator's truth (where the obstacles are, how close the vehicle came to
each surface) for one :class:`~sitl.closed_loop.Outcome`; :func:`summary` prints it and
:func:`figure` draws the field, the planned route and detours, the flown (true) track and the
obstacles with avoidd's estimates, as the paper's Fig. 11 does for its flights.

Times are of simulated flight since the run started (avoidd's wall seconds times the speed
factor). A truth obstacle is matched to the nearest confirmed track within
:data:`MATCH_M`; tracks that match no obstacle are listed as false ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from avoidd.planning.coverage import Route
from sitl.closed_loop import Outcome

#: A confirmed track this close to a true obstacle's centre is that obstacle's, metres.
MATCH_M = 3.0


@dataclass
class ObstacleReport:
    """One true obstacle: where it is, what avoidd made of it, how close the vehicle came."""

    name: str
    kind: str
    north_m: float
    east_m: float
    width_m: float
    min_distance_m: float | None
    track: dict[str, Any] | None = None

    @property
    def position_error_m(self) -> float | None:
        t = self.track
        if t is None or t.get("north_m") is None:
            return None
        return math.hypot(t["north_m"] - self.north_m, t["east_m"] - self.east_m)

    @property
    def width_error_m(self) -> float | None:
        t = self.track
        return None if t is None or t.get("width_m") is None else t["width_m"] - self.width_m

    @property
    def uncovered_m(self) -> float | None:
        """How far the obstacle's true outline reaches beyond the track's disc (its estimated
        centre and width), metres; negative when the disc covers it with room to spare."""
        error, t = self.position_error_m, self.track
        if error is None or t is None or t.get("width_m") is None:
            return None
        return error + self.width_m / 2 - float(t["width_m"]) / 2


@dataclass
class Assessment:
    """avoidd's metrics beside the truth (module docstring)."""

    outcome: Outcome
    speed_factor: float
    safety_radius_m: float
    obstacles: list[ObstacleReport]
    false_tracks: list[dict[str, Any]] = field(default_factory=list)

    @property
    def min_distance_m(self) -> float | None:
        d = [o.min_distance_m for o in self.obstacles if o.min_distance_m is not None]
        return min(d) if d else None

    @property
    def latencies_s(self) -> list[float]:
        """Per manoeuvre, sense to the first avoidance setpoint sent (the issue's measure;
        for a stop-first manoeuvre the stop command)."""
        return self._latencies("sense_to_first_setpoint_s", "sense_to_setpoint_s",
                               "sense_to_command_s")

    @property
    def offboard_latencies_s(self) -> list[float]:
        """Per manoeuvre from motion, sense to offboard running on that setpoint (PX4's
        acknowledgement of the mode change included)."""
        return self._latencies("sense_to_setpoint_s")

    @property
    def detection_latencies_s(self) -> list[float]:
        """Per manoeuvre from motion, the newest detection of its obstacles to the first
        avoidance setpoint, whatever set it off (a motion trigger's origin is the position
        that did; this is the measure beside it)."""
        return self._latencies("detection_to_first_setpoint_s")

    def _latencies(self, *keys: str) -> list[float]:
        out = []
        for entry in self.outcome.metrics.get("perception", {}).get("latencies", []):
            v = next((entry[k] for k in keys if entry.get(k) is not None), None)
            if v is not None:
                out.append(float(v))
        return out

    @property
    def max_detour_offset_m(self) -> float | None:
        offsets = [d["max_offset_m"] for d in self.outcome.metrics.get("detours", [])
                   if d.get("max_offset_m") is not None]
        return max(offsets) if offsets else None


def assess(outcome: Outcome, speed_factor: float) -> Assessment:
    """Match avoidd's tracks to the true obstacles (module docstring)."""
    metrics = outcome.metrics
    tracks = [t for t in metrics.get("perception", {}).get("tracks", [])
              if t.get("north_m") is not None]
    used: set[int] = set()
    reports = []
    for ob in outcome.truth.get("obstacles", []):
        best, best_d = None, MATCH_M
        for t in tracks:
            d = math.hypot(t["north_m"] - ob["north_m"], t["east_m"] - ob["east_m"])
            if t["track"] not in used and d <= best_d:
                best, best_d = t, d
        if best is not None:
            used.add(best["track"])
        reports.append(ObstacleReport(ob["name"], ob["kind"], ob["north_m"], ob["east_m"],
                                      ob["width_m"], ob.get("min_distance_m"), best))
    false = [t for t in tracks if t["track"] not in used]
    return Assessment(outcome, speed_factor, float(metrics.get("safety_radius_m", math.nan)),
                      reports, false)


def _f(x: float | None, unit: str = " m", digits: int = 2) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}{unit}"


def summary(a: Assessment, *, title: str) -> str:
    """The one-screen summary of the issue's demo (see the module docstring)."""
    o, m, k = a.outcome, a.outcome.metrics, a.speed_factor
    lines = [title]
    rows = m.get("rows_completed", [])
    reason = m.get("reason", f"exit status {o.returncode}")
    lines.append(f"outcome: {m.get('outcome', 'no metrics')} ({reason}); "
                 f"rows {len(rows)}/{m.get('rows_total', '?')}; {o.wall_s:.0f} s wall, "
                 f"{o.t_sim_s:.0f} s simulated (x{k:g})")
    for r in a.obstacles:
        head = (f"{r.name} ({r.kind}, {r.width_m:.2f} m at {r.north_m:+.1f} N {r.east_m:+.1f} E)")
        t = r.track
        if t is None:
            seen = "NOT DETECTED"
        else:
            seen = (f"first seen {t['first_detected_s'] * k:.1f} s, confirmed "
                    f"{t['confirmed_s'] * k:.1f} s at {t['confirmed_range_m']:.1f} m; estimate "
                    f"{t.get('north_m', math.nan):+.2f} N {t.get('east_m', math.nan):+.2f} E "
                    f"{t.get('width_m', math.nan):.2f} m ({t.get('width_source')}): "
                    f"error {_f(r.position_error_m)}, width {r.width_error_m or 0:+.2f} m")
        closest = r.min_distance_m
        verdict = ("n/a" if closest is None else
                   "OK" if closest >= a.safety_radius_m else "BELOW THE SAFETY RADIUS")
        lines.append(f"{head}: {seen}; closest {_f(closest)} (safety radius "
                     f"{a.safety_radius_m:.2f} m): {verdict}")
    for t in a.false_tracks:
        lines.append(f"false track {t['track']}: {t.get('north_m', math.nan):+.1f} N "
                     f"{t.get('east_m', math.nan):+.1f} E, {t.get('width_m', math.nan):.2f} m, "
                     f"{t.get('hits')} hits")
    latencies = m.get("perception", {}).get("latencies", [])
    for i, d in enumerate(m.get("detours", [])):
        lat = latencies[i] if i < len(latencies) else {}
        first = lat.get("sense_to_first_setpoint_s")
        running = lat.get("sense_to_setpoint_s")
        command = lat.get("sense_to_command_s")
        sense = (f"sense to first setpoint {_f(first, ' s', 3)} (offboard running "
                 f"{_f(running, ' s', 3)})" if first is not None
                 else f"sense to command {_f(command, ' s', 3)}")
        lines.append(f"detour {i + 1} on row {d['row']}: {d['outcome']} from "
                     f"{'motion' if d['start'] == 'motion' else 'a stop'}, planned "
                     f"{d['planned_length_m']:.1f} m (clearance "
                     f"{_f(d['planned_min_clearance_m'])}), flown {d['flown_length_m']:.1f} m, "
                     f"max offset {_f(d['max_offset_m'])}; {sense}")
    for h in m.get("blind_holds", []):
        lines.append(f"blind hold: {h['reason']} at {h['t_s'] * k:.1f} s for "
                     f"{_f(h.get('blind_s'), ' s', 1)}: {h['outcome']}")
    for e in m.get("perception", {}).get("sensor_events", []):
        lines.append(f"sensor: {e['event']} at {e['t_s'] * k:.1f} s ({e.get('action')})")
    p = m.get("perception", {})
    fusion = p.get("fusion", {})
    lines.append(f"sensors: {fusion.get('radar_frames', 0)} radar frames, "
                 f"{fusion.get('frames', 0)} camera frames, {fusion.get('extracted', 0)} "
                 f"contours ({fusion.get('fused', 0)} found), {p.get('detections', 0)} "
                 f"detections, {p.get('rejected', {}).get('ground', 0)} ground returns rejected")
    lines.append(f"max offset from the row line while spraying: {_f(m.get('max_row_offset_m'))}")
    return "\n".join(lines)


def figure(a: Assessment, route: Route, path: Path, *, title: str) -> Path:
    """The field, the route, the planned detours, the true track and the obstacles (Fig. 11):
    the whole field on the left, the obstacles enlarged on the right. Needs matplotlib (the
    ``sim`` extra)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2), gridspec_kw={"width_ratios": [1.6, 1]})
    track = a.outcome.track
    detours = a.outcome.metrics.get("detours", [])
    for ax in axes:
        for k, row in enumerate(route.rows):
            ax.plot([row.start_ned[1], row.end_ned[1]], [row.start_ned[0], row.end_ned[0]],
                    color="0.75", lw=1, ls="--", label="spray rows (planned)" if k == 0 else None)
        for i, d in enumerate(detours):
            pts = d.get("planned_ne") or []
            if pts:
                ax.plot([p[1] for p in pts], [p[0] for p in pts], color="tab:blue", lw=1.6,
                        label="detour planned by avoidd" if i == 0 else None)
        if track:
            ax.plot([t[2] for t in track], [t[1] for t in track], color="tab:red", lw=1,
                    label="flown (simulator truth)")
        for j, r in enumerate(a.obstacles):
            ax.add_patch(Circle((r.east_m, r.north_m), r.width_m / 2, color="tab:green",
                                label="obstacle (truth)" if j == 0 else None))
            ax.add_patch(Circle((r.east_m, r.north_m), r.width_m / 2 + a.safety_radius_m,
                                fill=False, ls=":", color="tab:green",
                                label="safety radius" if j == 0 else None))
            t = r.track
            if t is not None and t.get("north_m") is not None:
                ax.add_patch(Circle((t["east_m"], t["north_m"]), t["width_m"] / 2, fill=False,
                                    color="k", ls="--",
                                    label="avoidd's estimate" if j == 0 else None))
        ax.set_aspect("equal")
        ax.set_xlabel("east of the take-off point (m)")
        ax.set_ylabel("north (m)")
        ax.grid(True, lw=0.3)
    if a.obstacles:
        east = [r.east_m for r in a.obstacles]
        north = [r.north_m for r in a.obstacles]
        pad = 8.0
        axes[1].set_xlim(min(east) - pad, max(east) + pad)
        axes[1].set_ylim(min(north) - pad, max(north) + pad)
        axes[1].set_title("around the obstacles")
    axes[0].set_title(title, fontsize=10)
    axes[0].legend(loc="lower left", fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
