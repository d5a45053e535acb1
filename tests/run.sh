#!/bin/sh
# Runs the test programs and examples built in $1, plus the compiler checks, and prints one
# closing line "N passed, N failed". Usage: tests/run.sh BUILD "TESTS" "EXAMPLES" [demo]
build=$1; tests=$2; examples=$3; mode=${4:-test}
# RUNNER (e.g. "valgrind ...") is put before every test and example command
runner=${RUNNER:-}
passed=0; failed=0
pass() { passed=$((passed + 1)); }
fail() { failed=$((failed + 1)); echo "FAIL $1"; }
log=$(mktemp)

checks=$(mktemp -d); trap 'rm -rf "$log" "$checks"' EXIT
if [ "$mode" = test ] && [ -z "$runner" ]; then
  # The header must build cleanly as C99 (gcc, clang) and as C++, in every configuration. The
  # twelve syntax checks run in the background, beside the tests (they use one core); their
  # results are counted at the end.
  tu="$checks/tu.c"
  printf '#define SHAPEFLOW_IMPLEMENTATION\n#include "shapeflow.h"\nint main(void) { return 0; }\n' > "$tu"
  (
    k=0
    for cc in "gcc -std=c99" "clang -std=c99" "g++ -x c++ -std=c++11"; do
      set -- $cc
      for cfg in "-DSF_THREADS" "-DSHAPEFLOW_STATIC -DSF_NO_PICTURES -DSF_NO_DATASETS" "-DSF_NO_SIMD -DSF_NO_STDIO -DSF_NO_TRAINING -DSF_NO_FLOW" "-march=native"; do
        k=$((k + 1))
        if ! command -v "$1" >/dev/null 2>&1; then echo "FAIL compile[$cc]: $1 is not installed" > "$checks/$k.out"; continue; fi
        if $cc -I. -Wall -Wextra -Wpedantic -Werror $cfg -fsyntax-only "$tu" > "$checks/$k.log" 2>&1; then
          echo "PASS compile[$cc $cfg]" > "$checks/$k.out"
        else { echo "FAIL compile[$cc $cfg]"; head -20 "$checks/$k.log"; } > "$checks/$k.out"; fi
      done
    done
    # each example also builds as its comment says, with the implementation in its own file
    # (make links the shared object instead)
    for e in $examples; do
      k=$((k + 1))
      if gcc -std=c99 -Wall -Wextra -Wpedantic -Werror -fsyntax-only "examples/$e.c" > "$checks/$k.log" 2>&1; then
        echo "PASS compile[examples/$e.c, one file]" > "$checks/$k.out"
      else { echo "FAIL compile[examples/$e.c, one file]"; head -20 "$checks/$k.log"; } > "$checks/$k.out"; fi
    done
  ) &
  checks_pid=$!
fi
if [ "$mode" = test ] && [ -z "$runner" ] && [ -x "$build/shapeflow" ]; then
  # the CLI test (mostly one core) runs beside the test programs; counted at the end
  sh tests/test_cli.sh "$build" > "$checks/cli.log" 2>&1 &
  cli_pid=$!
fi
if [ "$mode" = test ] && [ -z "$runner" ] && [ "${BROWSER_TEST:-}" = yes ]; then
  # the teaching page in headless Chromium (beside the test programs too), when there is one
  browser=$(command -v chromium || command -v chromium-browser || true)
  # node 20.10+ has a WebSocket client behind this flag: the DevTools protocol needs one
  if [ -n "$browser" ] && node --experimental-websocket -e 'new WebSocket("ws://127.0.0.1:9")' >/dev/null 2>&1 &&
     command -v python3 >/dev/null 2>&1; then
    node --experimental-websocket tests/test_browser.js "$browser" > "$checks/browser.log" 2>&1 &
    browser_pid=$!
  else echo "SKIP browser test: no chromium, node 20.10+ or python3"; fi
fi
if [ "$mode" = test ]; then
  for t in $tests; do
    echo "== $t"
    $runner "$build/tests/$t" > "$log" 2>&1; rc=$?
    cat "$log"
    p=$(grep -c '^PASS ' "$log"); f=$(grep -c '^FAIL ' "$log")
    passed=$((passed + p)); failed=$((failed + f))
    if [ "$rc" -ne 0 ] && [ "$f" -eq 0 ]; then fail "$t exited with status $rc"; fi
  done
fi
for e in $examples; do
  echo "== example $e"
  if $runner "$build/examples/$e"; then pass; echo "PASS example $e"; else fail "example $e"; fi
done
# collect NAME PID: waits for a background suite and counts its PASS and FAIL lines
collect() {
  wait "$2"
  echo "== $1"
  cat "$checks/$1.log"
  p=$(grep -c '^PASS ' "$checks/$1.log"); f=$(grep -c '^FAIL ' "$checks/$1.log")
  passed=$((passed + p)); failed=$((failed + f))
  [ "$p" -gt 0 ] || [ "$f" -gt 0 ] || fail "$1 test printed no result"
}
[ -z "$cli_pid" ] || collect cli "$cli_pid"
[ -z "${browser_pid:-}" ] || collect browser "$browser_pid"
if [ -n "$checks_pid" ]; then
  wait "$checks_pid"
  for o in "$checks"/*.out; do
    cat "$o"
    if grep -q '^PASS ' "$o"; then pass; else failed=$((failed + 1)); fi
  done
fi
echo "$passed passed, $failed failed"
[ "$failed" -eq 0 ]
