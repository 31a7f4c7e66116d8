# pilekit: every target does its own set-up on a fresh Debian 12 machine (packages, configure,
# build) before it runs.  make test | make demo | make bench | make bench-quick | make bench-compare

BUILD ?= build
JOBS ?= 2
CMAKE_ARGS ?=
BENCH_OUT ?= out/bench
BASELINE ?= bench/baseline.json
THRESHOLD ?= 25

.PHONY: all deps configure build test demo bench bench-quick bench-compare clean

all: build

deps:
	@bash scripts/install-deps.sh

configure: deps
	cmake -S . -B $(BUILD) -DCMAKE_BUILD_TYPE=Release $(CMAKE_ARGS)

build: configure
	cmake --build $(BUILD) -j$(JOBS)

test: build
	cd $(BUILD) && ctest --output-on-failure -j$(JOBS)

demo: build
	./$(BUILD)/examples/pilekit_demo --out out/demo

bench: build
	@mkdir -p $(BENCH_OUT)
	./$(BUILD)/bench/pilekit_bench --benchmark_min_time=0.5 --benchmark_repetitions=5 \
	  --benchmark_report_aggregates_only=true \
	  --benchmark_out=$(BENCH_OUT)/bench.json --benchmark_out_format=json
	python3 bench/ratio_table.py $(BENCH_OUT)/bench.json

bench-quick: build
	@mkdir -p $(BENCH_OUT)
	./$(BUILD)/bench/pilekit_bench --benchmark_min_time=0.02 \
	  --benchmark_out=$(BENCH_OUT)/bench-quick.json --benchmark_out_format=json
	python3 bench/ratio_table.py $(BENCH_OUT)/bench-quick.json

# Compares the last `make bench` (or BENCH_JSON) against BASELINE; non-zero exit on a slowdown
# beyond THRESHOLD percent.
bench-compare:
	python3 bench/compare.py $(BASELINE) $(or $(BENCH_JSON),$(BENCH_OUT)/bench.json) --threshold $(THRESHOLD)

clean:
	rm -rf $(BUILD) out
