# Quick start: `make demo`, `make test`. Both create .venv on first use.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
OUT ?= out

.PHONY: demo test lint typecheck unit slow bench campaign clean sitl

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

# The main job on the bundled scenario: plan, check, fly it on the in-process
# simulator in real time with a wind gust on uav2 mid-mission (it replans),
# then the post-flight verdict. Every file lands in $(OUT)/.
DEMO_GUST ?= uav2:5.0:0,-5,0:1.0
demo: $(STAMP)
	@mkdir -p $(OUT)
	$(BIN)/gcs plan scenarios/wind_turbine.yaml -o $(OUT)/wind_turbine.plan.json
	$(BIN)/gcs check scenarios/wind_turbine.yaml $(OUT)/wind_turbine.plan.json
	@rm -f $(OUT)/wind_turbine.flight.*  # the demo's own previous flight (gcs fly never overwrites one)
	$(BIN)/gcs fly scenarios/wind_turbine.yaml $(OUT)/wind_turbine.plan.json --sim --gust $(DEMO_GUST)
	@echo "plan:      $(OUT)/wind_turbine.plan.json"
	@echo "recording: $(OUT)/wind_turbine.flight.rrd   (gcs view $(OUT)/wind_turbine.flight.rrd)"
	@echo "verdict:   $(OUT)/wind_turbine.flight.verdict.md, figure $(OUT)/wind_turbine.flight.png"

lint: $(STAMP)
	$(BIN)/ruff check gcs planning mavlink_bridge fleet_types tests benchmarks

typecheck: $(STAMP)
	$(BIN)/mypy gcs planning mavlink_bridge fleet_types tests/mission_families.py

unit: $(STAMP)
	$(BIN)/pytest -q -m "not slow and not sitl"

test: lint typecheck $(STAMP)
	$(BIN)/pytest -q -m "not sitl"

# Real autopilots: the product's flows against ArduCopter and PX4 SIH SITL
# (tests/test_sitl.py, marker sitl; about 15 min). Binaries from
# ARDUPILOT_SITL_BIN / PX4_SITL_BIN, default ../shared/sitl/; tests without
# their binary are skipped with where to get one.
sitl: $(STAMP)
	$(BIN)/pytest -q -m sitl tests/test_sitl.py

bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py

# Fault campaign (issue 10): seeded flights with random gusts, impulses, blackouts,
# loss and wind, judged from the simulator's ground truth; benchmarks/results/campaign.json.
CAMPAIGN_ARGS ?= --flights 100 --beyond 20
campaign: $(STAMP)
	$(BIN)/python benchmarks/bench_campaign.py $(CAMPAIGN_ARGS)

clean:
	rm -rf $(VENV) $(OUT)
