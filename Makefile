# shapeflow: `make` builds the CLI, the examples and the tests; `make test` runs them all.
CC      ?= gcc
ifeq ($(origin CC),default)
CC      = gcc
endif
OPT     ?= -O2 -march=native
WARN    = -std=c99 -Wall -Wextra -Wpedantic -Werror
CFLAGS  ?= $(OPT) -g
SAN     =
BUILD   ?= build
LIBS    = -lm -lpthread
# build in parallel on every core
MAKEFLAGS += -j$(shell nproc 2>/dev/null || echo 2)

TESTS    = test_base test_tensor test_layers test_optim test_mesh test_geodesic test_feastconv test_conv3d test_flownet test_voxel test_ffd test_scan test_train test_pictures test_datasets test_flowsys test_match test_matchnet
EXAMPLES = 01_autograd_mlp 02_trainer 03_render 04_geodesic_patches 05_feastconv 06_conv3d 07_ffd_bend 09_deform 10_match
# the kernel-heavy tests again on the other code paths: AVX2 (no AVX-512) and scalar (SF_NO_SIMD)
VARIANTS = test_tensor_avx2 test_tensor_scalar test_feastconv_avx2 test_feastconv_scalar test_conv3d_avx2 test_conv3d_scalar

BINS = $(BUILD)/shapeflow $(TESTS:%=$(BUILD)/tests/%) $(VARIANTS:%=$(BUILD)/tests/%) $(EXAMPLES:%=$(BUILD)/examples/%)

.PHONY: all test demo bench sanitize valgrind clean fixtures fuzz mpi-test mpi wasm browser-test
all: $(BINS)

# The implementation is compiled once, into an object that the CLI, the examples and most tests
# link: each of them is compiled with -DSHAPEFLOW_IMPLEMENTATION_DONE, so its own
# "#define SHAPEFLOW_IMPLEMENTATION" includes only the declarations (their one-line compile
# commands, the whole header in one file, still work: tests/run.sh checks one). The object has
# the thread pool and POSIX's monotonic clock, as the CLI always had.
IMPL   = $(BUILD)/obj/shapeflow.o
LINKED = -DSHAPEFLOW_IMPLEMENTATION_DONE
$(IMPL): shapeflow.h
	@mkdir -p $(dir $@)
	$(CC) $(WARN) $(CFLAGS) $(SAN) -D_POSIX_C_SOURCE=200809L -DSF_THREADS -DSHAPEFLOW_IMPLEMENTATION -x c -c shapeflow.h -o $@

CLI_SRC = tools/shapeflow.c tools/cli_pictures.c tools/cli_progress.c tools/cli_flow_data.c tools/cli_flow_train.c \
          tools/cli_flow_eval.c tools/cli_deform.c tools/cli_mpi.c tools/cli_match.c tools/cli_match_train.c
CLI_OBJ = $(CLI_SRC:tools/%.c=$(BUILD)/obj/cli/%.o)
$(BUILD)/obj/cli/%.o: tools/%.c tools/cli.h shapeflow.h
	@mkdir -p $(dir $@)
	$(CC) $(WARN) $(CFLAGS) $(LINKED) $(SAN) -c -o $@ $<
$(BUILD)/shapeflow: $(CLI_OBJ) $(IMPL)
	$(CC) $(CFLAGS) $(SAN) -o $@ $(CLI_OBJ) $(IMPL) $(LIBS)

# Tests that reach into the implementation's static sf__ helpers compile it themselves, in one
# translation unit; those of the core sections leave out the sections they do not use
# (datasets, flow networks, pictures, matching), which compiles in about 60% of the time.
# Every configuration still compiles in tests/run.sh's checks.
STATIC_TESTS = test_base test_tensor test_scan test_pictures test_datasets test_match
LEAN = -DSF_NO_DATASETS -DSF_NO_FLOW -DSF_NO_PICTURES -DSF_NO_MATCHING
CONFIG =
$(BUILD)/tests/test_base $(BUILD)/tests/test_tensor $(BUILD)/tests/test_scan $(VARIANTS:%=$(BUILD)/tests/%): CONFIG = $(LEAN)

$(STATIC_TESTS:%=$(BUILD)/tests/%): $(BUILD)/tests/%: tests/%.c shapeflow.h tests/sf_test.h tests/mesh_shapes.h
	@mkdir -p $(dir $@)
	$(CC) $(WARN) $(CFLAGS) $(CONFIG) $(SAN) -o $@ $< $(LIBS)

$(filter-out $(STATIC_TESTS:%=$(BUILD)/tests/%),$(TESTS:%=$(BUILD)/tests/%)): $(BUILD)/tests/%: tests/%.c shapeflow.h tests/sf_test.h tests/mesh_shapes.h $(IMPL)
	@mkdir -p $(dir $@)
	$(CC) $(WARN) $(CFLAGS) $(LINKED) $(SAN) -o $@ $< $(IMPL) $(LIBS)

$(BUILD)/tests/%_avx2: tests/%.c shapeflow.h tests/sf_test.h tests/mesh_shapes.h
	@mkdir -p $(dir $@)
	$(CC) $(WARN) $(CFLAGS) $(CONFIG) -mno-avx512f $(SAN) -o $@ $< $(LIBS)

$(BUILD)/tests/%_scalar: tests/%.c shapeflow.h tests/sf_test.h tests/mesh_shapes.h
	@mkdir -p $(dir $@)
	$(CC) $(WARN) $(CFLAGS) $(CONFIG) -DSF_NO_SIMD $(SAN) -o $@ $< $(LIBS)

$(BUILD)/examples/%: examples/%.c shapeflow.h examples/example_shapes.h $(IMPL)
	@mkdir -p $(dir $@)
	$(CC) $(WARN) $(CFLAGS) $(LINKED) $(SAN) -o $@ $< $(IMPL) $(LIBS)

# The browser demo (examples/web/): the header as WebAssembly, through clang's wasm32-wasi target
# and Debian's wasi-libc (apt-get install clang lld wasi-libc libclang-rt-14-dev-wasm32). The page
# loads build/web/shapeflow.wasm, whatever BUILD is.
WASM_OK := $(shell [ -f /usr/lib/wasm32-wasi/libc.a ] && command -v wasm-ld >/dev/null 2>&1 && command -v clang >/dev/null 2>&1 && echo yes)
wasm: build/web/shapeflow.wasm
build/web/shapeflow.wasm: examples/web/shapeflow_web.c shapeflow.h
	@mkdir -p $(dir $@)
	clang --target=wasm32-wasi --sysroot=/usr -O3 -msimd128 -mexec-model=reactor -D_WASI_EMULATED_SIGNAL -Wall -Wextra -Werror \
	  -o $@ examples/web/shapeflow_web.c -lm -lwasi-emulated-signal
# The page in headless Chromium: a slider moves the shape, the match tab beats rigid, screenshots.
browser-test: wasm
	@node --experimental-websocket tests/test_browser.js

# Runs every test and example and the compiler checks (and, with the WebAssembly toolchain,
# Chromium and node, the browser test); ends with "N passed, N failed".
test: all $(if $(WASM_OK),build/web/shapeflow.wasm)
	@BROWSER_TEST=$(if $(and $(WASM_OK),$(if $(SAN),,yes)),yes) sh tests/run.sh $(BUILD) "$(TESTS) $(VARIANTS)" "$(EXAMPLES)"

# The whole suite again under AddressSanitizer + UndefinedBehaviorSanitizer.
sanitize:
	@$(MAKE) --no-print-directory BUILD=build/sanitize OPT="-O1 -march=native -fno-omit-frame-pointer" \
	  SAN="-fsanitize=address,undefined -fno-sanitize-recover=all" test

# The tests under valgrind memcheck: zero errors, no definite leaks (the examples, long
# training loops, and test_flownet, whole 40M-parameter networks, run under the sanitizers
# instead). valgrind 3.19 does not decode AVX-512, so
# this build takes the AVX2 path.
valgrind:
	@command -v valgrind >/dev/null || { echo "valgrind is not installed (apt-get install valgrind)"; exit 1; }
	@$(MAKE) --no-print-directory BUILD=build/valgrind OPT="-O1 -march=native -mno-avx512f" all
	@RUNNER="valgrind -q --error-exitcode=99 --leak-check=full --errors-for-leak-kinds=definite --show-leak-kinds=definite" \
	  sh tests/run.sh build/valgrind "$(filter-out test_flownet,$(TESTS))" ""

# Both systems end to end on embedded defaults (about 10 minutes on 2 cores; resumable; fails when
# something did not learn): builds only the CLI and the examples it runs.
demo: $(BUILD)/shapeflow $(EXAMPLES:%=$(BUILD)/examples/%)
	@sh tools/demo.sh $(BUILD) "$(EXAMPLES)"

# Benchmarks with their peers side by side (peers are built only when their library exists).
bench: $(BUILD)/shapeflow
	@sh tools/bench.sh $(BUILD)

# libFuzzer over every parser (clang with its fuzzer runtime: libclang-rt-14-dev on Debian),
# FUZZ_SECONDS each; any crash, leak, timeout or sanitizer report fails.
FUZZ_SECONDS ?= 30
FUZZERS = obj off ply xyz auto safetensors binvox flow_shard flow_model correspondence match_model
fuzz:
	@mkdir -p build/fuzz
	@n=0; for f in $(FUZZERS); do \
	  case $$f in obj) src=mesh; def=-DFUZZ_FORMAT=SF_MESH_OBJ;; off) src=mesh; def=-DFUZZ_FORMAT=SF_MESH_OFF;; \
	    ply) src=mesh; def=-DFUZZ_FORMAT=SF_MESH_PLY;; xyz) src=mesh; def=-DFUZZ_FORMAT=SF_MESH_XYZ;; \
	    auto) src=mesh; def=-DFUZZ_FORMAT=SF_MESH_AUTO;; *) src=$$f; def=;; esac; \
	  clang -O1 -g -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all $$def -o build/fuzz/$$f tests/fuzz/fuzz_$$src.c -lm || exit 1; \
	  mkdir -p build/fuzz/corpus_$$f; rm -f build/fuzz/$$f-crash-* build/fuzz/$$f-leak-* build/fuzz/$$f-timeout-*; \
	  echo "== fuzz $$f for $(FUZZ_SECONDS) s"; \
	  build/fuzz/$$f -max_total_time=$(FUZZ_SECONDS) -timeout=10 -max_len=65536 -dict=tests/fuzz/$$f.dict \
	    -artifact_prefix=build/fuzz/$$f- build/fuzz/corpus_$$f tests/fuzz/seeds_$$f > build/fuzz/$$f.log 2>&1; \
	  st=$$?; grep -E "^Done|ERROR|SUMMARY" build/fuzz/$$f.log; \
	  if [ $$st -ne 0 ] || ls build/fuzz/$$f-crash-* build/fuzz/$$f-leak-* build/fuzz/$$f-timeout-* >/dev/null 2>&1; then \
	    echo "FAIL fuzz $$f: see build/fuzz/$$f.log and build/fuzz/$$f-*"; echo "$$n passed, 1 failed"; exit 1; fi; \
	  n=$$((n + 1)); echo "PASS fuzz $$f"; \
	done; echo "$$n passed, 0 failed"

# Data-parallel training over MPI (examples/08_data_parallel_mpi.c): installs OpenMPI when mpicc is
# missing (Debian, as root), then checks on 2 and 3 ranks, loopback only, that every rank ends with
# the bits of one process taking the same global batch as micro-batches.
MPIRUN = OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1 mpirun --oversubscribe \
	--mca btl self,vader --mca oob_tcp_if_include lo
mpi-test:
	@command -v mpicc >/dev/null 2>&1 || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq openmpi-bin libopenmpi-dev; }
	@mkdir -p $(BUILD)/examples
	mpicc $(WARN) $(CFLAGS) -o $(BUILD)/examples/08_data_parallel_mpi examples/08_data_parallel_mpi.c $(LIBS)
	$(MPIRUN) -np 2 $(BUILD)/examples/08_data_parallel_mpi
	$(MPIRUN) -np 3 $(BUILD)/examples/08_data_parallel_mpi
	@$(MAKE) --no-print-directory $(BUILD)/shapeflow-mpi
	@rm -rf $(BUILD)/mpi-flow && $(BUILD)/shapeflow-mpi flow data --category chair --res 16 --shapes 4 --types mesh --augment 0 -o $(BUILD)/mpi-flow > /dev/null 2>&1
	$(MPIRUN) -np 2 $(BUILD)/shapeflow-mpi flow train --arch F1-16 --data $(BUILD)/mpi-flow --category chair --steps 3 --val-every 3 \
	  --val-samples 8 --he-init --zero-output -o $(BUILD)/mpi-flow/model.safetensors 2> $(BUILD)/mpi-flow/train.err
	@grep -q 'over 2 MPI ranks' $(BUILD)/mpi-flow/train.err && $(BUILD)/shapeflow-mpi flow info $(BUILD)/mpi-flow/model.safetensors | grep -q '^steps  *3$$' \
	  && echo "PASS mpi flow train: 2 ranks, 3 steps" || { echo "FAIL mpi flow train"; cat $(BUILD)/mpi-flow/train.err; exit 1; }

# The CLI with data-parallel flow training over MPI: mpirun -np N build/shapeflow-mpi flow train ...
mpi: $(BUILD)/shapeflow-mpi
$(BUILD)/shapeflow-mpi: $(CLI_SRC) tools/cli.h shapeflow.h examples/sf_mpi.h
	@mkdir -p $(dir $@)
	mpicc $(WARN) $(CFLAGS) -DSF_CLI_MPI -o $@ $(CLI_SRC) $(LIBS)

# Regenerates the fixtures (needs /usr/bin/python3 with torch; the tests never do).
fixtures:
	/usr/bin/python3 tools/gen_torch_fixtures.py
	/usr/bin/python3 tools/gen_feastconv_fixtures.py
	/usr/bin/python3 tools/gen_conv3d_fixtures.py
	/usr/bin/python3 tools/gen_flownet_fixture.py
	python3 tools/gen_safetensors_fixture.py
	sh tools/gen_matchnet_fixture.sh

clean:
	rm -rf build
