# Two entry points for a fresh machine: `make demo` and `make test`.
# Each creates .venv and installs the project into it when missing or when pyproject.toml changed.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench mutate clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,sim]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m sitl.demo --out build/demo

lint: $(STAMP)
	$(BIN)/ruff check avoidd tests sitl
	$(BIN)/mypy

# Two pytest-xdist workers: the world-sensor flights one at a time, the simulated-vehicle flights
# one at a time beside them, the pure tests niced in between (tests/conftest.py, PURE_MODULES).
test: lint
	$(BIN)/python -m pytest -n 2 --dist loadgroup

bench: $(STAMP)
	$(BIN)/avoidd bench planner --out build/bench

# Mutation testing of the safety-relevant code (README, "Mutation testing"): slow (~23 min on
# two cores), not part of `make test`. Which files and tests: [tool.mutmut] in pyproject.toml;
# which functions: here (projection: the functions the fusion uses, not the bring-up helpers).
MUTATE_SCOPE := 'avoidd.planning.astar.*' 'avoidd.planning.detour.*' \
	'avoidd.planning.trajectory.*' \
	'avoidd.planning.raster.x_inflation_m__*' 'avoidd.planning.raster.x_rasterise__*' \
	'avoidd.planning.raster.x__mark_capsule__*' 'avoidd.planning.raster.x__window__*' \
	'avoidd.planning.raster.x__axis_centres__*' \
	'avoidd.perception.contour.x__measure__*' 'avoidd.perception.contour.x_extract__*' \
	'avoidd.perception.contour.x__fallback_width__*' 'avoidd.perception.contour.x__radar_only__*' \
	'avoidd.perception.contour.x*ContourParams*lateral_error_m__*' \
	'avoidd.perception.projection.x*Extrinsics*' 'avoidd.perception.projection.x__rot_*' \
	'avoidd.perception.projection.x_mount_rotation__*' 'avoidd.perception.projection.x__points__*' \
	'avoidd.perception.projection.x_radar_to_cartesian__*' \
	'avoidd.perception.projection.x_project__*' 'avoidd.perception.projection.x_project_camera__*' \
	'avoidd.perception.projection.x_has_distortion__*' \
	'avoidd.perception.projection.x_normalised__*' 'avoidd.perception.projection.x_pixel_to_ray__*' \
	'avoidd.perception.projection.x_back_project__*' 'avoidd.perception.projection.x_scale_camera__*' \
	'avoidd.flight.vehicle.x*OffboardSession*_watch__*' \
	'avoidd.flight.vehicle.x*OffboardSession*set__*' \
	'avoidd.flight.vehicle.x*OffboardSession*__aenter____*' \
	'avoidd.flight.spray_run.x*SprayRun*warning_distance__*'

mutate: $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[dev,sim,mutate]'
	rm -rf mutants
	$(BIN)/mutmut run --max-children $$(nproc) $(MUTATE_SCOPE); status=$$?; \
	$(BIN)/python tests/mutation/report.py && exit $$status

clean:
	rm -rf $(VENV) build mutants .pytest_cache .mypy_cache .ruff_cache
