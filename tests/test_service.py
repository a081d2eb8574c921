"""avoidd.service's pure parts: the sensor judge ("blind is not clear") and the radar's FOV."""

from __future__ import annotations

import math

import pytest

from avoidd.config import load_vehicle
from avoidd.config.models import SensingConfig
from avoidd.service import IN_VIEW_S, Health, SensorJudge, latency_origin, radar_fov
from tests.conftest import ROOT

VEHICLE = load_vehicle(ROOT / "configs" / "vehicle.toml")
OK = Health("ok", "ok")


def judge(**policy: object) -> SensorJudge:
    sensing = VEHICLE.sensing.model_copy(update=policy)
    assert isinstance(sensing, SensingConfig)
    return SensorJudge(sensing, radar_only_width_m=2.5, time_scale=1.0)


def names(verdict: object) -> list[str]:
    return [e for e, _ in verdict.events]  # type: ignore[attr-defined]


def test_a_short_radar_gap_is_not_a_loss() -> None:
    """Stale for less than sensing.radar_lost_after_s: still seeing, nothing logged."""
    j = judge(radar_lost_after_s=0.2)
    assert j.judge(OK, 0.0).blind is None
    v = j.judge(Health("stale", "ok"), 1.0)
    assert (v.blind, names(v)) == (None, [])
    v = j.judge(Health("stale", "ok"), 1.19)
    assert (v.blind, names(v)) == (None, [])
    assert j.judge(OK, 1.25).blind is None
    v = j.judge(Health("stale", "ok"), 2.0)  # a new gap starts its own grace
    assert v.blind is None


def test_radar_lost_after_the_grace_and_back() -> None:
    j = judge(radar_lost_after_s=0.2, radar_lost="hold")
    j.judge(OK, 0.0)
    j.judge(Health("stale", "ok"), 1.0)
    v = j.judge(Health("stale", "ok"), 1.21)
    assert v.blind == "radar stale"
    assert not v.for_operator
    assert v.events == (("sensing.radar_lost", {"radar": "stale", "action": "hold"}),)
    v = j.judge(Health("stale", "ok"), 1.5)
    assert v.blind == "radar stale"
    assert v.events == ()  # logged once per transition
    v = j.judge(OK, 2.0)
    assert v.blind is None
    assert names(v) == ["sensing.radar_back"]


def test_port_gone_is_lost_at_once_and_the_time_scale_shortens_the_grace() -> None:
    j = judge(radar_lost_after_s=0.2)
    j.judge(OK, 0.0)
    assert j.judge(Health("lost", "ok"), 0.01).blind == "radar lost"
    fast = SensorJudge(VEHICLE.sensing.model_copy(update={"radar_lost_after_s": 0.3}),
                       radar_only_width_m=2.5, time_scale=3.0)
    fast.judge(OK, 0.0)
    fast.judge(Health("stale", "ok"), 1.0)
    assert fast.judge(Health("stale", "ok"), 1.09).blind is None
    assert fast.judge(Health("stale", "ok"), 1.11).blind == "radar stale"


def test_hold_for_operator() -> None:
    j = judge(radar_lost="hold_for_operator", radar_lost_after_s=0.0)
    j.judge(OK, 0.0)
    v = j.judge(Health("stale", "ok"), 0.1)
    assert v.blind == "radar stale"
    assert v.for_operator


@pytest.mark.parametrize(("policy", "blind", "for_operator"), [
    ("radar_only", None, False), ("hold", "camera silent", False),
    ("hold_for_operator", "camera silent", True)])
def test_camera_lost_policies(policy: str, blind: str | None, for_operator: bool) -> None:
    j = judge(camera_lost=policy)
    j.judge(OK, 0.0)
    v = j.judge(Health("ok", "silent"), 1.0)
    assert (v.blind, v.for_operator) == (blind, for_operator)
    assert v.events == (("sensing.camera_lost", {"action": policy,
                                                  "radar_only_width_m": 2.5}),)
    v = j.judge(OK, 2.0)
    assert v.blind is None
    assert names(v) == ["sensing.camera_back"]


def test_radar_loss_wins_over_the_camera() -> None:
    j = judge(camera_lost="hold_for_operator", radar_lost="hold", radar_lost_after_s=0.0)
    j.judge(OK, 0.0)
    v = j.judge(Health("lost", "silent"), 1.0)
    assert v.blind == "radar lost"
    assert not v.for_operator
    assert names(v) == ["sensing.radar_lost", "sensing.camera_lost"]


def test_first_judgement_of_a_bad_sensor_is_logged() -> None:
    """A sensor already down when the run starts is reported (there was no 'before')."""
    v = judge(radar_lost_after_s=0.0).judge(Health("lost", "ok"), 0.0)
    assert names(v) == ["sensing.radar_lost"]


def test_radar_fov_from_the_vehicle_file() -> None:
    fov = radar_fov(VEHICLE)
    assert fov.azimuth_half_rad == pytest.approx(math.radians(25.0))
    assert fov.elevation_half_rad == pytest.approx(math.radians(15.0))
    assert (fov.min_range_m, fov.max_range_m) == (1.0, 30.0)


class TestLatencyOrigin:
    """A manoeuvre's latency starts at the detection that triggered it, not a later one."""

    def test_detections_during_planning_do_not_count(self) -> None:
        # Frames at 30 fps; the run decided at 10.05; planning took 0.1 s, frames kept coming.
        seen = [10.0 + k / 30 for k in range(8)]
        assert latency_origin(seen, 10.05) == (pytest.approx(10.0 + 1 / 30), "detection")

    def test_out_of_view_is_the_decision(self) -> None:
        """An obstacle last seen long before the decision (confirmed on an earlier row)."""
        assert latency_origin([3.0, 3.1], 10.0) == (10.0, "map")
        assert latency_origin([], 10.0) == (10.0, "map")
        assert latency_origin([10.0 - IN_VIEW_S], 10.0) == (10.0 - IN_VIEW_S, "detection")

    def test_without_a_decision_time_the_newest(self) -> None:
        assert latency_origin([1.0, 2.0], None) == (2.0, "detection")
        assert latency_origin([], None) == (None, "detection")
