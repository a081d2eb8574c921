"""Tests for avoidd.bench (maps, the planner benchmark and its figure) and `avoidd bench`."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from structlog.testing import capture_logs

from avoidd.bench import planner as planner_bench
from avoidd.bench.maps import random_map, random_maps, read_movingai_map, read_movingai_scenarios
from avoidd.cli.daemon import main
from avoidd.errors import MapFormatError
from avoidd.planning import NoPathError, plan


class TestRandomMaps:
    def test_exact_density_and_free_corners(self) -> None:
        """A map has exactly 30 % obstacles and free start and goal corners."""
        grid = random_map(50, seed=3)
        assert grid.sum() == 750
        assert not grid[0, 0]
        assert not grid[49, 49]

    def test_deterministic_and_solvable(self) -> None:
        """The same seeds give the same maps, and every map yielded has a path."""
        a = [m.grid for m in random_maps(30, 5)]
        b = [m.grid for m in random_maps(30, 5)]
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
        for m in random_maps(30, 5):
            plan(m.grid, m.start, m.goal, method="traditional")

    def test_unsolvable_seeds_are_skipped(self) -> None:
        """Seeds whose map has no corner-to-corner path are not used."""
        seeds = [m.seed for m in random_maps(30, 20)]
        skipped = sorted(set(range(seeds[-1] + 1)) - set(seeds))
        assert skipped, "expected some 30 % maps without a path"
        for seed in skipped:
            with pytest.raises(NoPathError):
                plan(random_map(30, seed), (0, 0), (29, 29), method="traditional")


class TestMovingAiFiles:
    def test_reads_map_and_scenarios(self, tmp_path: Path) -> None:
        """A small map and its .scen are read with x as column and y as row."""
        m = tmp_path / "t.map"
        m.write_text("type octile\nheight 2\nwidth 3\nmap\n..@\nT..\n")
        grid = read_movingai_map(m)
        assert grid.tolist() == [[False, False, True], [True, False, False]]
        s = tmp_path / "t.map.scen"
        s.write_text("version 1\n0\tt.map\t3\t2\t0\t0\t2\t1\t2.41421356\n")
        (problem,) = read_movingai_scenarios(s, grid)
        assert (problem.start, problem.goal, problem.optimum) == ((0, 0), (1, 2), 2.41421356)

    @pytest.mark.parametrize(("text", "line", "reason"), [
        ("type octile\nheight 2\nwidth 3\n..@\n", 1, "no 'map' line"),
        ("type octile\nheight 2\nwidth x\nmap\n...\n...\n", 1, "integer 'height' and 'width'"),
        ("type octile\nheight 2\nwidth 3\nmap\n...\n", 5, "expected 2 rows"),
        ("type octile\nheight 2\nwidth 3\nmap\n...\n..\n", 6, "row has 2 cells"),
        ("type octile\nheight 1\nwidth 3\nmap\n.?.\n", 5, "unknown terrain"),
    ])
    def test_malformed_map(self, tmp_path: Path, text: str, line: int, reason: str) -> None:
        """A malformed map names the file, the line and what is wrong."""
        m = tmp_path / "bad.map"
        m.write_text(text)
        with pytest.raises(MapFormatError, match=reason) as info:
            read_movingai_map(m)
        assert info.value.path == m
        assert info.value.line == line


class TestPlannerBenchmark:
    def test_json_document(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """`avoidd bench planner --json` prints the document it writes, with every method per
        environment, the paper's numbers, targets and three readable figures."""
        code = main(["bench", "planner", "--seeds", "2", "--repeats", "1", "--no-scaling",
                     "--no-movingai", "--out", str(tmp_path), "--json"])
        assert code == 0
        doc = json.loads(capsys.readouterr().out)
        assert doc == json.loads((tmp_path / "planner-bench.json").read_text())
        assert [e["name"] for e in doc["environments"]] == ["Env1", "Env2", "Env3"]
        for env in doc["environments"]:
            assert set(env["methods"]) == {"traditional", "dynamic", "search_point", "improved",
                                           "smooth"}
            assert env["methods"]["traditional"]["gap_max_pct"] == 0.0
            assert env["methods"]["traditional"]["expanded_ratio"] == 1.0
            assert env["paper"]["traditional"]["search_grids"] in (618, 1099, 1728)
        assert doc["movingai"] == {"skipped": "disabled"}
        assert {t["name"] for t in doc["targets"]} >= {"50×50 improved median time"}
        flown = doc["flown"]
        assert [g["name"] for g in flown["generators"]] == ["uniform", "blobs", "fields", "maze"]
        for g in flown["generators"]:
            assert g["maps"] == 2 * len(flown["sizes"])
            assert g["expanded_ratio"] == g["method_expanded_ratio"]  # no second search
            assert set(g["time_ratio_50"]) == {"method", "flown", "flown_over_method"}
        assert {t["name"] for t in doc["targets"]} >= {
            "maze: flown path mean gap over optimum", "maze: expansions / traditional"}
        for fig in doc["figures"]:
            image = cv2.imread(fig)
            assert image is not None
            assert image.shape[0] > 400
            assert image.shape[1] > 400

    def test_table_and_check(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """The table shows the paper's columns; --check turns a missed target into exit 1."""
        with capture_logs() as logs:
            code = main(["--log-level", "info", "bench", "planner", "--seeds", "1", "--repeats",
                         "1", "--no-scaling", "--no-movingai", "--out", str(tmp_path), "--check"])
        text = capsys.readouterr().out
        assert "paper: time s  grids  length  turns" in text
        assert "Flown path: flown_path(method='improved')" in text
        assert "uniform: flown path mean gap over optimum" in text
        assert "Targets" in text
        missed = "MISS" in text
        assert code == (1 if missed else 0)
        written = [e for e in logs if e["event"] == "bench.written"]
        assert written[0]["json"] == str(tmp_path / "planner-bench.json")
        assert [e["env"] for e in logs if e["event"] == "bench.env_done"] == ["Env1", "Env2",
                                                                             "Env3"]

    def test_bad_arguments(self, capsys: pytest.CaptureFixture[str]) -> None:
        """Zero seeds is refused with exit 2."""
        assert main(["bench", "planner", "--seeds", "0"]) == 2
        assert "--seeds" in capsys.readouterr().err

    def test_movingai_gap(self, tmp_path: Path) -> None:
        """The MovingAI section reports each method's gap to the scenario optimum."""
        (tmp_path / "open.map").write_text("type octile\nheight 4\nwidth 4\nmap\n" + "....\n" * 4)
        (tmp_path / "open.map.scen").write_text(
            "version 1\n0\topen.map\t4\t4\t0\t0\t3\t3\t4.24264069\n")
        section = planner_bench.movingai(tmp_path, sample=5, repeats=1)
        (row,) = section["maps"]
        assert row["problems"] == 1
        assert row["methods"]["traditional"]["gap_max_pct"] == pytest.approx(0.0, abs=1e-6)
        absent = planner_bench.movingai(tmp_path / "absent", 5, 1)
        assert absent["skipped"].startswith("no MovingAI")


class TestFlightTargets:
    """avoidd bench flight's targets (pure, on made-up rows)."""

    @staticmethod
    def row(**kw: object) -> dict[str, object]:
        base: dict[str, object] = {
            "speed_mps": 3.0, "min_distance_m": 3.1, "max_offset_m": 0.25, "outcome": "done",
            "obstacles": [{"detected": True}], "latencies_s": [0.02, 0.03],
            "offboard_latencies_s": [0.05, 0.07]}
        base.update(kw)
        return base

    def test_latency_target_is_to_the_first_setpoint_offboard_beside(self) -> None:
        from avoidd.bench.experiments import offboard_latency, targets
        rows = [self.row(), self.row(latencies_s=[0.04])]
        by_name = {t["name"]: t for t in targets(rows)}
        lat = by_name["sense-to-first-avoidance-setpoint latency p99 (wall)"]
        assert lat["value"] == pytest.approx(0.04)
        assert lat["ok"]
        assert by_name["largest trajectory offset at 3 m/s"]["ok"]
        off = offboard_latency(rows)
        assert off["n"] == 4
        assert off["p99_s"] == pytest.approx(0.07)
        slow = {t["name"]: t for t in targets([self.row(latencies_s=[0.02, 0.06])])}
        assert not slow["sense-to-first-avoidance-setpoint latency p99 (wall)"]["ok"]
        wide = {t["name"]: t for t in targets([self.row(max_offset_m=0.31)])}
        assert not wide["largest trajectory offset at 3 m/s"]["ok"]
        assert offboard_latency([self.row(offboard_latencies_s=[])]) == {}
