# The two commands of the README: `make sim` (the main job) and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# one-time builds live outside the clone, so a fresh clone (CI) reuses them
CACHE ?= $(or $(XDG_CACHE_HOME),$(HOME)/.cache)/bayesian-rendezvous
CARGO ?= $(shell command -v cargo 2>/dev/null || echo $(HOME)/.cargo/bin/cargo)
MCAP_CHECK_DIR := $(CACHE)/mcap-check
MCAP_CHECK := $(MCAP_CHECK_DIR)/release/swarm-mcap-check

.PHONY: sim test test-fast experiment bench clean mcap-check chromium docs

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# the compiled kernel's cargo build directory is kept outside the clone too (a fresh clone rebuilds only this crate)
KERNEL_SRC := agents/core/kernel_rs/Cargo.toml agents/core/kernel_rs/Cargo.lock $(wildcard agents/core/kernel_rs/src/*.rs)
$(STAMP): pyproject.toml $(KERNEL_SRC) | $(BIN)/python
	CARGO_TARGET_DIR=$(CACHE)/kernel-target PATH="$(dir $(CARGO)):$$PATH" $(BIN)/pip install -q -e '.[test]'
	@$(BIN)/python -c "from agents.core import kernel; print('particle filter:', kernel.describe())"
	touch $(STAMP)

sim: $(STAMP)
	$(BIN)/swarm sim --out out/sim

# Foxglove's Rust MCAP reader, the recording tests' independent cross-check (cargo only rebuilds what changed)
mcap-check:
	$(CARGO) build --release --locked --quiet --manifest-path tests/mcap_rs/Cargo.toml --target-dir $(MCAP_CHECK_DIR)

# swarm view's browser test drives Debian's chromium (Playwright with executable_path, no browser download):
# installed with apt when missing and this is root; else the test skips with the reason (fails under CI=true)
chromium:
	@command -v chromium >/dev/null || (test $$(id -u) = 0 && apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium) || true

# the edit loop: every test but those marked slow, docker, browser or realtime (pyproject.toml says what each
# means); `make test` below, what CI runs, still runs them all
FAST := not slow and not docker and not browser and not realtime
TEST_ENV = SWARM_MCAP_CHECK=$(MCAP_CHECK) SWARM_ZENOHD=$(ZENOHD) SWARM_ROS2_ROBOT=$(ROS2_ROBOT) SWARM_ROS2DDS=$(ROS2DDS)

# the test suite's one-time builds: the Rust MCAP reader, zenohd and the ROS 2 side's (cached outside the clone); the
# container images are built by the tests that use them (make image, make zenohd-image: cached layers).
# Two passes: the fast tests on two workers (pytest-xdist; they mostly wait on the processes they start:
# 160 s instead of 300 on 2 cores), then the rest one at a time (their substance is wall-clock time, a
# container engine or a long run: a second worker beside them would be a load they were not written for)
test: $(STAMP) mcap-check zenohd chromium ros2-robot ros2dds
	$(TEST_ENV) $(BIN)/python -m pytest -q -n 2 -m "$(FAST)" --durations=10
	$(TEST_ENV) $(BIN)/python -m pytest -q -m "not ($(FAST))" --durations=25

test-fast: $(STAMP) mcap-check zenohd ros2-robot ros2dds
	$(TEST_ENV) $(BIN)/python -m pytest -q -n 2 -m "$(FAST)"

# the docs site into site/ (not tracked): the generated pages are rewritten first (docs/gen.py), then built
# --strict (a broken link or a page outside the nav is an error); open site/index.html
docs: $(STAMP)
	$(BIN)/python docs/gen.py
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

experiment: $(STAMP)
	$(BIN)/swarm experiment fig6b --out out/fig6b --trajectories
	$(BIN)/swarm experiment fig6c --out out/fig6c --trajectories

# the figures of agent_step, real, bus and agent_host into bench/results.json and bench/results.md (swarm bench),
# then the benches that print their report only
bench: $(STAMP)
	$(BIN)/swarm bench
	$(BIN)/python bench/reproduction.py
	$(BIN)/python bench/sweep.py
	$(BIN)/python bench/simulator.py
	$(BIN)/python bench/agent_host.py --realtime
	$(BIN)/python bench/recorder.py
	$(BIN)/python bench/real.py

clean:
	rm -rf $(VENV) out

# The container image (deploy/Dockerfile): on this machine there is no registry to pull from, so
# the base is a local debootstrap image, built once and kept in the engine; the wheels come from
# the host (dependencies cached under $(CACHE)/wheelhouse), so the build itself needs no index.
# On the internet: make image BASE_IMAGE=python:3.11-slim (and no base-image step is needed).
VERSION := $(shell sed -n 's/^version *= *"\(.*\)"/\1/p' pyproject.toml)
IMAGE ?= bayesian-rendezvous/swarm
BASE_IMAGE ?= bayesian-rendezvous/base:bookworm-py311
IMAGE_CONTEXT := $(CACHE)/image-context
ZENOHD_VERSION := 1.10.2
ZENOHD_ROOT := $(CACHE)/zenohd-$(ZENOHD_VERSION)
ZENOHD := $(ZENOHD_ROOT)/bin/zenohd

.PHONY: base-image wheelhouse image zenohd zenohd-image

base-image:
	@case "$(BASE_IMAGE)" in bayesian-rendezvous/base:*) deploy/base-image.sh "$(BASE_IMAGE)";; esac

# EXTRA_PACKAGES: plugin package folders to put in the image (make image EXTRA_PACKAGES=examples/swarm-example-plugins)
EXTRA_PACKAGES ?=
wheelhouse: | $(BIN)/python
	PATH="$(dir $(CARGO)):$$PATH" PYTHON=$(BIN)/python EXTRA_PACKAGES="$(EXTRA_PACKAGES)" deploy/wheelhouse.sh $(IMAGE_CONTEXT)

# The build stages are tagged too ($(IMAGE)-build:runtime and :project; deps is their parent), so
# that pruning the images a rebuild replaced (untagged now, ours by their labels) keeps the layer
# cache: rebuilds do not fill the disk.
# the plugins' distribution names, read from their pyproject.toml (the build argument the Dockerfile installs them by)
EXTRA_DISTS = $(foreach p,$(EXTRA_PACKAGES),$(shell sed -n 's/^name *= *"\(.*\)"/\1/p' $(p)/pyproject.toml))
IMAGE_BUILD = docker build --force-rm -f deploy/Dockerfile --build-arg BASE=$(BASE_IMAGE) --build-arg EXTRA_PACKAGES="$(EXTRA_DISTS)"
image: base-image wheelhouse
	@start=$$(date +%s); \
	$(IMAGE_BUILD) --target runtime -t $(IMAGE)-build:runtime $(IMAGE_CONTEXT) && \
	$(IMAGE_BUILD) --target project -t $(IMAGE)-build:project $(IMAGE_CONTEXT) && \
	$(IMAGE_BUILD) --build-arg VERSION=$(VERSION) -t $(IMAGE):$(VERSION) -t $(IMAGE):latest $(IMAGE_CONTEXT) && \
	docker image prune --force --filter label=org.opencontainers.image.title=bayesian-rendezvous-swarm >/dev/null && \
	docker image prune --force --filter label=bayesian-rendezvous.stage=build >/dev/null && \
	echo "image: $(IMAGE):$(VERSION) and :latest on $(BASE_IMAGE), $$(docker image inspect -f '{{.Size}}' $(IMAGE):latest | awk '{printf "%.0f MB", $$1/1e6}'), built in $$(( $$(date +%s) - start )) s"

# the standalone Zenoh router, a one-time build kept outside the clone
zenohd: $(ZENOHD)

# built in the ROS 2 side's target directory (below): the dependencies it shares with them compile once
$(ZENOHD):
	CARGO_TARGET_DIR=$(ZENOH_TARGET) $(CARGO) install zenohd --version $(ZENOHD_VERSION) --locked --root $(ZENOHD_ROOT)

# zenohd in a container (swarm compose --router zenohd): the binary above on the same base
ZENOHD_IMAGE ?= bayesian-rendezvous/zenohd:$(ZENOHD_VERSION)
zenohd-image: zenohd base-image
	@mkdir -p $(CACHE)/zenohd-context && cp $(ZENOHD) $(CACHE)/zenohd-context/zenohd && \
	docker build --force-rm -q -f deploy/zenohd.Dockerfile --build-arg BASE=$(BASE_IMAGE) --build-arg VERSION=$(ZENOHD_VERSION) \
		-t $(ZENOHD_IMAGE) $(CACHE)/zenohd-context >/dev/null && \
	docker image prune --force --filter label=org.opencontainers.image.title=bayesian-rendezvous-zenohd >/dev/null && \
	echo "zenohd-image: $(ZENOHD_IMAGE), $$(docker image inspect -f '{{.Size}}' $(ZENOHD_IMAGE) | awk '{printf "%.0f MB", $$1/1e6}')"

# The ROS 2 tests' one-time Rust builds, kept outside the clone in one cargo target directory (zenoh and its
# dependencies compile once for both where their features agree): the test robot on hiroz (tests/ros2_rs), an
# rmw_zenoh implementation we did not write, and zenoh-plugin-ros2dds (zenohd's own version, built from its
# published package with its own Cargo.lock) for robots on DDS; cyclors, inside it, builds Cyclone DDS with cmake
# and bindgen (libclang), installed with apt when missing and this is root.
ZENOH_TARGET := $(CACHE)/zenoh-target
ROS2_ROBOT := $(ZENOH_TARGET)/release/swarm-ros2-robot
ROS2DDS := $(ZENOH_TARGET)/release/libzenoh_plugin_ros2dds.so
.PHONY: ros2-robot ros2dds

ros2-robot:
	$(CARGO) build --release --locked --quiet --manifest-path tests/ros2_rs/Cargo.toml --target-dir $(ZENOH_TARGET)

ros2dds: $(ROS2DDS)

# Without cmake or libclang (not root, no apt) the plugin is not built and its tests skip saying why, as the
# browser test does without chromium; under CI=true they fail instead.
$(ROS2DDS):
	@command -v cmake >/dev/null && dpkg -s libclang-dev >/dev/null 2>&1 || (test $$(id -u) = 0 && apt-get update -q && \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -q cmake libclang-dev) || true
	@if ! command -v cmake >/dev/null || ! dpkg -s libclang-dev >/dev/null 2>&1; then \
		echo "make ros2dds: needs cmake and libclang-dev (apt-get install cmake libclang-dev): zenoh-plugin-ros2dds not built, its tests skip"; exit 0; fi; \
	$(CARGO) fetch --locked --manifest-path tests/ros2dds_rs/Cargo.toml && \
	$(CARGO) build --release --locked --quiet --target-dir $(ZENOH_TARGET) --manifest-path \
		"$$($(CARGO) metadata --locked --format-version 1 --manifest-path tests/ros2dds_rs/Cargo.toml | \
		$(PYTHON) -c 'import json,sys; print(next(p["manifest_path"] for p in json.load(sys.stdin)["packages"] if p["name"] == "zenoh-plugin-ros2dds"))')"
