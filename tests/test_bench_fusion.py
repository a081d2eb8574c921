"""Tests for ``avoidd bench fusion`` (avoidd.bench.fusion) and its scenes (avoidd.bench.scene)."""

from __future__ import annotations

import contextlib
import inspect
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from avoidd.bench import fusion
from avoidd.bench.scene import Column, radar_height, render
from avoidd.cli.daemon import main
from avoidd.config import load_vehicle
from avoidd.perception.contour import ContourParams, extract
from avoidd.perception.projection import Extrinsics, project, radar_to_cartesian

ROOT = Path(__file__).resolve().parent.parent
VEHICLE = load_vehicle(ROOT / "configs" / "vehicle.toml")
EXT = Extrinsics.from_config(VEHICLE.mounting)


@pytest.fixture(scope="module")
def reduced(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    """One reduced run (one seed, no standing pose, a short timing loop), through the CLI."""
    out = tmp_path_factory.mktemp("bench")
    return _run_cli(out), out


def _run_cli(out: Path) -> dict[str, Any]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        status = main(["bench", "fusion", "--seeds", "1", "--no-standing", "--timing-frames",
                       "5", "--loop-seconds", "1", "--out", str(out), "--json"])
    assert status == 0
    doc: dict[str, Any] = json.loads(buf.getvalue())
    return doc


class TestReducedRun:
    def test_fusion_loop_section(self, reduced: tuple[dict[str, Any], Path]) -> None:
        """The loop ran on real sensors: radar frames arrived, camera frames were processed and
        extracted, and the rate target is judged as a minimum."""
        doc, _ = reduced
        loop = doc["loop"]
        assert loop["radar_hz"] > 30
        assert loop["camera_hz"] > 5
        assert loop["extractions"] > 0
        assert loop["cpu_use"] > 0
        (target,) = [t for t in doc["targets"] if t["name"].startswith("fusion loop rate")]
        assert target["at_least"] is True
        assert target["ok"] == (loop["camera_hz"] >= 29.5)

    def test_fusion_loop_cases(self, reduced: tuple[dict[str, Any], Path]) -> None:
        """Four cases in one run: triggered (raw MJPEG, every frame extracted at half size),
        far (the same at full size, the column too thin for half), beyond (the target past the
        warning distance: nothing extracted) and the always-decode baseline; the CPU target is
        judged on triggered and on far, the ratio against the baseline."""
        doc, _ = reduced
        loop = doc["loop"]
        cases = loop["cases"]
        assert set(cases) == {"triggered", "far", "beyond", "baseline"}
        assert cases["triggered"]["raw_mjpeg"]
        assert cases["far"]["raw_mjpeg"]
        assert cases["beyond"]["raw_mjpeg"]
        assert not cases["baseline"]["raw_mjpeg"]
        assert cases["triggered"]["extractions"] > 0
        assert cases["baseline"]["extractions"] > 0
        assert set(cases["triggered"]["reductions"]) == {"2"}
        assert set(cases["far"]["reductions"]) == {"1"}
        assert cases["far"]["radar_range_m"] < cases["far"]["warning_distance_m"]
        assert cases["triggered"]["jpeg_kb"] > 0
        beyond = cases["beyond"]
        assert beyond["extractions"] == 0
        assert beyond["radar_range_m"] > beyond["warning_distance_m"]
        assert beyond["reasons"].get("beyond_warning", 0) > 0
        assert loop["cpu_use"] == cases["triggered"]["cpu_use"]
        assert loop["cpu_ratio"] == pytest.approx(
            cases["triggered"]["cpu_use"] / cases["baseline"]["cpu_use"])
        near, far = [t for t in doc["targets"] if t["name"].startswith("fusion loop CPU")]
        for target, case in ((near, cases["triggered"]), (far, cases["far"])):
            assert target["at_least"] is False
            assert target["limit"] == 35.0
            assert target["value"] == pytest.approx(100 * case["cpu_use"])
        assert near["value"] == pytest.approx(100 * loop["cpu_use"])

    def test_document_keys(self, reduced: tuple[dict[str, Any], Path]) -> None:
        """The JSON has the table, photos, speed, targets and notes, and is written to --out."""
        doc, out = reduced
        assert set(doc) >= {"benchmark", "machine", "settings", "paper", "table4", "photos",
                            "speed", "targets", "notes"}
        assert doc["benchmark"] == "fusion"
        assert json.loads((out / "fusion-bench.json").read_text(encoding="utf-8")) == doc
        assert doc["table4"]["standing"] is None

    def test_table4_groups(self, reduced: tuple[dict[str, Any], Path]) -> None:
        """Three distances, each with errors for distance, height and diameter, and the paper's."""
        doc, _ = reduced
        groups = doc["table4"]["hover"]["groups"]
        assert [g["distance_m"] for g in groups] == [3.0, 4.0, 5.0]
        for g in groups:
            assert len(g["scenes"]) == 1
            for q in ("distance", "height", "diameter"):
                assert set(g["summary"][q]) >= {"set_mm", "measured_mm_mean", "error_pct_mean",
                                                "error_pct_max", "error_pct_signed_mean"}
            assert g["summary"]["fused"] == 1
        assert doc["paper"]["5.0"]["diameter"] == {"set_mm": 110, "measured_mm": 80,
                                                   "error_pct": 27.3}

    def test_errors_are_the_scene_numbers(self, reduced: tuple[dict[str, Any], Path]) -> None:
        """Each error is |measured − set| / set of that scene's measurement."""
        doc, _ = reduced
        for g in doc["table4"]["hover"]["groups"]:
            s = g["scenes"][0]
            assert g["summary"]["height"]["error_pct_mean"] == pytest.approx(
                100 * abs(s["height_m"] - 2.1) / 2.1)
            assert g["summary"]["distance"]["error_pct_mean"] == pytest.approx(
                100 * abs(s["distance_m"] - g["distance_m"]) / g["distance_m"])

    def test_speed_and_targets(self, reduced: tuple[dict[str, Any], Path]) -> None:
        """Speed is one-thread median ms with CPU use; twelve targets (four of accuracy at full
        resolution and four through the loop's path, one of time, the loop's rate and its CPU
        use near and far), each judged on its value; none for the distance, which is the
        radar's own noise."""
        doc, _ = reduced
        sp = doc["speed"]
        assert sp["frames"] == 5
        assert sp["opencv_threads"] == 1
        assert sp["image"] == "1920x1080"
        assert sp["median_ms"] > 0
        assert 0 < sp["cpu_use"] <= 1.5
        names = [t["name"] for t in doc["targets"]]
        assert len(names) == 12
        assert len([n for n in names if n.endswith("(hover, loop path)")]) == 4
        assert not [n for n in names if n.startswith("distance")]
        assert doc["radar_noise"]["range_sigma_m"] == fusion.RANGE_SIGMA_M
        for t in doc["targets"]:
            meets = t["value"] >= t["limit"] if t["at_least"] else t["value"] <= t["limit"]
            assert t["ok"] == meets
        assert any("fusion loop" in n.lower() for n in doc["notes"])

    def test_photos_scored(self, reduced: tuple[dict[str, Any], Path]) -> None:
        """The six pole photos are scored in both searches, with at least the hits this pipeline
        is known to make: ``aimed`` finds the four poles ``test_contour`` expects (its two known
        misses: wires joined to 07's top, the ditch at 14's base); ``blind`` — the tallest
        outline in the whole picture — the three whose pole is that outline (11, 13, 16)."""
        doc, _ = reduced
        ph = doc["photos"]
        if "skipped" in ph:
            assert "shared/data" in ph["skipped"]
            pytest.skip(f"pole photos absent: {ph['skipped']}")
        assert len(ph["images"]) == 6
        for mode in ("aimed", "blind"):
            assert ph["summary"][mode]["images"] == 6
        hits = {m: {r["image"] for r in ph["images"] if r[m]["hit"]} for m in ("aimed", "blind")}
        assert hits["aimed"] >= {"leaning_pole_08.jpg", "leaning_pole_11.jpg",
                                 "leaning_pole_13.jpg", "leaning_pole_16.jpg"}
        assert hits["blind"] >= {"leaning_pole_11.jpg", "leaning_pole_13.jpg",
                                 "leaning_pole_16.jpg"}
        assert ph["summary"]["aimed"]["hits"] >= 4
        assert ph["summary"]["blind"]["hits"] >= 3
        # The luma at half size (the loop's near-target search) hits the same poles.
        half = {m: {r["image"] for r in ph["images"] if r[f"{m}_half"]["hit"]}
                for m in ("aimed", "blind")}
        assert half["aimed"] >= {"leaning_pole_08.jpg", "leaning_pole_11.jpg",
                                 "leaning_pole_13.jpg", "leaning_pole_16.jpg"}
        assert half["blind"] >= {"leaning_pole_11.jpg", "leaning_pole_13.jpg",
                                 "leaning_pole_16.jpg"}

    def test_text_report(self, reduced: tuple[dict[str, Any], Path]) -> None:
        """The table prints this run's numbers beside the paper's, and PASS/MISS per target."""
        doc = {**reduced[0], "targets": [fusion.Target("a", 1.0, 2.0, "%").as_dict(),
                                         fusion.Target("b", 3.0, 2.0, "%").as_dict()]}
        text = fusion.format_report(doc)
        height_3m = doc["table4"]["hover"]["groups"][0]["summary"]["height"]["measured_mm_mean"]
        assert f"{height_3m:.1f}" in text
        assert "2916" in text
        assert "27.3" in text
        assert "18.5" in text
        assert "PASS  a" in text
        assert "MISS  b" in text
        assert "INFO  distance error" in text
        assert "the radar's own noise" in text
        assert "PASS  distance" not in text

    def test_bad_arguments(self, tmp_path: Path) -> None:
        """--seeds 0 is a usage error (exit 2), nothing written."""
        assert main(["bench", "fusion", "--seeds", "0", "--out", str(tmp_path)]) == 2
        assert not (tmp_path / "fusion-bench.json").exists()


class TestScenes:
    def test_column_found_with_the_right_box(self) -> None:
        """A rendered scene's column is found by contour extraction within 2 px of its box."""
        sc = fusion.column_scene(VEHICLE, 4.0, math.radians(-5.0), body_height_m=1.0, seed=11)
        ex = extract(sc.image, 4.0, math.radians(-5.0), extrinsics=EXT, camera=VEHICLE.camera,
                     params=ContourParams.for_radar(VEHICLE.radar))
        assert ex.obstacle.source == "fused"
        assert sc.bbox_px is not None
        assert ex.obstacle.bbox_px is not None
        assert max(abs(a - b) for a, b in zip(ex.obstacle.bbox_px, sc.bbox_px,
                                              strict=True)) <= 2

    def test_silhouette_matches_the_projection(self) -> None:
        """The drawn column spans the projection of its near face's edges and its height."""
        body = 1.0
        sc = fusion.column_scene(VEHICLE, 4.0, 0.0, body_height_m=body, seed=12)
        rh = radar_height(VEHICLE.mounting, body)
        r = fusion.COLUMN_DIAMETER_M / 2
        # Foot and top of the near face, straight ahead.
        ends = np.array([[0.0, 4.0, -rh], [0.0, 4.0, fusion.COLUMN_HEIGHT_M - rh]])
        pixels, _ = project(ends, EXT, VEHICLE.camera)
        assert sc.bbox_px is not None
        assert sc.bbox_px[1] == pytest.approx(pixels[1, 1], abs=1.5)
        assert sc.bbox_px[3] == pytest.approx(pixels[0, 1], abs=1.5)
        # Width: the tangent rays of a disc of radius r whose axis is 4 + r + 0.13 m away.
        d = 4.0 + r + 0.13
        expected = 2 * VEHICLE.camera.fx * r / math.sqrt(d * d - r * r)
        assert sc.bbox_px[2] - sc.bbox_px[0] == pytest.approx(expected, abs=1.5)

    def test_seeded(self) -> None:
        """The same seed draws the same frame; another seed another."""
        cam = VEHICLE.camera.model_copy(update={"width": 320, "height": 180, "fx": 225.6,
                                                "fy": 225.8, "cx": 164.4, "cy": 92.5})
        a, b, c = (render(Column(3.0), camera=cam, extrinsics=EXT, radar_height_m=0.86,
                          seed=s).image for s in (1, 1, 2))
        assert np.array_equal(a, b)
        assert not np.array_equal(a, c)

    def test_radar_point_on_the_column(self) -> None:
        """In the scored pose the radar's boresight point at range d is on the silhouette."""
        sc = fusion.column_scene(VEHICLE, 5.0, 0.0, body_height_m=1.0, seed=13)
        (u, v), = project(radar_to_cartesian(5.0, 0.0), EXT, VEHICLE.camera)[0]
        assert sc.mask[round(v), round(u)]


def test_score_box() -> None:
    """IoU, inside fraction and height cover of hand-made boxes; a hit needs both."""
    box = [100.0, 100.0, 140.0, 300.0]
    same = fusion.score_box((100, 100, 140, 300), box)
    assert same["iou"] == pytest.approx(1.0)
    assert same["hit"]
    half = fusion.score_box((100, 100, 140, 200), box)
    assert half["iou"] == pytest.approx(0.5)
    assert half["height_cover"] == pytest.approx(0.5)
    assert half["hit"]
    short = fusion.score_box((100, 100, 140, 180), box)
    assert not short["hit"]
    outside = fusion.score_box((200, 100, 240, 300), box)
    assert outside["inside"] == 0.0
    assert not outside["hit"]


@pytest.fixture(scope="module")
def poses() -> dict[str, dict[str, Any]]:
    """Table 4 on fixed inputs (seeds 0 and 1 of the benchmark's), in both poses."""
    return {"hover": fusion.table4_pose(VEHICLE, body_height_m=fusion.HOVER_BODY_HEIGHT_M,
                                        seeds=2),
            "standing": fusion.table4_pose(VEHICLE, body_height_m=VEHICLE.mounting.h_u_m,
                                           seeds=2)}


class TestAccuracyTargets:
    """The benchmark's accuracy targets hold on fixed inputs (its timing targets are left to the
    benchmark: they measure the machine)."""

    @pytest.mark.parametrize("pose", ["hover", "standing"])
    def test_targets_met(self, poses: dict[str, dict[str, Any]], pose: str) -> None:
        found = fusion.accuracy_targets(pose, poses[pose])
        names = [t.name for t in found]
        assert any(n.startswith("bearing error") for n in names)
        assert any(n.startswith("height error") for n in names)
        assert any(n.startswith("diameter undersized") for n in names)
        missed = [f"{t.name}: {t.value:.2f} {t.unit} (limit {t.limit})" for t in found
                  if not t.ok]
        assert not missed, missed

    @pytest.mark.parametrize("pose", ["hover", "standing"])
    def test_loop_path_targets_met(self, poses: dict[str, dict[str, Any]], pose: str) -> None:
        """Through the loop's path (JPEG, luma at half size at 3 and 4 m, full at 5 m) the same
        targets hold, and its widths stay within a pixel of the full-resolution colour
        path's."""
        table = poses[pose]
        found = fusion.accuracy_targets(f"{pose}, loop path", table["loop"])
        missed = [f"{t.name}: {t.value:.2f} {t.unit} (limit {t.limit})" for t in found
                  if not t.ok]
        assert not missed, missed
        for g, lg in zip(table["groups"], table["loop"]["groups"], strict=True):
            assert lg["summary"]["reductions"] == ([2] if g["distance_m"] < 4.5 else [1])
            px = fusion.COLUMN_DIAMETER_M * VEHICLE.camera.fx / g["distance_m"]
            for a, b in zip(g["scenes"], lg["scenes"], strict=True):
                if a["width_source"] == b["width_source"] == "measured":
                    assert abs(a["diameter_m"] - b["diameter_m"]) / fusion.COLUMN_DIAMETER_M \
                        * px <= 1.0

    def test_bearing_is_what_the_camera_adds(self, poses: dict[str, dict[str, Any]]) -> None:
        """The camera's bearing is several times better than the radar's it started from."""
        for g in poses["hover"]["groups"]:
            sm = g["summary"]
            assert sm["azimuth_error_deg_mean"] < sm["radar_azimuth_error_deg_mean"] / 2

    def test_standing_3m_height_cannot_be_scored(self, poses: dict[str, dict[str, Any]]
                                                 ) -> None:
        """Standing (§3.1) at 3 m the column's top is out of the picture in every scene (the
        rendered truth): its height is a lower bound, so it is scored on being flagged clipped,
        not on its error, and 4 m and 5 m (top in view) carry the height target."""
        groups = {g["distance_m"]: g for g in poses["standing"]["groups"]}
        at3 = groups[3.0]
        assert at3["summary"]["top_in_view"] == 0
        for sc in at3["scenes"]:
            assert sc["clipped"]
            assert sc["height_m"] <= fusion.COLUMN_HEIGHT_M  # a lower bound
            assert sc["height_m"] < 0.9 * fusion.COLUMN_HEIGHT_M  # and visibly short
        assert at3["summary"]["height_in_view_error_pct_mean"] is None
        assert groups[4.0]["summary"]["top_in_view"] == 2
        assert groups[5.0]["summary"]["top_in_view"] == 2
        (height,) = [t for t in fusion.accuracy_targets("standing", poses["standing"])
                     if t.name.startswith("height error")]
        assert "4/5 m" in height.name

    def test_daemon_avoids_whatever_the_height(self) -> None:
        """What the daemon does with an obstacle whose top it cannot see: it never uses the
        height. Avoidance takes a position and a width only, and plans around the disc in the
        horizontal plane at spraying altitude — a lower-bound height cannot make it fly over."""
        from avoidd.flight.spray_run import SprayRun
        assert list(inspect.signature(SprayRun.report_obstacle).parameters) == [
            "self", "north", "east", "width"]
