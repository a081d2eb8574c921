"""The obstacle tracker: fused detections (§2.2–2.3) → confirmed route-frame obstacles.

The fusion loop (§2.2.2) emits one :class:`~avoidd.perception.obstacle.Obstacle` per fused
camera frame: the radar's range and bearing to the nearest target's reflecting point, in the
body frame of Figure 2a at the frame's timestamp, and the contour's width and height (§2.3).
The paper hands each such frame straight to the planner; a spraying run that flies past a pole
for seconds, loses it out of the ±25° view (Table 1) and meets it again on the next row needs
one obstacle per pole, in the field's frame. This module does that, as pure logic (no clock, no
I/O; the caller passes times)::

    tracker = Tracker.from_vehicle(vehicle_cfg)
    history = PoseHistory()                         # fed with pose_from_state(...) per update
    for event in tracker.update(obstacle, history):  # and tracker.tick(now) now and then
        match event:
            case Confirmed(track):  index[track.id] = len(run.obstacles)
                                    await run.report_obstacle(track.north_m, track.east_m,
                                                              track.width_m)
            case Updated(track):    await run.update_obstacle(index[track.id], track.north_m,
                                                              track.east_m, track.width_m)

What is done, and what was chosen where the paper is silent (all of it: it has no tracker):

* **Placement at the detection's time.** The pose is the one *at* ``obstacle.t``
  (:meth:`PoseHistory.at <avoidd.perception.pose_history.PoseHistory.at>`, interpolated),
  never the newest: a detection that took 0.5 s through extraction is placed where the vehicle
  was when the frame was taken, 1 m back at 2 m/s. A detection with no pose at its time is not
  guessed at: :class:`Rejected` with the history's reason. The body point is the radar's
  reflecting point (``position_m``, the near face, radar offset ``T_r`` of Eq. 4 included),
  rotated by the heading with the vehicle level.
* **Centre.** Each detection keeps its near-face point and bearing; the centre of a track is
  ``face + W/2`` along the bearing, with ``W`` the track's width (as
  :attr:`Obstacle.centre_m <avoidd.perception.obstacle.Obstacle.centre_m>` does with one
  detection's). The disc the run is given then has its near edge where the radar measured it,
  and a true obstacle narrower than ``W`` lies inside it.
* **Detection error** (one sigma, metres): ``σ(R)² = σ_r² + (R·tan σ_α)² + σ_p²`` with
  ``σ_r`` the radar's range accuracy (``radar.range_accuracy_m``, Table 1: 0.05 m), ``σ_α``
  the bearing error (``tracker.azimuth_sigma_deg``: Table 1 gives none; 2° as the contour
  search assumes), and ``σ_p`` the vehicle's own position error at the detection
  (``tracker.pose_sigma_m``). At 10 m: 0.39 m, at 30 m: 1.06 m; the lateral term dominates
  beyond 2 m.
* **Gate** (association): a detection belongs to a track whose centre is within
  ``gate_sigma·√(σ(R)² + σ_T²) + max(W, w)/2`` of it (``σ_T`` the track centre's standard
  error, ``w`` the detection's own width): 3 σ of the difference, plus half the width because
  the reflecting point wanders over the obstacle's face and the centre offset depends on a
  width still being learnt. Capped at ``tracker.max_gate_m`` (4 m), under half of the 9 m
  between Scenario C's pole and tree (§2.6), so a detection is never inside the gates of both:
  they stay two tracks. Of the tracks whose gate holds it, the nearest *confirmed* one takes
  it, else the nearest tentative one (:meth:`Tracker._associate` says why). No gate → a new
  tentative track.
* **Confirmation**: ``confirm_n`` detections (3) within the last ``confirm_m`` camera frames
  (15, 0.5 s at 30 fps) before the track is reported (:class:`Confirmed`). A single spurious
  return (or a clutter pair) never confirms; a target the radar reports every other frame
  (two obstacles in view, the nearest alternating) does. A tentative track whose detections
  have all left that window is dropped.
* **Refinement**: the centre is the inverse-variance weighted mean (weights ``1/σ(R)²``, so
  the near, precise detections count most) of the detections within ``outlier_sigma``
  sigmas plus half a width of their median (the outliers still count as hits); the last
  :data:`MAX_SAMPLES` detections are kept (at 30 fps, the last 6.7 s of an approach: the
  nearest ones). It converges on the true centre as the detections' errors average out.
* **Width**: an obstacle the camera has not measured (``source == "radar_only"``: camera
  silent, no contour) is ``tracker.radar_only_width_m`` wide (1 m, the contour search's own
  fallback). From the ``fused_width_n``-th measured fused detection on, the width is the
  largest of the widths of the last :data:`MAX_SAMPLES` of them (:data:`WIDTH_QUANTILE`
  = 1). A one-sided outline (:attr:`~avoidd.perception.obstacle.Obstacle.one_sided`: a pole
  nearer than about 4 m fills the view and its sides are separate outlines) is a fused hit
  but no measurement: its width is the contour search's stand-in (1 m plus twice the radar's
  lateral error: 1.24–1.28 m for the rendered 0.3 m pole at 3.5–4 m from 1–3 m up, at some
  bearings), and with those in the largest, poles were sized 1.3–1.8 m late in four of nine
  Scenario A runs of a full bench (two of them replanned mid-detour). The largest, because the
  paper's widths are underestimates (Table 4: up to 27.3 % short), a clipped
  contour is a lower bound, and a tree's contour is its 0.3 m trunk on most frames and its
  1.5 m crown on the few where the crown is in the window. Lower quantiles were tried in the
  closed loop and rejected: the upper quartile made a crown 0.78 m, the upper decile made the
  trees of Scenario B 0.15–0.3 m and passed one at 2.44 m, inside the 2.5 m safety radius.
  The price is paid on the safe side: a pole with a tree behind it on the same bearing now
  and then gets the merged contour of both and is sized up to 2.6 m (a longer detour, or no
  path in a narrow strip). The step down from the radar-only stand-in waits for
  ``fused_width_n`` fused detections (configs/vehicle.toml: 30, one second of frames): with
  2, a tree seen from 1 m was sized by its trunk's first contours (0.26–0.5 m) when its
  detour was planned, and passed at 1.94 m from a 2.5 m crown in the closed loop. Even
  with 30, a tree seen from 1 m was planned round 1.15 m of that crown (and passed at 2.42 m):
  the contour search is sized for poles (``max_obstacle_width_m``, 1 m), so a crown wider than
  its window is dropped from every width it measures. A ``wide`` fused detection is an
  outline with a part wider than the window (the crown on the trunk,
  :class:`~avoidd.perception.obstacle.Obstacle`): a track whose fused detections are at
  least :data:`WIDE_FRACTION` wide when the camera's width would replace the stand-in (the
  ``fused_width_n``-th) or at any later one keeps the radar-only stand-in as its least
  width for the rest of the run. Rendered at 3–20 m from 1, 2 and 3 m up (three seeds, eight
  ranges each), Scenario B's tree was wide at 3 to 8 of the ranges it was found at (at every
  one from 12 m on), its trunk's 0.3 m measured at the others; an 8 m pole at none. In the
  closed loop a pole is wide now and then (with one wide frame enough, five of the six
  Scenario A poles at 2–3 m of a full bench were sized 2.5 m; with a quarter, none). A crown
  wider than ``radar_only_width_m`` is still sized short: set it for the widest tree of the
  field.
* **Updates**: a confirmed track whose centre has moved, or whose width has changed, by more
  than ``update_m`` (0.2 m, under one 0.25 m planning-grid cell) since it was last reported
  emits :class:`Updated`.
* **Staleness**: a confirmed track not detected for ``stale_after_s`` (1 s, 30 frames) is
  marked stale (:class:`Stale`; :class:`Reacquired` when it is detected again) and *kept for
  the whole run*: a pole does not vanish because it left the radar's ±25° view beside the
  vehicle, and the next row passes it again. It still associates and is refined. Tracks are
  only forgotten when the :class:`Tracker` is (one per run); at most ``max_tracks`` are held.
* **Ground returns**: a detection whose reflecting point is less than
  ``tracker.min_height_m`` above the ground is not an obstacle (:class:`Rejected`,
  ``"ground"``): the radar's lower beam edge meets the ground at short range when flying low
  (Table 1: ±15°, so 7.5 m ahead at 2 m), and crops under the spray boom return too. Height =
  the pose's altitude above the take-off point (``−down``) + the body origin's height when
  standing (``mounting.h_u_m``) + the point's height above the body origin through the pose's
  roll and pitch (:meth:`~avoidd.perception.pose_history.Pose.point_to_route`): flat ground at
  the take-off height is assumed, as the spraying altitude itself assumes. The attitude
  matters: the radar is fixed to the body, and a vehicle pitched 10–15° to accelerate (or rolled
  in a turn) puts its lower beam edge on the ground 3 m ahead at 1 m; with the vehicle taken as
  level those returns were placed 0.3–0.6 m up, confirmed as obstacles, and held every run at
  1 m (FPC 1) mid-detour. A radar without
  elevation places the point at its own height, so nothing is rejected that way; a wire pole's
  nearest point is level with the radar, well above the threshold.
* Not done: merging two tracks of one obstacle (a duplicate confirmed track is an overlapping
  disc, which is safe), moving obstacles.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np

from avoidd.perception.pose_history import Pose, PoseHistory, PoseUnavailable

if TYPE_CHECKING:
    from avoidd.config.models import TrackerConfig, VehicleConfig
    from avoidd.perception.obstacle import Obstacle

#: Detections kept per track for its estimate (6.7 s at 30 fps).
MAX_SAMPLES = 200
#: The quantile of the fused widths a track is given (module docstring, "Width").
WIDTH_QUANTILE = 1.0
#: The share of a track's fused detections that must be ``wide`` for it to keep the radar-only
#: width (module docstring, "Width").
WIDE_FRACTION = 0.25

WidthSource = Literal["camera", "radar_only"]


@dataclass(frozen=True, slots=True)
class Track:
    """One obstacle as the tracker sees it (route-frame metres; times on the caller's clock).

    ``sigma_m`` is the standard error of the centre (``1/√Σw`` of the averaged detections);
    ``width_source`` says whether ``width_m`` is the camera's or the radar-only stand-in.
    Of the ``fused_hits``, ``measured_hits`` carried a measured width (not one-sided) and
    ``wide_hits`` an outline wider than the contour window; ``wide`` says the track keeps the
    stand-in for that (module docstring, "Width").
    """

    id: int
    north_m: float
    east_m: float
    width_m: float
    height_m: float
    sigma_m: float
    hits: int
    fused_hits: int
    first_t: float
    last_t: float
    confirmed: bool
    stale: bool
    width_source: WidthSource
    measured_hits: int = 0
    wide_hits: int = 0
    wide: bool = False


@dataclass(frozen=True, slots=True)
class Confirmed:
    """A track was confirmed: report it to the run (``SprayRun.report_obstacle``)."""

    track: Track


@dataclass(frozen=True, slots=True)
class Updated:
    """A confirmed track's estimate moved: ``SprayRun.update_obstacle``. ``previous`` is the
    last reported ``(north, east, width)``."""

    track: Track
    previous: tuple[float, float, float]

    @property
    def moved_m(self) -> float:
        return math.hypot(self.track.north_m - self.previous[0],
                          self.track.east_m - self.previous[1])


@dataclass(frozen=True, slots=True)
class Stale:
    """A confirmed track has not been detected for ``stale_after_s``; it is kept."""

    track: Track


@dataclass(frozen=True, slots=True)
class Reacquired:
    """A stale track was detected again."""

    track: Track


@dataclass(frozen=True, slots=True)
class Rejected:
    """A detection not used: ``reason`` is the pose history's (``"empty"``, ``"too_old"``,
    ``"too_new"``, ``"gap"``), ``"invalid"`` (not finite), ``"ground"`` (a ground return) or
    ``"full"`` (``max_tracks``)."""

    t: float
    reason: str
    detail: str


TrackEvent = Confirmed | Updated | Stale | Reacquired | Rejected


@dataclass(frozen=True, slots=True)
class _Sample:
    face_n: float
    face_e: float
    u_n: float  # unit bearing from the radar, route frame
    u_e: float
    var: float  # σ(R)²
    sigma: float


@dataclass
class _TrackState:
    id: int
    first_t: float
    radar_only_width_m: float
    samples: deque[_Sample] = field(default_factory=lambda: deque(maxlen=MAX_SAMPLES))
    hit_times: deque[float] = field(default_factory=deque)
    hits: int = 0
    fused_hits: int = 0
    measured_hits: int = 0  # fused with a measured width (not one-sided)
    fused_widths: deque[float] = field(default_factory=lambda: deque(maxlen=MAX_SAMPLES))
    height_m: float = 0.0
    last_t: float = -math.inf
    north_m: float = 0.0
    east_m: float = 0.0
    sigma_m: float = math.inf
    confirmed: bool = False
    stale: bool = False
    reported: tuple[float, float, float] | None = None
    wide_hits: int = 0
    wide: bool = False

    def width(self, fused_width_n: int) -> tuple[float, WidthSource]:
        measured = _upper_quantile(self.fused_widths, WIDTH_QUANTILE)
        if self.measured_hits >= fused_width_n and not self.wide:
            return measured, "camera"
        return max(self.radar_only_width_m, measured), "radar_only"


def _upper_quantile(values: Iterable[float], q: float) -> float:
    """The nearest-rank ``q`` quantile (the ⌈q·n⌉-th smallest), 0 for none."""
    ordered = sorted(values)
    if not ordered:
        return 0.0
    return ordered[max(0, math.ceil(q * len(ordered)) - 1)]


class Tracker:
    """Associates, confirms and refines obstacles; see the module docstring.

    ``range_sigma_m`` is the radar's range accuracy (Table 1), ``frame_period_s`` the camera's
    frame period (the unit of ``confirm_m``); :meth:`from_vehicle` takes both from the vehicle
    file.
    """

    def __init__(self, config: TrackerConfig, *, range_sigma_m: float,
                 frame_period_s: float, body_height_m: float = 0.0) -> None:
        if not (math.isfinite(range_sigma_m) and range_sigma_m >= 0):
            msg = f"range_sigma_m must be >= 0, got {range_sigma_m!r}"
            raise ValueError(msg)
        if not (math.isfinite(frame_period_s) and frame_period_s > 0):
            msg = f"frame_period_s must be > 0, got {frame_period_s!r}"
            raise ValueError(msg)
        self.config = config
        self.body_height_m = body_height_m
        self.range_sigma_m = range_sigma_m
        self.frame_period_s = frame_period_s
        self._tan_az = math.tan(math.radians(config.azimuth_sigma_deg))
        #: N of the last M frames: the N-th latest hit no older than this before the latest.
        self.confirm_window_s = (config.confirm_m - 0.5) * frame_period_s
        self._tracks: list[_TrackState] = []
        self._next_id = 0
        self._now = -math.inf  # the latest time seen, detections and ticks
        self._latest_t = -math.inf  # the latest detection time
        self.detections = 0
        #: The track the latest accepted detection went to (None before the first).
        self.last_track_id: int | None = None
        self.rejected: dict[str, int] = {}
        self.dropped_tentative = 0

    @classmethod
    def from_vehicle(cls, vehicle: VehicleConfig) -> Tracker:
        """From the vehicle file's ``[tracker]``, ``radar.range_accuracy_m``, ``camera.fps``
        and ``mounting.h_u_m``."""
        return cls(vehicle.tracker, range_sigma_m=vehicle.radar.range_accuracy_m,
                   frame_period_s=1.0 / vehicle.camera.fps,
                   body_height_m=vehicle.mounting.h_u_m)

    # -- queries ------------------------------------------------------------------------------

    @property
    def tracks(self) -> tuple[Track, ...]:
        """Every track held, tentative ones included, in creation order."""
        return tuple(self._snapshot(s) for s in self._tracks)

    @property
    def confirmed(self) -> tuple[Track, ...]:
        return tuple(self._snapshot(s) for s in self._tracks if s.confirmed)

    def sigma_m(self, range_m: float) -> float:
        """``σ(R)``: one detection's position error at range ``R`` (module docstring)."""
        return math.sqrt(self.range_sigma_m ** 2 + (range_m * self._tan_az) ** 2
                         + self.config.pose_sigma_m ** 2)

    def gate_m(self, range_m: float, width_m: float) -> float:
        """The association gate for a detection at ``range_m`` of an obstacle ``width_m``
        wide, around a settled track (``σ_T`` → 0): ``gate_sigma·σ(R) + width/2``, at most
        ``max_gate_m``."""
        c = self.config
        return min(c.max_gate_m, c.gate_sigma * self.sigma_m(range_m) + width_m / 2.0)

    # -- input --------------------------------------------------------------------------------

    def update(self, obstacle: Obstacle, history: PoseHistory) -> list[TrackEvent]:
        """One fused obstacle, placed with the pose at ``obstacle.t`` from ``history``."""
        try:
            pose = history.at(obstacle.t)
        except PoseUnavailable as err:
            self.detections += 1
            return [*self._age(obstacle.t), self._reject(obstacle.t, err.reason, str(err))]
        return self.add(obstacle, pose)

    def add(self, obstacle: Obstacle, pose: Pose) -> list[TrackEvent]:
        """One fused obstacle with the vehicle's pose *at its timestamp* (the caller's duty)."""
        self.detections += 1
        t = obstacle.t
        values = (t, obstacle.range_m, obstacle.azimuth_rad, obstacle.width_m,
                  *obstacle.position_m)
        if not all(math.isfinite(v) for v in values):
            return [self._reject(t, "invalid", f"non-finite detection {obstacle.as_dict()}")]
        x, y, z = obstacle.position_m
        face_n, face_e, up = pose.point_to_route(x, y, z)
        height = -pose.down_m + self.body_height_m + up
        if height < self.config.min_height_m:
            return [self._reject(t, "ground", f"reflecting point {height:.2f} m above the "
                                 f"ground (< tracker.min_height_m {self.config.min_height_m})")]
        self._latest_t = max(self._latest_t, t)
        events = self._age(t)
        fused = obstacle.source == "fused"
        c = self.config
        own_width = obstacle.width_m if fused and not obstacle.wide else c.radar_only_width_m
        bearing = math.radians(pose.heading_deg) + obstacle.azimuth_rad
        sigma = self.sigma_m(obstacle.range_m)
        sample = _Sample(face_n, face_e, math.cos(bearing), math.sin(bearing), sigma * sigma,
                         sigma)
        track = self._associate(sample, obstacle.range_m, own_width)
        if track is None:
            if len(self._tracks) >= c.max_tracks:
                events.append(self._reject(t, "full", f"{len(self._tracks)} tracks held "
                                           f"(max_tracks {c.max_tracks})"))
                return events
            track = _TrackState(self._next_id, t, c.radar_only_width_m)
            self._next_id += 1
            self._tracks.append(track)
        self._hit(track, sample, t, fused, obstacle.width_m, obstacle.height_m,
                  wide=obstacle.wide, measured=not obstacle.one_sided)
        self.last_track_id = track.id
        events.extend(self._report(track, t))
        return events

    def tick(self, now: float) -> list[TrackEvent]:
        """Advance the tracker's time to ``now`` (the caller's clock) to mark tracks stale.

        Tentative tracks are dropped on the detections' time line (a pipeline that delivers
        every detection late must still confirm), so ``tick`` never drops them.
        """
        return self._age(now)

    # -- internals ----------------------------------------------------------------------------

    def _reject(self, t: float, reason: str, detail: str) -> Rejected:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        return Rejected(t, reason, detail)

    def _centre_of(self, s: _Sample, width_m: float) -> tuple[float, float]:
        half = width_m / 2.0
        return s.face_n + half * s.u_n, s.face_e + half * s.u_e

    def _associate(self, sample: _Sample, range_m: float, own_width: float
                   ) -> _TrackState | None:
        """The nearest confirmed track whose gate holds the detection, else the nearest
        tentative one. Confirmed tracks first: otherwise a tentative track born of one
        detection in the tail of a confirmed one's scatter takes every detection nearer to it
        than to the confirmed estimate, confirms, and one pole becomes two."""
        best: _TrackState | None = None
        best_key = (True, math.inf)
        c = self.config
        for track in self._tracks:
            width, _ = track.width(c.fused_width_n)
            n, e = self._centre_of(sample, width)
            d = math.hypot(n - track.north_m, e - track.east_m)
            sigma = math.hypot(self.sigma_m(range_m), track.sigma_m)
            gate = min(c.max_gate_m, c.gate_sigma * sigma + max(width, own_width) / 2.0)
            key = (not track.confirmed, d)
            if d <= gate and key < best_key:
                best, best_key = track, key
        return best

    def _hit(self, track: _TrackState, sample: _Sample, t: float, fused: bool,
             width_m: float, height_m: float, *, wide: bool = False,
             measured: bool = True) -> None:
        track.samples.append(sample)
        track.hit_times.append(t)
        while len(track.hit_times) > self.config.confirm_n:
            track.hit_times.popleft()
        track.hits += 1
        if fused:
            track.fused_hits += 1
            if measured:
                track.measured_hits += 1
                track.fused_widths.append(width_m)
            track.wide_hits += wide
            track.wide = track.wide or (
                track.fused_hits >= self.config.fused_width_n
                and track.wide_hits >= WIDE_FRACTION * track.fused_hits)
        if math.isfinite(height_m):
            track.height_m = max(track.height_m, height_m)
        track.last_t = max(track.last_t, t)
        self._estimate(track)

    def _estimate(self, track: _TrackState) -> None:
        width, _ = track.width(self.config.fused_width_n)
        half = width / 2.0
        s = track.samples
        face = np.array([(x.face_n, x.face_e) for x in s])
        u = np.array([(x.u_n, x.u_e) for x in s])
        var = np.array([x.var for x in s])
        sigma = np.array([x.sigma for x in s])
        centres = face + half * u
        median = np.median(centres, axis=0)
        dist = np.hypot(*(centres - median).T)
        inlier = dist <= self.config.outlier_sigma * sigma + half
        if not inlier.any():  # cannot happen with a median, but never divide by nothing
            inlier[:] = True
        w = 1.0 / var[inlier]
        est = (centres[inlier] * w[:, None]).sum(axis=0) / w.sum()
        track.north_m, track.east_m = float(est[0]), float(est[1])
        track.sigma_m = float(1.0 / math.sqrt(w.sum()))

    def _report(self, track: _TrackState, t: float) -> list[TrackEvent]:
        events: list[TrackEvent] = []
        if track.stale:
            track.stale = False
            events.append(Reacquired(self._snapshot(track)))
        width, _ = track.width(self.config.fused_width_n)
        if not track.confirmed:
            times = track.hit_times
            if len(times) >= self.config.confirm_n and times[0] >= t - self.confirm_window_s:
                track.confirmed = True
                track.reported = (track.north_m, track.east_m, width)
                events.append(Confirmed(self._snapshot(track)))
            return events
        previous = track.reported
        assert previous is not None
        moved = math.hypot(track.north_m - previous[0], track.east_m - previous[1])
        if moved > self.config.update_m or abs(width - previous[2]) > self.config.update_m:
            track.reported = (track.north_m, track.east_m, width)
            events.append(Updated(self._snapshot(track), previous))
        return events

    def _age(self, now: float) -> list[TrackEvent]:
        self._now = max(self._now, now)
        now = self._now
        events: list[TrackEvent] = []
        keep: list[_TrackState] = []
        for track in self._tracks:
            if not track.confirmed:
                if track.last_t < self._latest_t - self.confirm_window_s:
                    self.dropped_tentative += 1
                    continue
            elif not track.stale and now - track.last_t > self.config.stale_after_s:
                track.stale = True
                events.append(Stale(self._snapshot(track)))
            keep.append(track)
        self._tracks = keep
        return events

    def _snapshot(self, s: _TrackState) -> Track:
        width, source = s.width(self.config.fused_width_n)
        return Track(s.id, s.north_m, s.east_m, width, s.height_m, s.sigma_m, s.hits,
                     s.fused_hits, s.first_t, s.last_t, s.confirmed, s.stale, source,
                     measured_hits=s.measured_hits, wide_hits=s.wide_hits, wide=s.wide)
