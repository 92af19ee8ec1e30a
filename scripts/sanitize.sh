#!/usr/bin/env bash
# libmab under the sanitizers:
#   asan        AddressSanitizer (with LeakSanitizer): libmab built with -Zsanitizer=address
#               (stable rustc with RUSTC_BOOTSTRAP=1, dev profile, in target-asan/),
#               cbindings/example.c compiled with -fsanitize=address and linked with rustc's own
#               ASan runtime (one runtime for both), run on a real take with the spline filler
#               and with a small network model.
#   asan-tests  the libloading tests against that same ASan libmab: their test binaries built
#               with the same RUSTFLAGS, profile and target dir (so candle and the rest are
#               shared, not rebuilt), linked with -rdynamic so the runtime in the test binary
#               serves the dlopened library; tests/abi/tests/hostile.rs `small_*` (all of them,
#               2,000 bit flips) and every test of loader.rs but the two that run other
#               programs (Python ctypes, the C example under valgrind).
#   valgrind    memcheck on the quick cases of the libloading tests against the ordinary
#               release libmab: hostile.rs `small_*` and the small tests of loader.rs.
# Zero errors, nothing definitely or indirectly lost (LeakSanitizer at exit), or the script
# fails. The large cases (a million frames) run natively in scripts/test.sh.
#   scripts/sanitize.sh [asan|asan-tests|valgrind]...     (default all three)
# Figures (2-core machine): see docs/promises.md.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
steps=("$@")
[ ${#steps[@]} -gt 0 ] || steps=(asan asan-tests valgrind)
data="${MAB_DATA:-$root/../shared/data}"
take="$data/cmu/subjects/02/02_01.amc"
[ -f "$take" ] || { echo "sanitize: no take at $take (set MAB_DATA)"; exit 1; }
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
start=$(date +%s)
say() { echo "== sanitize: $1 ($(( $(date +%s) - start )) s)"; }

triple=x86_64-unknown-linux-gnu
asan_dir="$root/target-asan"
asan_libdir="$asan_dir/$triple/debug"
# One RUSTFLAGS for the library and the test binaries: a difference would rebuild candle and
# every other dependency (16 min on 2 cores) instead of sharing them. What only the test
# binaries need goes after `cargo rustc --`, which reaches their final crate alone.
asan_env=(env RUSTC_BOOTSTRAP=1 RUSTFLAGS="-Zsanitizer=address" CARGO_TARGET_DIR="$asan_dir")
# libmab on the system allocator (mab-ffi's `system-allocator` feature) in every build here: the
# shipped library's mimalloc would hide its allocations from ASan and valgrind.
alloc=(--features mab-ffi/system-allocator)
export ASAN_OPTIONS="detect_leaks=1:halt_on_error=1:exitcode=23:detect_stack_use_after_return=1"

# The tests' tiny seeded model (31 CMU joints), from the ordinary test build.
hostile=""
tiny_model() {
    [ -z "$hostile" ] || return 0
    cargo test --profile test-release "${alloc[@]}" -p mab-abi-tests --test hostile --no-run 2>"$work/build.log" \
        || { cat "$work/build.log"; exit 1; }
    hostile="$(sed -n 's/.*Executable tests\/hostile.rs (\(.*\))$/\1/p' "$work/build.log" | tail -n1)"
    MAB_WRITE_TINY_MODEL="$work/tiny.safetensors" "$hostile" --ignored --exact write_tiny_model >/dev/null
    [ -s "$work/tiny.safetensors" ] || { echo "sanitize: no tiny model"; exit 1; }
}

asan_lib_built=""
asan_lib() {
    [ -z "$asan_lib_built" ] || return 0
    say "AddressSanitizer build of libmab"
    # The dev profile: an optimised ASan build of candle takes ~18 min on 2 cores, this one a
    # fraction of it; the calls made under ASan are small. --target keeps build scripts and
    # proc macros uninstrumented.
    "${asan_env[@]}" cargo build "${alloc[@]}" -p mab-ffi --target "$triple"
    # An uninstrumented library would pass every check below without checking anything.
    nm -D --undefined-only "$asan_libdir/libmab.so" >"$work/libmab-undefined.txt"
    grep -q " __asan_init" "$work/libmab-undefined.txt" \
        || { echo "sanitize: $asan_libdir/libmab.so is not ASan-instrumented"; exit 1; }
    asan_lib_built=1
}

asan() {
    asan_lib
    tiny_model
    local rt
    rt="$(rustc --print sysroot)/lib/rustlib/$triple/lib/librustc-stable_rt.asan.a"
    [ -f "$rt" ] || rt="$(ls "$(rustc --print sysroot)/lib/rustlib/$triple/lib/"librustc-*_rt.asan.a | head -n1)"
    say "example.c under AddressSanitizer"
    cc -std=c11 -Wall -Wextra -Werror -g -O1 -fsanitize=address -fno-omit-frame-pointer \
        -I cbindings -c cbindings/example.c -o "$work/example.o"
    # Link rustc's ASan runtime, not the C compiler's: the library's instrumentation and the
    # runtime then come from the same LLVM. -rdynamic exports it to libmab.so.
    cc "$work/example.o" -o "$work/example-asan" -Wl,--whole-archive "$rt" -Wl,--no-whole-archive \
        -rdynamic -lpthread -ldl -lm -lrt -L"$asan_libdir" -lmab -Wl,-rpath,"$asan_libdir"
    env -u MAB_MODEL "$work/example-asan" "$take" >"$work/asan-spline.log" 2>&1 \
        || { cat "$work/asan-spline.log"; echo "sanitize: ASan failed (spline)"; exit 1; }
    grep -q "masked lhumerus over frames 100..159" "$work/asan-spline.log"
    MAB_MODEL="$work/tiny.safetensors" "$work/example-asan" "$take" >"$work/asan-model.log" 2>&1 \
        || { cat "$work/asan-model.log"; echo "sanitize: ASan failed (network)"; exit 1; }
    # A build with an embedded default model uses it (and the first run was the network too);
    # one without loads the small model named by MAB_MODEL.
    grep -qE "loading $work/tiny.safetensors|^default model:" "$work/asan-model.log"
    say "AddressSanitizer: example.c clean (spline and network)"
}

# Runs one ASan test binary ($1, its name $2, then its arguments): any ASan or LeakSanitizer
# report (exit status 23), failed test or empty run fails the script.
asan_run() {
    local exe="$1" name="$2"
    shift 2
    local log="$work/asan-${name//[^a-z]/_}.log"
    mkdir -p "$work/tmp"
    # TMPDIR: the tests' scratch folders go where the trap removes them. MAB_LIB: the
    # instrumented library, whatever the tests would find beside themselves.
    local rc=0
    TMPDIR="$work/tmp" MAB_LIB="$asan_libdir/libmab.so" MAB_DATA="$data" \
        nice -n 10 "$exe" "$@" >"$log" 2>&1 || rc=$?
    [ "$rc" -eq 0 ] || { cat "$log"; echo "sanitize: $name failed under AddressSanitizer (exit $rc)"; exit 1; }
    if grep -qE "ERROR: (AddressSanitizer|LeakSanitizer)" "$log"; then
        cat "$log"; echo "sanitize: $name: a sanitizer report"; exit 1
    fi
    local result
    result="$(grep -E "^test result: ok\. [1-9][0-9]* passed; 0 failed" "$log" | tail -n1)"
    [ -n "$result" ] || { cat "$log"; echo "sanitize: $name ran no test"; exit 1; }
    say "AddressSanitizer: $name clean: ${result#test result: }"
}

asan_tests() {
    asan_lib
    say "AddressSanitizer build of the libloading tests"
    local t exe
    declare -A exes
    for t in hostile loader; do
        # -rdynamic: the ASan runtime is linked into the test binary (rustc does so for
        # executables) and the dlopened libmab.so resolves its __asan_* calls against it.
        "${asan_env[@]}" cargo rustc "${alloc[@]}" -p mab-abi-tests --target "$triple" --test "$t" \
            --message-format=json-render-diagnostics -- -C link-arg=-rdynamic \
            >"$work/asan-build-$t.json" 2>"$work/asan-build-$t.log" \
            || { cat "$work/asan-build-$t.log"; exit 1; }
        exe="$(grep '"reason":"compiler-artifact"' "$work/asan-build-$t.json" \
            | grep "\"name\":\"$t\"" | sed -n 's/.*"executable":"\([^"]*\)".*/\1/p' | tail -n1)"
        [ -x "$exe" ] || { cat "$work/asan-build-$t.log"; echo "sanitize: no $t test binary"; exit 1; }
        exes[$t]="$exe"
    done
    # Every small case, all 2,000 single-bit flips and the seven cancelled fine-tunes included
    # (about a minute under ASan; valgrind cannot afford the fine-tunes).
    asan_run "${exes[hostile]}" "hostile.rs small_*" small_
    # loader.rs whole, but for the two tests that run other programs against the ordinary
    # library: Python's ctypes (its interpreter has no ASan runtime to lend) and the C example
    # (it runs under valgrind itself, and under ASan in the asan step).
    asan_run "${exes[loader]}" "loader.rs" --skip ctypes_suite_passes --skip c_example_and_header
}

valgrind_tests() {
    tiny_model
    say "valgrind on the small libloading cases"
    command -v valgrind >/dev/null || { echo "sanitize: valgrind is not installed"; exit 1; }
    cargo test --profile test-release "${alloc[@]}" -p mab-abi-tests --test loader --no-run 2>"$work/build2.log" \
        || { cat "$work/build2.log"; exit 1; }
    local loader
    loader="$(sed -n 's/.*Executable tests\/loader.rs (\(.*\))$/\1/p' "$work/build2.log" | tail -n1)"
    local vg=(valgrind --quiet --error-exitcode=1 --leak-check=full
        --show-leak-kinds=definite,indirect --errors-for-leak-kinds=definite,indirect
        --suppressions="$root/cbindings/valgrind.supp")
    # MAB_HOSTILE_QUICK: 200 bit flips instead of 2,000 (each is a whole model load). The
    # cancelled fine-tunes (seven training runs) did not finish in 9 minutes under valgrind on
    # the loaded 2-core machine, past the CI budget: they run natively only.
    MAB_HOSTILE_QUICK=1 MAB_DATA="$data" "${vg[@]}" "$hostile" small_ \
        --skip small_fine_tune_cancelled --test-threads=1
    say "valgrind: hostile.rs small cases clean"
    # loader.rs: its tests without the network's heavy calls or child processes (the C
    # example there runs under valgrind itself).
    local small=(versions_and_status_names skeletons_from_arrays_and_their_misuse
        reading_takes_and_bad_files fill_misuse repair_misuse detect_through_the_abi
        models_load_describe_save)
    local t
    for t in "${small[@]}"; do
        MAB_DATA="$data" "${vg[@]}" "$loader" --exact "$t" --test-threads=1 >"$work/vg-$t.log" 2>&1 \
            || { cat "$work/vg-$t.log"; echo "sanitize: valgrind failed in loader.rs $t"; exit 1; }
        grep -q "test result: ok. 1 passed" "$work/vg-$t.log" \
            || { cat "$work/vg-$t.log"; echo "sanitize: loader.rs $t did not run"; exit 1; }
    done
    say "valgrind: loader.rs small cases clean (${small[*]})"
}

for s in "${steps[@]}"; do
    case "$s" in
    asan) asan ;;
    asan-tests) asan_tests ;;
    valgrind) valgrind_tests ;;
    *) echo "sanitize: unknown step $s (asan, asan-tests, valgrind)"; exit 2 ;;
    esac
done
say "done"
