# pilekit: every target does its own set-up on a fresh Debian 12 machine (packages, configure,
# build) before it runs.  make test | make demo | make bench | make bench-quick | make bench-compare

BUILD ?= build
JOBS ?= 2
CMAKE_ARGS ?=
BENCH_OUT ?= out/bench
BASELINE ?= bench/baseline.json
THRESHOLD ?= 25

.PHONY: all deps configure build test test-main test-asan test-tsan fuzz fuzz-smoke demo bench bench-quick bench-compare clean

all: build

deps:
	@bash scripts/install-deps.sh

configure: deps
	cmake -S . -B $(BUILD) -DCMAKE_BUILD_TYPE=Release $(CMAKE_ARGS)

build: configure
	cmake --build $(BUILD) -j$(JOBS)

# The suite runs three times: under AddressSanitizer + UndefinedBehaviorSanitizer (+ LeakSanitizer)
# and the threaded kernels under ThreadSanitizer, both built with clang and without CUDA, then
# the normal build (CUDA compiled and linked when nvcc exists) through ctest, whose summary line
# closes the output.
test: test-asan fuzz-smoke test-tsan test-main

test-main: build
	cd $(BUILD) && ctest --output-on-failure -j$(JOBS)

SAN_CMAKE = -DCMAKE_BUILD_TYPE=RelWithDebInfo -DCMAKE_CXX_FLAGS_RELWITHDEBINFO='-O1 -g1' \
	-DPILEKIT_SIMD_FEW_TARGETS=ON -DPILEKIT_WITH_CUDA=OFF -DPILEKIT_BUILD_BENCH=OFF \
	-DPILEKIT_BUILD_EXAMPLES=OFF -DCMAKE_C_COMPILER=clang -DCMAKE_CXX_COMPILER=clang++

test-asan: deps
	cmake -S . -B build-asan $(SAN_CMAKE) -DPILEKIT_SANITIZE=address,undefined -DPILEKIT_BUILD_FUZZ=ON
	cmake --build build-asan -j$(JOBS) --target pilekit_tests $(addprefix fuzz_,$(FUZZ_TARGETS))
	ASAN_OPTIONS=detect_leaks=1:abort_on_error=1 UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1 \
	  ./build-asan/tests/pilekit_tests --gtest_brief=1

# libFuzzer targets (ASan + UBSan build) over the corpus kept in tests/fuzz/corpus: `make fuzz`
# runs each for FUZZ_SECONDS and grows the corpus; the smoke in `make test` runs each briefly.
FUZZ_SECONDS ?= 60
FUZZ_TARGETS = urdf_chain heightmap_args volume_load occupancy_load safetensors mesh_load kinematics_args fusion_args \
  collision_args network_args
# LeakSanitizer skips assimp's own leaks (tests/fuzz/lsan.supp).
FUZZ_ENV = LSAN_OPTIONS=suppressions=$(CURDIR)/tests/fuzz/lsan.supp
fuzz: test-asan
	@for t in $(FUZZ_TARGETS); do \
	  $(FUZZ_ENV) ./build-asan/tests/fuzz/fuzz_$$t -max_total_time=$(FUZZ_SECONDS) -max_len=8192 tests/fuzz/corpus/$$t || exit 1; \
	done

fuzz-smoke: test-asan
	@for t in $(FUZZ_TARGETS); do \
	  mkdir -p build-asan/fuzz-new/$$t; \
	  $(FUZZ_ENV) ./build-asan/tests/fuzz/fuzz_$$t -max_total_time=10 -max_len=8192 build-asan/fuzz-new/$$t \
	    tests/fuzz/corpus/$$t > build-asan/fuzz_$$t.log 2>&1 || { tail -40 build-asan/fuzz_$$t.log; exit 1; }; \
	  echo "fuzz_$$t: $$(grep -E '^Done ' build-asan/fuzz_$$t.log | tail -1)"; \
	done

TSAN_TESTS = ParallelFor*:Heightmap*:HeightmapThreads*:Kinematics*:Collision*:Reliability*:Occupancy.ThreadCount*:Occupancy.EarlyExit*:Occupancy.RayCarving*:InstanceMap.Grids*:-*10k*:*Strict*:*ReportedErrors*:*ClosestToReference*:*LmaSuccess*
test-tsan: deps
	cmake -S . -B build-tsan $(SAN_CMAKE) -DPILEKIT_SANITIZE=thread
	cmake --build build-tsan -j$(JOBS) --target pilekit_tests
	TSAN_OPTIONS="halt_on_error=1 suppressions=$(CURDIR)/tests/tsan.supp" \
	  ./build-tsan/tests/pilekit_tests --gtest_brief=1 --gtest_filter='$(TSAN_TESTS)'

# The reference pick pipeline on its built-in default (3 procedural piles, seed 7), then the
# heightmap walkthrough (synthetic pile + 7-Scenes when the data is there).
demo: build
	./$(BUILD)/examples/pilekit_pick_demo --out out/demo
	./$(BUILD)/examples/pilekit_demo --out out/demo/heightmaps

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
	rm -rf $(BUILD) build-asan build-tsan out
