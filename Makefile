# nanonav: the two commands of the README, and what they need.
#   make demo   run the main job on the embedded default (the simulator)
#   make test   run every test
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test venv ext lint clean

$(STAMP): pyproject.toml setup.py bindings/build_firmware.py $(wildcard firmware_app/*.[ch])
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev,train]'
	touch $@

venv: $(STAMP)

# Recompile the drone's C into ocu/_firmware after an edit (pip is slower).
ext: $(STAMP)
	$(PY) bindings/build_firmware.py

demo: $(STAMP)
	$(VENV)/bin/nanonav demo

test: ext
	$(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check ocu tests bindings benchmarks
	$(VENV)/bin/ruff format --check ocu tests bindings benchmarks

clean:
	rm -rf build $(VENV) ocu/_firmware*.so *.egg-info
	$(MAKE) -C firmware_app clean

# Firmware in the loop (ocu/sim/fil/build.py): the firmware snapshots come from
# $NANONAV_THIRDPARTY or ../shared/thirdparty.
#   make fil             the native (SITL) firmware with the app linked in; prints cf2's path
#   make firmware-stock  the app against the stock firmware: firmware_app/build/cf2.bin,
#                        with the app's flash and RAM (fails on any warning)
.PHONY: fil firmware-stock

fil: | $(STAMP)
	$(PY) -m ocu.sim.fil.build $(if $(NANONAV_SETPOINT_PRIORITY),--priority $(NANONAV_SETPOINT_PRIORITY))

firmware-stock: | $(STAMP)
	$(PY) -m ocu.sim.fil.build --stock-only --in-place
