"""The obstacle tracker (:mod:`avoidd.perception.tracker`) and the run's update entry point."""

from __future__ import annotations

import asyncio
import math
from dataclasses import replace
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from avoidd.config import FieldConfig, GeoPoint, load_vehicle
from avoidd.config.models import TrackerConfig
from avoidd.flight.spray_run import SprayRun, plan_spray_route
from avoidd.flight.vehicle import Vehicle
from avoidd.perception.obstacle import Obstacle, Source
from avoidd.perception.pose_history import Pose, PoseHistory
from avoidd.perception.tracker import (
    WIDE_FRACTION,
    WIDTH_QUANTILE,
    Confirmed,
    Reacquired,
    Rejected,
    Stale,
    Tracker,
    TrackEvent,
    Updated,
)
from avoidd.planning.geo import LocalFrame
from avoidd.planning.raster import Circle

ROOT = Path(__file__).resolve().parent.parent
VEHICLE = load_vehicle(ROOT / "configs" / "vehicle.toml")
HOME = (32.199194, 119.502194)


def _strip() -> FieldConfig:
    frame = LocalFrame(*HOME)
    corners = [(-6.0, -34.0), (-6.0, 2.0), (6.0, 2.0), (6.0, -34.0)]
    return FieldConfig(kind="field", name="strip",
                       boundary=tuple(frame.to_geodetic(n, e)[:2] for n, e in corners),
                       exclusion_zones=(), spray_altitude_m=2.0, speed_mps=2.0,
                       swath_width_m=4.0, row_heading_deg=270.0, headland_margin_m=2.0,
                       takeoff=GeoPoint(lat=HOME[0], lon=HOME[1]))


class TestSprayRunUpdate:
    """``SprayRun.update_obstacle``: a refined estimate replaces the reported one."""

    def _run(self) -> SprayRun:
        field = _strip()
        # The vehicle is never used by report/update: no connection is needed.
        return SprayRun(cast(Vehicle, object()), plan_spray_route(field, VEHICLE), VEHICLE,
                        field_cfg=field)

    def test_update_replaces_the_disc_and_the_metrics_entry(self) -> None:
        run = self._run()

        async def go() -> None:
            await run.report_obstacle(10.0, -12.0, 1.0)
            await run.report_obstacle(0.0, -21.0, 0.4)
            run.metrics.obstacles[0].update((10.0, -8.0))  # closest approach so far: 3.5 m
            await run.update_obstacle(0, 10.2, -12.1, 0.5)

        asyncio.run(go())
        assert run.obstacles == (Circle(10.2, -12.1, 0.25), Circle(0.0, -21.0, 0.2))
        m = run.metrics.obstacles[0]
        assert (m.north, m.east, m.width_m) == (10.2, -12.1, 0.5)
        assert m.min_distance_m == pytest.approx(3.5)

    def test_unknown_index_is_refused(self) -> None:
        run = self._run()
        with pytest.raises(IndexError, match="no obstacle 0"):
            asyncio.run(run.update_obstacle(0, 1.0, 1.0, 1.0))
        asyncio.run(run.report_obstacle(1.0, 1.0, 1.0))
        with pytest.raises(IndexError):
            asyncio.run(run.update_obstacle(-1, 1.0, 1.0, 1.0))
        assert run.obstacles == (Circle(1.0, 1.0, 0.5),)


# ---------------------------------------------------------------------------------------------
# The tracker (pure)
# ---------------------------------------------------------------------------------------------

FPS = VEHICLE.camera.fps
L_R = VEHICLE.mounting.l_r_m  # the radar is this far forward of the body origin (Eq. 4)
FOV = math.radians(VEHICLE.radar.fov_azimuth_deg)


def tracker(*, fused_width_n: int | None = None) -> Tracker:
    """The vehicle file's tracker; with ``fused_width_n``, that many fused detections
    before the camera's width counts (the mechanism's tests: the file's 30 take 1 s)."""
    if fused_width_n is None:
        return Tracker.from_vehicle(VEHICLE)
    cfg = VEHICLE.model_copy(update={"tracker": VEHICLE.tracker.model_copy(
        update={"fused_width_n": fused_width_n})})
    return Tracker.from_vehicle(cfg)


def flying_west(t: float, *, t0: float = 0.0, speed: float = 2.0, north: float = 0.0) -> Pose:
    """The vehicle on an east→west row (heading 270°) through the route origin at t0."""
    return Pose(t, north, -speed * (t - t0), -2.0, 270.0, (0.0, -speed, 0.0))


def detect(pose: Pose, centre: tuple[float, float], width: float, *, t: float | None = None,
           rng: np.random.Generator | None = None, range_sigma: float = 0.0,
           azimuth_sigma_deg: float = 0.0, source: Source = "fused",
           measured_width: float | None = None) -> Obstacle | None:
    """What the fusion reports of a round obstacle seen from ``pose``: range to its near face,
    bearing of its centre from the radar (with noise), the near-face point in the body frame.
    None outside the radar's view (Table 1: ±25°, 1–30 m)."""
    rn, re = pose.body_to_route(0.0, L_R)
    dn, de = centre[0] - rn, centre[1] - re
    r = math.hypot(dn, de) - width / 2
    az = (math.atan2(de, dn) - math.radians(pose.heading_deg) + math.pi) % (2 * math.pi) - math.pi
    if rng is not None:
        r += rng.normal(0.0, range_sigma)
        az += math.radians(rng.normal(0.0, azimuth_sigma_deg))
    if not (1.0 <= r <= 30.0 and abs(az) <= FOV):
        return None
    w = width if measured_width is None else measured_width
    return Obstacle(pose.t if t is None else t, r, az,
                    (r * math.sin(az), L_R + r * math.cos(az), -0.14), w, 8.0, None, source)


def fly(tr: Tracker, obstacles: list[tuple[tuple[float, float], float]], *, seconds: float,
        rng: np.random.Generator | None = None, azimuth_sigma_deg: float = 1.0,
        underestimate: float = 0.273) -> list[TrackEvent]:
    """Fly west at 2 m/s for ``seconds``; each camera frame fuses one obstacle in view, in
    turn (the radar's nearest target alternates); widths measured short by up to
    ``underestimate`` (Table 4)."""
    events: list[TrackEvent] = []
    k = 0
    for i in range(round(seconds * FPS)):
        pose = flying_west(i / FPS)
        seen = [d for c, w in obstacles
                if (d := detect(pose, c, w, rng=rng, range_sigma=0.05,
                                azimuth_sigma_deg=azimuth_sigma_deg,
                                measured_width=w * (1 - (rng.uniform(0, underestimate)
                                                         if rng is not None else 0.0))))
                is not None]
        if seen:
            events += tr.add(seen[k % len(seen)], pose)
            k += 1
    return events


def of(kind: type[Any], events: list[TrackEvent]) -> list[Any]:
    return [e for e in events if isinstance(e, kind)]


class TestAssociation:
    def test_one_pole_from_a_moving_vehicle_is_one_track(self) -> None:
        """~300 noisy detections of one wire pole over a 10 s approach: one track, reported
        once, where the pole is."""
        tr = tracker()
        pole = (0.8, -24.0)
        events = fly(tr, [(pole, 0.3)], seconds=10.0, rng=np.random.default_rng(1))
        assert len(tr.tracks) == 1
        (track,) = tr.tracks
        assert track.confirmed
        assert track.hits > 250
        assert len(of(Confirmed, events)) == 1
        assert math.hypot(track.north_m - pole[0], track.east_m - pole[1]) < 0.1
        assert track.width_m == pytest.approx(0.3, abs=0.02)
        assert track.width_source == "camera"

    def test_scenario_c_pole_and_tree_9_m_apart_stay_two(self) -> None:
        """§2.6 Scenario C: a pole and a tree 9 m apart along the row, detected in turn."""
        tr = tracker()
        pole, tree = (0.5, -20.0), (-0.5, -29.0)
        events = fly(tr, [(pole, 0.3), (tree, 1.0)], seconds=9.0,
                     rng=np.random.default_rng(2), azimuth_sigma_deg=2.0)
        confirmed = tr.confirmed
        assert len(confirmed) == 2
        assert len(of(Confirmed, events)) == 2
        by_east = sorted(confirmed, key=lambda t: -t.east_m)
        for track, (truth, width) in zip(by_east, [(pole, 0.3), (tree, 1.0)], strict=True):
            assert math.hypot(track.north_m - truth[0], track.east_m - truth[1]) < 0.25
            # Measured up to 27.3 % short (uniformly): the largest is within a few per cent.
            assert width * (1 - 0.273 * 0.3) <= track.width_m <= width + 0.05
        assert not [t for t in tr.tracks if not t.confirmed]

    def test_the_gate_never_spans_scenario_c(self) -> None:
        """The gate at the radar's farthest range, for the widest obstacle, stays under half
        of 9 m; its documented values."""
        tr = tracker()
        assert tr.gate_m(30.0, 1.0) == pytest.approx(3.68, abs=0.01)
        assert tr.gate_m(10.0, 0.3) == pytest.approx(1.30, abs=0.01)
        assert tr.gate_m(1000.0, 1.0) == VEHICLE.tracker.max_gate_m < 4.5


class TestConfirmation:
    def test_only_after_n_consistent_detections(self) -> None:
        tr = tracker()
        n = VEHICLE.tracker.confirm_n
        pole = (0.0, -15.0)
        for i in range(n):
            pose = flying_west(i / FPS)
            d = detect(pose, pole, 0.3)
            assert d is not None
            events = tr.add(d, pose)
            assert bool(of(Confirmed, events)) == (i == n - 1)
        assert tr.confirmed[0].hits == n

    def test_a_single_spurious_return_never_confirms(self) -> None:
        """A return from nowhere amid a pole's detections: never confirmed, dropped once it
        has left the confirmation window, and the pole's track is untouched by it."""
        tr = tracker()
        pole = (0.0, -15.0)
        events: list[TrackEvent] = []
        for i in range(60):
            pose = flying_west(i / FPS)
            d = detect(pose, (3.0, -12.0) if i == 5 else pole, 0.3)
            assert d is not None
            events += tr.add(d, pose)
        assert len(of(Confirmed, events)) == 1
        assert len(tr.tracks) == 1
        assert tr.dropped_tentative == 1
        assert math.hypot(tr.tracks[0].north_m, tr.tracks[0].east_m + 15.0) < 0.01

    def test_n_detections_spread_over_more_than_m_frames_do_not_confirm(self) -> None:
        """N of the last M: three returns, each 10 frames apart, are not consistent enough."""
        tr = tracker()
        m = VEHICLE.tracker.confirm_m
        pole = (0.0, -15.0)
        for i in range(0, 6 * m, m // 2 + 3):
            pose = flying_west(i / FPS)
            d = detect(pose, pole, 0.3)
            assert d is not None
            assert not of(Confirmed, tr.add(d, pose))
        assert not tr.confirmed


class TestPlacementInTime:
    def test_a_stale_detection_is_placed_where_the_vehicle_was(self) -> None:
        """The frame was taken at t = 11.5 s but is tracked at t = 12 s, when the vehicle is
        1 m further west: the obstacle goes where it is, from the pose at 11.5 s."""
        history = PoseHistory()
        for i in range(int(12.0 * 50) + 1):  # telemetry at 50 Hz up to now = 12 s
            history.add(flying_west(i / 50))
        pole = (1.0, -30.0)
        tr = tracker(fused_width_n=2)  # the camera's 0.3 m, so the centre is the pole's
        taken = [11.5 + k / FPS for k in range(-2, 1)]
        for t in taken:
            d = detect(flying_west(t), pole, 0.3)
            assert d is not None
            tr.update(d, history)
        (track,) = tr.confirmed
        assert math.hypot(track.north_m - pole[0], track.east_m - pole[1]) < 1e-6
        # With the newest pose ("now") instead, it would be a metre off.
        now = tracker()
        newest = history.newest
        assert newest is not None
        for t in taken:
            d = detect(flying_west(t), pole, 0.3)
            assert d is not None
            now.add(d, newest)
        assert math.hypot(now.tracks[0].north_m - pole[0],
                          now.tracks[0].east_m - pole[1]) > 0.9

    def test_no_pose_then_no_guess(self) -> None:
        """A detection newer than the telemetry (beyond the extrapolation bound) is rejected
        with the history's reason, and counted."""
        history = PoseHistory()
        history.add(flying_west(0.0))
        history.add(flying_west(0.02))
        d = detect(flying_west(1.0), (0.0, -15.0), 0.3)
        assert d is not None
        events = tracker().update(d, history)
        assert [(type(e), e.reason) for e in events if isinstance(e, Rejected)] == [
            (Rejected, "too_new")]


class TestWidth:
    def test_radar_only_gets_the_conservative_width(self) -> None:
        """Camera silent: the obstacle is still confirmed, radar_only_width_m wide, its near
        edge where the radar measured the face."""
        tr = tracker()
        pole = (0.0, -15.0)
        events: list[TrackEvent] = []
        for i in range(5):
            pose = flying_west(i / FPS)
            d = detect(pose, pole, 0.3, source="radar_only", measured_width=0.05)
            assert d is not None
            events += tr.add(d, pose)
        (confirmed,) = of(Confirmed, events)
        w = VEHICLE.tracker.radar_only_width_m
        assert confirmed.track.width_m == w
        assert confirmed.track.width_source == "radar_only"
        # Face at east −14.85; centre half the conservative width beyond it.
        assert confirmed.track.east_m == pytest.approx(-14.85 - w / 2)

    def test_the_camera_width_replaces_it(self) -> None:
        """From the ``fused_width_n``-th fused detection (here the second) the largest
        measured width is the track's; the run is told (Updated) because the width and the
        centre moved."""
        tr = tracker(fused_width_n=2)
        pole = (0.0, -15.0)
        events: list[TrackEvent] = []
        widths: list[tuple[Source, float]] = [("radar_only", 0.0)] * 4 + [
            ("fused", 0.30), ("fused", 0.25), ("fused", 0.35), ("fused", 0.20)]
        for i, (source, measured) in enumerate(widths):
            pose = flying_west(i / FPS)
            d = detect(pose, pole, 0.3, source=source, measured_width=measured or None)
            assert d is not None
            events += tr.add(d, pose)
            seen = sorted(w for _, w in widths[4:i + 1])
            assert tr.tracks[0].width_m == (VEHICLE.tracker.radar_only_width_m if i < 5
                                            else seen[math.ceil(WIDTH_QUANTILE * len(seen)) - 1])
        (update,) = of(Updated, events)
        assert update.previous[2] == VEHICLE.tracker.radar_only_width_m
        assert update.track.width_m == pytest.approx(0.30)
        # The centre moves by half the change of width along the bearing.
        assert update.moved_m == pytest.approx((VEHICLE.tracker.radar_only_width_m - 0.30) / 2,
                                               abs=0.01)
        assert tr.tracks[0].width_m == 0.35  # the largest of four

    def test_the_vehicle_file_waits_a_second_of_contours(self) -> None:
        """configs/vehicle.toml: the radar-only stand-in stands until the 30th fused
        detection (1 s of frames: a tree's first contours are its trunk), then the largest
        measured width replaces it."""
        assert VEHICLE.tracker.fused_width_n == round(VEHICLE.camera.fps)
        tr = tracker()
        pole = (0.0, -15.0)
        for i in range(31):
            pose = flying_west(i / FPS)
            d = detect(pose, pole, 0.3, source="fused", measured_width=0.3 + 0.001 * i)
            assert d is not None
            tr.add(d, pose)
            expected = (VEHICLE.tracker.radar_only_width_m if i < 29
                        else pytest.approx(0.3 + 0.001 * i))
            assert tr.tracks[0].width_m == expected, i
        assert tr.tracks[0].east_m == pytest.approx(-15.0 + 0.15 - 0.175, abs=0.01)

    def test_a_crown_seen_on_few_frames_is_the_width(self) -> None:
        """A tree's contour is its trunk on most frames and its crown on the rest: the crown
        is the width, though it is measured on one frame in eight."""
        tr = tracker()
        tree = (0.0, -25.0)
        for i in range(40):
            pose = flying_west(i / FPS)
            d = detect(pose, tree, 1.5, source="fused",
                       measured_width=1.5 if i % 8 == 7 else 0.3)
            assert d is not None
            tr.add(d, pose)
        assert tr.tracks[0].width_m == pytest.approx(1.5)


    def test_a_crown_on_a_quarter_of_the_frames_keeps_the_conservative_width(self) -> None:
        """A trunk whose crown runs out of the search window (``wide``) on one frame in four
        keeps the radar-only stand-in for the rest of the run, however many narrow contours
        follow; a pole wide on a few frames (fewer than a quarter) is sized by the camera."""
        tr = tracker()
        tree, pole = (0.0, -25.0), (0.0, -15.0)
        for i in range(90):
            pose = flying_west(i / FPS)
            d = detect(pose, tree, 2.5, source="fused", measured_width=0.3)
            assert d is not None
            tr.add(replace(d, wide=(i < 40 and i % 4 == 0)), pose)
            assert tr.tracks[0].width_m == VEHICLE.tracker.radar_only_width_m, i
        (track,) = tr.tracks
        assert track.fused_hits == track.measured_hits == 90
        assert (track.wide_hits, track.wide) == (10, True)
        assert track.width_source == "radar_only"
        tr = tracker()
        for i in range(90):
            pose = flying_west(i / FPS)
            d = detect(pose, pole, 0.3, source="fused", measured_width=0.3)
            assert d is not None
            tr.add(replace(d, wide=(i % 5 == 2 and i < 30)), pose)  # 6 of 30: a fifth
        assert tr.tracks[0].width_m == pytest.approx(0.3)
        assert tr.tracks[0].width_source == "camera"
        assert (tr.tracks[0].wide_hits, tr.tracks[0].wide) == (6, False)

    def test_wide_is_judged_from_the_width_switch_on(self) -> None:
        """Before ``fused_width_n`` fused detections the stand-in holds anyway; from then on
        the share of wide ones decides, once and for good."""
        assert WIDE_FRACTION == 0.25
        n = VEHICLE.tracker.fused_width_n
        tr = tracker()
        pole = (0.0, -15.0)
        widths = []
        for i in range(n + 40):
            pose = flying_west(i / FPS)
            d = detect(pose, pole, 0.3, source="fused", measured_width=0.3)
            assert d is not None
            # 7 wide of the first 30 (< a quarter), then wide ones until a quarter is reached.
            wide = i in range(0, 28, 4) or i >= n + 3
            tr.add(replace(d, wide=wide), pose)
            widths.append(tr.tracks[0].width_m)
        assert widths[n - 2] == VEHICLE.tracker.radar_only_width_m  # 29 fused: the stand-in
        assert widths[n - 1] == pytest.approx(0.3)  # 7 wide of 30 at the switch
        assert widths[n + 3] == pytest.approx(0.3)  # 8 of 34
        assert widths[n + 4] == VEHICLE.tracker.radar_only_width_m  # 9 of 35: a quarter
        assert widths[-1] == VEHICLE.tracker.radar_only_width_m

    def test_a_one_sided_outline_is_no_width(self) -> None:
        """A pole passed close by fills the view: the outline in the radar's band is one of
        its sides and carries the contour search's stand-in width. Such fused detections
        neither size the track (largest of the measured widths) nor count towards the
        step down from the radar-only stand-in."""
        n = VEHICLE.tracker.fused_width_n
        tr = tracker()
        pole = (0.0, -15.0)
        widths = []
        for i in range(n + 20):
            pose = flying_west(i / FPS)
            one_sided = i % 3 == 0  # a third of them, the stand-in's 1.25 m
            d = detect(pose, pole, 0.3, source="fused",
                       measured_width=1.25 if one_sided else 0.3)
            assert d is not None
            tr.add(replace(d, one_sided=one_sided), pose)
            widths.append(tr.tracks[0].width_m)
        (track,) = tr.tracks
        assert track.fused_hits == n + 20
        assert track.measured_hits == sum(1 for i in range(n + 20) if i % 3 != 0)
        # n measured ones are in after 1.5 n detections (two of every three)
        assert widths[math.ceil(1.5 * n) - 3] == VEHICLE.tracker.radar_only_width_m
        assert widths[-1] == pytest.approx(0.3)
        assert track.width_source == "camera"

    def test_a_wide_radar_only_detection_is_not_a_crown(self) -> None:
        """Only a contour can be wide: the flag on a radar-only detection changes nothing."""
        tr = tracker(fused_width_n=2)
        pole = (0.0, -15.0)
        sources: list[Source] = ["radar_only", "fused", "fused", "fused"]
        for i, source in enumerate(sources):
            pose = flying_west(i / FPS)
            d = detect(pose, pole, 0.3, source=source, measured_width=0.3)
            assert d is not None
            tr.add(replace(d, wide=(source == "radar_only")), pose)
        assert tr.tracks[0].width_m == pytest.approx(0.3)


class TestRefinement:
    @settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(across=st.floats(-2.0, 2.0), along=st.floats(12.0, 28.0),
           azimuth_sigma_deg=st.floats(0.0, 2.0), seed=st.integers(0, 2**32 - 1))
    # Once split into two confirmed tracks, before confirmed tracks took precedence.
    @example(across=0.0, along=15.0, azimuth_sigma_deg=2.0, seed=34128958)
    def test_converges_on_the_true_centre(self, across: float, along: float,
                                          azimuth_sigma_deg: float, seed: int) -> None:
        """Property: with the radar's σ = 5 cm (Table 1), a bearing noise up to 2° and widths
        up to 27.3 % short (Table 4), the estimate of a pole's centre ends within 15 cm of it
        and the estimated width is not wider than the widest true one."""
        tr = tracker()
        pole = (across, -along)
        fly(tr, [(pole, 0.3)], seconds=(along - 3.0) / 2.0, rng=np.random.default_rng(seed),
            azimuth_sigma_deg=azimuth_sigma_deg)
        confirmed = tr.confirmed
        assert len(confirmed) == 1
        track = confirmed[0]
        assert math.hypot(track.north_m - pole[0], track.east_m - pole[1]) < 0.15
        assert 0.3 * (1 - 0.273) <= track.width_m <= 0.3

    def test_updated_when_the_estimate_moves(self) -> None:
        """Early detections biased by 0.6 m to the side, later ones true: the refined estimate
        is reported once it has moved more than update_m."""
        tr = tracker()
        pole = (0.0, -20.0)
        events: list[TrackEvent] = []
        for i in range(40):
            pose = flying_west(i / FPS)
            d = detect(pose, (0.6, -20.0) if i < 4 else pole, 0.3)
            assert d is not None
            events += tr.add(d, pose)
        updates = of(Updated, events)
        assert updates
        assert all(u.moved_m > VEHICLE.tracker.update_m or
                   abs(u.track.width_m - u.previous[2]) > VEHICLE.tracker.update_m
                   for u in updates)
        assert abs(tr.tracks[0].north_m) < 0.25


class TestStaleness:
    def test_kept_but_marked_stale_and_reacquired(self) -> None:
        tr = tracker()
        pole = (0.0, -15.0)
        for i in range(5):
            pose = flying_west(i / FPS)
            d = detect(pose, pole, 0.3)
            assert d is not None
            tr.add(d, pose)
        last = tr.confirmed[0].last_t
        assert not tr.tick(last + 0.9)
        (stale,) = tr.tick(last + VEHICLE.tracker.stale_after_s + 0.1)
        assert isinstance(stale, Stale)
        assert not tr.tick(last + 600.0)  # once, and kept for the run
        assert tr.confirmed[0].stale
        pose = flying_west(2.0)
        d = detect(pose, pole, 0.3, t=last + 601.0)
        assert d is not None
        events = tr.add(d, pose)
        assert [type(e) for e in events] == [Reacquired]
        assert len(tr.tracks) == 1
        assert not tr.tracks[0].stale

    def test_tick_does_not_drop_tentative_tracks_of_a_late_pipeline(self) -> None:
        """Tentative tracks age on the detections' time line, not the caller's clock."""
        tr = tracker()
        pose = flying_west(0.0)
        d = detect(pose, (0.0, -15.0), 0.3)
        assert d is not None
        tr.add(d, pose)
        tr.tick(5.0)
        assert len(tr.tracks) == 1

    def test_max_tracks(self) -> None:
        cfg = VEHICLE.tracker.model_copy(update={"max_tracks": 2})
        tr = Tracker(cfg, range_sigma_m=0.05, frame_period_s=1 / FPS)
        pose = flying_west(0.0)
        events: list[TrackEvent] = []
        for north in (-4.0, 0.0, 4.0):
            d = detect(pose, (north, -20.0), 0.3)
            assert d is not None
            events += tr.add(d, pose)
        assert [e.reason for e in events if isinstance(e, Rejected)] == ["full"]
        assert tr.rejected == {"full": 1}


def test_config_confirm_n_within_confirm_m() -> None:
    with pytest.raises(ValidationError, match="confirm_n"):
        TrackerConfig.model_validate({**VEHICLE.tracker.model_dump(), "confirm_n": 20})


class TestGroundReturns:
    """Returns from the ground (the radar's lower beam edge, flying low) are not obstacles."""

    def test_ground_point_rejected_pole_point_kept(self) -> None:
        tr = tracker()
        pose = flying_west(0.0)  # 2 m above the take-off point
        # The beam's lower edge (-15°) from the radar (2 + 0.32 - 0.14 = 2.18 m up) meets the
        # ground 8.1 m ahead: body Z of that point = -(2 + 0.32).
        ground = Obstacle(0.0, 8.4, 0.0, (0.0, L_R + 8.1, -2.32), 1.0, 12.0, None, "radar_only")
        events = tr.add(ground, pose)
        assert [(type(e), e.reason) for e in events if isinstance(e, Rejected)] == [
            (Rejected, "ground")]
        assert tr.tracks == ()
        assert tr.rejected == {"ground": 1}
        # Just above the threshold (0.3 m above the ground) it is a detection.
        low = Obstacle(0.0, 8.4, 0.0, (0.0, L_R + 8.1, -2.32 + 0.31), 1.0, 12.0, None,
                       "radar_only")
        tr.add(low, pose)
        assert len(tr.tracks) == 1

    def test_ground_seen_pitched_is_ground(self) -> None:
        """Accelerating at 1 m, pitched 12° nose down: the radar's lower beam edge (-15° in
        its own frame) meets the ground 2.9 m ahead. Through the pose's pitch that return is
        on the ground and rejected; taken as level it would be 0.6 m up, an obstacle (the
        ghosts that held every FPC 1 run)."""
        mounting = VEHICLE.mounting
        radar_z = mounting.h_r_m - mounting.h_u_m  # radar below the body origin (Eq. 4)
        pitch, edge = math.radians(-12.0), math.radians(-15.0)
        radar_up = 1.0 + mounting.h_u_m + radar_z  # above the ground, flying at 1 m
        r = radar_up / math.sin(-(pitch + edge))
        body = (0.0, L_R + r * math.cos(edge), radar_z + r * math.sin(edge))
        ghost = Obstacle(0.0, r, 0.0, body, 1.0, 6.0, None, "radar_only")
        pitched = Pose(0.0, 0.0, 0.0, -1.0, 270.0, (0.0, -1.0, 0.0), 0.0, -12.0)
        tr = tracker()
        assert [e.reason for e in tr.add(ghost, pitched) if isinstance(e, Rejected)] == [
            "ground"]
        level = Pose(0.0, 0.0, 0.0, -1.0, 270.0, (0.0, -1.0, 0.0))
        assert [e for e in tracker().add(ghost, level) if isinstance(e, Rejected)] == []

    def test_height_uses_the_pose_altitude_and_the_body_height(self) -> None:
        """Standing on the ground (down = 0) a point level with the radar (0.18 m above the
        ground, H_r) is below the threshold; the same body point at 2 m is not."""
        tr = tracker()
        radar_level = Obstacle(0.0, 5.0, 0.0, (0.0, L_R + 5.0, -0.14), 0.3, 8.0, None, "fused")
        standing = Pose(0.0, 0.0, 0.0, 0.0, 270.0, (0.0, 0.0, 0.0))
        assert [e.reason for e in tr.add(radar_level, standing)
                if isinstance(e, Rejected)] == ["ground"]
        assert [e for e in tr.add(radar_level, flying_west(0.1)) if isinstance(e, Rejected)] == []
