"""The avoidance detour (§2.4, §2.6): from the vehicle, around obstacles, back onto its row.

Pure planning for the manoeuvre the flight layer flies (pause the mission, offboard detour,
rejoin, resume). Given the vehicle's position, the :class:`~avoidd.planning.coverage.Row` it is
spraying and the obstacles in the local NED frame (metres), :func:`plan_detour`:

1. lays a local grid (:class:`~avoidd.planning.raster.GridFrame`, rows along north, columns
   along east) over the rectangle ``extent_m = (ahead, across)`` aligned with the row — from
   a little behind the vehicle to ``ahead`` metres past it, ``across/2`` either side of the row
   line — at ``resolution_m``; for a row that is not north–south or east–west the grid is that
   rectangle's axis-aligned bounding box;
2. blocks every obstacle inflated by ``inflation_m`` (half the wheelbase plus the safety
   margin, :func:`~avoidd.planning.raster.inflation_m`), every exclusion zone inflated the same
   way, and everything outside the field (a cell counts as inside only when its centre and its
   eight neighbours' centres are inside the boundary, so the whole square is);
3. picks the rejoin point on the row line: ``rejoin_margin_m`` past the far side of the
   farthest inflated obstacle that touches the row's corridor, moved further along the row
   while its cell is blocked, never past the row's end;
4. plans with the configured method (:func:`~avoidd.planning.plan`, §2.4) from the vehicle's
   cell to the rejoin cell, shortens the cell path by line of sight
   (:func:`~avoidd.planning.flown.flown_path`: the polyline flown is within about 2 % of the
   8-connected optimum where ``improved``'s own path is 3–5 % over it) and turns its waypoints
   (start, turning points, goal) into (north, east) metres. :attr:`Detour.plan` keeps the
   method's own plan (expansions, turns) for the record;
5. with ``rejoin_angle_deg``, eases the way back onto the row (:func:`_gentle_rejoin`): the
   shortest path returns to the row as steeply as the obstacles allow (45° in the 8-connected
   grid), a turn a vehicle at 3 m/s overshoots by metres; the last leg is re-aimed at a rejoin
   point further down the row so that it meets the row at no more than that angle, from the
   earliest turning point whose straight leg to it stays in free cells.

The grid guarantee of the rasteriser carries over: every point of every segment between two
waypoints lies in free cells, so it is farther than ``inflation_m`` from every obstacle
surface; :attr:`Detour.min_clearance_m` measures it on the result. When no such path exists —
the vehicle is already inside an inflated obstacle, no free rejoin point is left on the row
within the grid, or the search proves the goal unreachable — :class:`~avoidd.errors.NoPathError`
is raised, and the flight layer holds and reports.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import pairwise

import numpy as np
import numpy.typing as npt

from avoidd.errors import NoPathError
from avoidd.planning.astar import Method, Plan
from avoidd.planning.coverage import Row
from avoidd.planning.flown import flown_path
from avoidd.planning.raster import Circle, GridFrame, Polygon, clearance_m, distance_to, rasterise

NE = tuple[float, float]


@dataclass(frozen=True, slots=True)
class Detour:
    """A planned detour: ``waypoints_ne`` from the vehicle's cell to the rejoin point, both
    included, in (north, east) metres; the grid and plan it came from."""

    waypoints_ne: tuple[NE, ...]
    rejoin_ne: NE
    rejoin_along_m: float
    frame: GridFrame
    grid: npt.NDArray[np.bool_]
    plan: Plan
    min_clearance_m: float
    #: The end of the way-out leg when the vehicle started inside the planning inflation
    #: (:func:`plan_detour`'s ``hard_clearance_m``), else None.
    escape_ne: NE | None = None

    @property
    def length_m(self) -> float:
        return sum(math.dist(a, b) for a, b in pairwise(self.waypoints_ne))


def warning_distance_m(speed_mps: float, *, latency_s: float, stop_distance_m: float,
                       clearance_m: float, minimum_m: float) -> float:
    """The distance to an obstacle's surface at which the vehicle must start braking:
    v·t_latency (flown before the stop command reaches PX4) + ``stop_distance_m`` (PX4's own
    stop from v after the command: the vehicle file's measured table,
    :meth:`avoidd.config.BrakingConfig.stop_distance_m`) + ``clearance_m`` (where the
    planner's inflated obstacle begins), never below ``minimum_m`` (§2.6 used a fixed 3 m at
    1–3 m/s). PX4's stop is jerk-limited with a slow tail, not a constant deceleration: the
    SIH traces need 2.4 m from 2 m/s where v²/2a with a = 3 m/s² gives 0.7 m."""
    v = max(0.0, speed_mps)
    return max(minimum_m, v * latency_s + stop_distance_m + clearance_m)


def plan_detour(
    position_ne: NE,
    row: Row,
    obstacles: Sequence[Circle],
    *,
    resolution_m: float,
    extent_m: tuple[float, float],
    inflation_m: float,
    method: Method = "improved",
    rejoin_margin_m: float = 1.0,
    field_ne: Sequence[NE] | None = None,
    zones_ne: Sequence[Sequence[NE]] = (),
    reach_m: float | None = None,
    rejoin_angle_deg: float | None = None,
) -> Detour:
    """Plan the detour from ``position_ne`` around ``obstacles`` back onto ``row``.

    Obstacles are circles in (north, east) metres (:class:`Circle` with x = north,
    y = east): an obstacle of width w at (n, e) is ``Circle(n, e, w / 2)``.

    **The way out.** With ``reach_m`` (half the wheelbase: where the rotor tips end) a vehicle
    that starts inside ``inflation_m`` of an obstacle — after braking from speed PX4 may stop
    closer than planned — is not left holding there: :func:`_way_out` looks for a straight leg
    from it along which the clearance to every obstacle never decreases, ending in a free cell,
    and the detour is planned from that cell on. Only when no such leg exists (boxed in, or the
    field edge in the way), or the clearance is already no more than ``reach_m``, is
    :class:`~avoidd.errors.NoPathError` raised. Without ``reach_m`` (the default) a start inside
    the inflation raises at once, as §2.4's planner would.
    """
    ahead, across = extent_m
    if not (resolution_m > 0 and ahead > 0 and across > 0 and inflation_m >= 0):
        msg = "resolution_m, extent_m and inflation_m must be positive"
        raise ValueError(msg)
    d = np.array(row.direction)
    start_row = np.array(row.start_ned)
    along0 = float(np.dot(np.array(position_ne) - start_row, d))
    behind = inflation_m + 2 * resolution_m
    frame = _row_frame(start_row, d, along0 - behind, along0 + ahead, across, resolution_m)
    xs, ys = frame.centres()
    surroundings = np.zeros((frame.rows, frame.cols), dtype=np.bool_)  # field edge, zones
    for zone in zones_ne:
        surroundings |= rasterise(frame, [Polygon(tuple(zone))], inflation_m=inflation_m)
    if field_ne is not None:
        inside = distance_to(Polygon(tuple(field_ne)), xs, ys) == 0.0
        surroundings |= ~_eroded(inside)
    blocked = rasterise(frame, obstacles, inflation_m=inflation_m) | surroundings

    start = frame.cell_of(*position_ne)
    goal_cell, rejoin_along = _rejoin(frame, blocked, row, start_row, d, along0, obstacles,
                                      inflation_m, rejoin_margin_m, ahead)
    if not frame.contains(start):
        raise NoPathError(start, goal_cell, method=method, expanded=0,
                          reason="the vehicle is outside the planning grid")
    escape: NE | None = None
    if blocked[start]:
        if reach_m is None or not obstacles:
            raise NoPathError(start, goal_cell, method=method, expanded=0,
                              reason="the vehicle is inside an obstacle's safety radius")
        escape = _way_out(position_ne, frame, blocked, surroundings, obstacles, reach_m)
        if escape is None:
            raise NoPathError(start, goal_cell, method=method, expanded=0,
                              reason="the vehicle is inside an obstacle's safety radius and no "
                                     "straight leg away from it keeps the clearance growing")
        start = frame.cell_of(*escape)
    flown = flown_path(blocked, start, goal_cell, method=method)
    p = flown.search
    waypoints = tuple(frame.centre(c) for c in flown.waypoints)
    if escape is not None:
        waypoints = (position_ne, *waypoints)
    if rejoin_angle_deg is not None:
        def free(a: NE, b: NE) -> bool:
            return _free_leg(frame, blocked, a, b, obstacles, inflation_m, field_ne, zones_ne)

        waypoints, rejoin_along = _gentle_rejoin(waypoints, start_row, d, rejoin_along,
                                                 row.length_m, rejoin_angle_deg, free)
    return Detour(
        waypoints_ne=waypoints,
        rejoin_ne=waypoints[-1],
        rejoin_along_m=rejoin_along,
        frame=frame,
        grid=blocked,
        plan=p,
        min_clearance_m=_polyline_clearance(waypoints[1:] if escape else waypoints, obstacles,
                                            resolution_m),
        escape_ne=None if escape is None else frame.centre(start),
    )


def detour_conflict(remaining_ne: Sequence[NE], row: Row, obstacles: Sequence[Circle], *,
                    rejoin_along_m: float, inflation_m: float, clear_past_m: float,
                    resolution_m: float) -> tuple[str, int, float] | None:
    """Whether a detour being flown still holds against ``obstacles`` (all known now).

    A detour is planned against the obstacles known when it starts; one confirmed or refined
    while it is flown (a second obstacle that came into the radar's reach, a wider estimate)
    can make it unsafe. ``remaining_ne`` is the part still to fly, to the rejoin point at
    ``rejoin_along_m`` along ``row``. Returns ``(kind, obstacle index, metres)`` of the first
    conflict, None when there is none:

    * ``"path"``: the remaining path comes within ``inflation_m`` of an obstacle surface
      (metres: the clearance);
    * ``"past_rejoin"``: an obstacle in the row's corridor (its disc inflated by
      ``inflation_m`` plus one cell reaches the row line) is not behind the rejoin point and
      its surface lies less than ``clear_past_m`` past it (metres: surface minus rejoin) — the
      mission would resume into it with less room than the caller needs (the planning
      horizon: a detour from motion, not a brake, for the next one).

    Pure; the flight layer replans from motion on a conflict (:mod:`avoidd.flight.avoidance`).
    """
    d = np.array(row.direction)
    start_row = np.array(row.start_ned)
    if len(remaining_ne) >= 1 and obstacles:
        points = list(remaining_ne) if len(remaining_ne) > 1 else [remaining_ne[0]] * 2
        for i, ob in enumerate(obstacles):
            c = _polyline_clearance(points, [ob], resolution_m)
            if c < inflation_m:
                return ("path", i, c)
    for i, ob in enumerate(obstacles):
        rel = np.array([ob.x, ob.y]) - start_row
        s = float(np.dot(rel, d))
        t = float(rel[0] * -d[1] + rel[1] * d[0])
        reach = ob.radius_m + inflation_m
        if abs(t) > reach + resolution_m or s + reach <= rejoin_along_m:
            continue
        past = s - ob.radius_m - rejoin_along_m
        if past < clear_past_m:
            return ("past_rejoin", i, past)
    return None


#: Directions tried for the way out, degrees from straight away from the nearest obstacle.
_ESCAPE_ANGLES_DEG = (0, 15, -15, 30, -30, 45, -45, 60, -60, 75, -75)


def _way_out(position: NE, frame: GridFrame, blocked: npt.NDArray[np.bool_],
             surroundings: npt.NDArray[np.bool_], obstacles: Sequence[Circle],
             reach_m: float) -> NE | None:
    """The first free cell centre on a straight leg from ``position`` along which the clearance
    to every obstacle never decreases (sampled every tenth of a cell), or None.

    Legs are tried straight away from the nearest obstacle first, then up to 75° either side
    (a field edge or a second obstacle may be in the way). A leg ends at the first sample whose
    cell and its eight neighbours are free (a free cell at the very edge of the inflation
    would leave the search nowhere to go); it fails where the clearance would shrink, on a
    ``surroundings`` cell (the field edge, an exclusion zone), on leaving the grid, or after
    10 m.
    """
    here = np.array(position)
    c0 = float(clearance_m(obstacles, position[0], position[1]))
    if c0 <= reach_m:
        return None
    nearest = min(obstacles, key=lambda o: math.dist((o.x, o.y), position) - o.radius_m)
    away = here - np.array([nearest.x, nearest.y])
    base = math.atan2(away[1], away[0]) if float(np.hypot(*away)) > 1e-9 else 0.0
    step = frame.resolution_m / 10
    for angle in _ESCAPE_ANGLES_DEG:
        h = base + math.radians(angle)
        u = np.array([math.cos(h), math.sin(h)])
        last = c0
        for k in range(1, int(10.0 / step) + 1):
            p = here + k * step * u
            c = float(clearance_m(obstacles, float(p[0]), float(p[1])))
            cell = frame.cell_of(float(p[0]), float(p[1]))
            if c < last - 1e-9 or not frame.contains(cell) or surroundings[cell]:
                break
            last = c
            if _free_around(blocked, cell):
                return frame.centre(cell)
    return None


def _free_around(blocked: npt.NDArray[np.bool_], cell: tuple[int, int]) -> bool:
    r, c = cell
    rows, cols = blocked.shape
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            rr, cc = r + dr, c + dc
            if not (0 <= rr < rows and 0 <= cc < cols) or blocked[rr, cc]:
                return False
    return True


def _row_frame(origin: np.ndarray, d: np.ndarray, s_lo: float, s_hi: float, across: float,
               res: float) -> GridFrame:
    """The axis-aligned grid covering the row-aligned rectangle s ∈ [s_lo, s_hi], |t| ≤ across/2."""
    left = np.array([-d[1], d[0]])
    corners = [origin + s * d + t * left for s in (s_lo, s_hi) for t in (-across / 2, across / 2)]
    # Cell centres on the lattice through the row's start, so a north–south or east–west row
    # runs through cell centres and the rejoin point lies on the row itself.
    lo = origin + np.floor((np.min(corners, axis=0) - origin) / res) * res
    hi = np.max(corners, axis=0)
    rows = max(1, math.ceil((hi[0] - lo[0]) / res) + 1)
    cols = max(1, math.ceil((hi[1] - lo[1]) / res) + 1)
    return GridFrame(origin_x=float(lo[0]), origin_y=float(lo[1]), resolution_m=res,
                     rows=rows, cols=cols)


def _eroded(mask: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    """Cells whose centre and all eight neighbours' centres are in ``mask`` (borders out)."""
    out: npt.NDArray[np.bool_] = mask.copy()
    out[0, :] = out[-1, :] = False
    out[:, 0] = out[:, -1] = False
    core = mask[1:-1, 1:-1].copy()
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            core &= mask[1 + dr:mask.shape[0] - 1 + dr, 1 + dc:mask.shape[1] - 1 + dc]
    out[1:-1, 1:-1] = core
    return out


def _rejoin(frame: GridFrame, blocked: npt.NDArray[np.bool_], row: Row, start_row: np.ndarray,
            d: np.ndarray, along0: float, obstacles: Sequence[Circle], inflation_m: float,
            margin_m: float, ahead: float) -> tuple[tuple[int, int], float]:
    """The first free cell on the row line past the obstacles in the row's corridor."""
    far = along0
    for ob in obstacles:
        rel = np.array([ob.x, ob.y]) - start_row
        s = float(np.dot(rel, d))
        t = float(rel[0] * -d[1] + rel[1] * d[0])
        reach = ob.radius_m + inflation_m
        if abs(t) <= reach + frame.resolution_m and s + reach > along0:
            far = max(far, s + reach)
    along = far + margin_m
    limit = min(row.length_m, along0 + ahead - frame.resolution_m)
    while along <= limit + 1e-9:
        cell = frame.cell_of(*(start_row + along * d))
        if frame.contains(cell) and not blocked[cell]:
            return cell, along
        along += frame.resolution_m
    end = frame.cell_of(*(start_row + min(along, limit) * d))
    raise NoPathError(frame.cell_of(*(start_row + along0 * d)), end, method="detour", expanded=0,
                      reason="no free rejoin point on the row inside the planning grid")


def _gentle_rejoin(waypoints: tuple[NE, ...], start_row: np.ndarray, d: np.ndarray,
                   rejoin_along: float, limit: float, angle_deg: float,
                   free: Callable[[NE, NE], bool]) -> tuple[tuple[NE, ...], float]:
    """Step 5 of the module docstring: the waypoints with the last leg meeting the row at no
    more than ``angle_deg``, and the new rejoin point's distance along the row (unchanged when
    no turning point has a ``free`` straight leg to a rejoin point within ``limit``, the
    row's end)."""
    tan = math.tan(math.radians(angle_deg))
    if len(waypoints) < 3 or not tan > 0:
        return waypoints, rejoin_along
    for k in range(1, len(waypoints) - 1):
        corner = np.array(waypoints[k])
        rel = corner - start_row
        s = float(np.dot(rel, d))
        t = abs(float(rel[0] * -d[1] + rel[1] * d[0]))
        along = max(rejoin_along, s + t / tan)
        if along > limit + 1e-9:
            continue
        target = start_row + along * d
        rejoin = (float(target[0]), float(target[1]))
        if free(waypoints[k], rejoin):
            return (*waypoints[:k + 1], rejoin), along
    return waypoints, rejoin_along


def _free_leg(frame: GridFrame, blocked: npt.NDArray[np.bool_], a: NE, b: NE,
              obstacles: Sequence[Circle], inflation_m: float, field_ne: Sequence[NE] | None,
              zones_ne: Sequence[Sequence[NE]]) -> bool:
    """Every point of the segment free: in a free cell inside the grid; beyond it (a gentle
    rejoin may reach past the grid's far edge: the 20° leg from a corner 3 m off the row runs
    8 m along it) farther than ``inflation_m`` from every obstacle and exclusion zone, and a
    cell's width inside the field (the grid's own rule, :func:`_eroded`)."""
    n = max(1, math.ceil(math.dist(a, b) / (frame.resolution_m / 4)))
    res = frame.resolution_m
    k = np.arange(n + 1, dtype=np.float64)
    xs, ys = a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n
    beyond = np.zeros(n + 1, dtype=np.bool_)
    for i in range(n + 1):
        cell = frame.cell_of(float(xs[i]), float(ys[i]))
        # The grid's outer ring counts as outside: _eroded blocks it for want of neighbours.
        if 0 < cell[0] < frame.rows - 1 and 0 < cell[1] < frame.cols - 1:
            if blocked[cell]:
                return False
        else:
            beyond[i] = True
    if not beyond.any():
        return True
    # The points beyond the grid, measured at once (point by point, a 6 m/s detour took 63 ms
    # to plan, 5 ms so).
    bx, by = xs[beyond], ys[beyond]
    if obstacles and bool((clearance_m(obstacles, bx, by) <= inflation_m).any()):
        return False
    if any(bool((distance_to(Polygon(tuple(z)), bx, by) <= inflation_m).any())
           for z in zones_ne):
        return False
    if field_ne is not None:
        step = np.array([-res, 0.0, res])
        # each point and its eight neighbours a cell away: (points, 3, 3)
        gx, gy = bx[:, None, None] + step[None, :, None], by[:, None, None] + step[None, None, :]
        if bool((distance_to(Polygon(tuple(field_ne)), gx, gy) > 0.0).any()):
            return False
    return True


def _polyline_clearance(points: Sequence[NE], obstacles: Sequence[Circle], res: float) -> float:
    """Least distance from the polyline (sampled at a tenth of a cell) to any obstacle surface."""
    if not obstacles:
        return math.inf
    samples = [points[0]]
    for a, b in pairwise(points):
        n = max(1, math.ceil(math.dist(a, b) / (res / 10)))
        samples.extend((a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n)
                       for k in range(1, n + 1))
    arr = np.array(samples)
    return float(np.min(clearance_m(obstacles, arr[:, 0], arr[:, 1])))
