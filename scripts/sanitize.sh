#!/usr/bin/env bash
# libmab under the sanitizers:
#   1. AddressSanitizer (with LeakSanitizer): libmab built with -Zsanitizer=address (stable
#      rustc with RUSTC_BOOTSTRAP=1, in target-asan/), cbindings/example.c compiled with
#      -fsanitize=address and linked with rustc's own ASan runtime (one runtime for both), run
#      on a real take with the spline filler and with a small network model.
#   2. valgrind (memcheck) on the quick cases of the libloading tests against the ordinary
#      release libmab: tests/abi/tests/hostile.rs `small_*` and the small tests of loader.rs.
# Zero errors, nothing definitely or indirectly lost, or the script fails. The large cases
# (a million frames) run natively in scripts/test.sh.
#   scripts/sanitize.sh [asan|valgrind]...     (default both)
# Figures (2-core machine): see docs/promises.md.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
steps=("$@")
[ ${#steps[@]} -gt 0 ] || steps=(asan valgrind)
data="${MAB_DATA:-$root/../shared/data}"
take="$data/cmu/subjects/02/02_01.amc"
[ -f "$take" ] || { echo "sanitize: no take at $take (set MAB_DATA)"; exit 1; }
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
start=$(date +%s)
say() { echo "== sanitize: $1 ($(( $(date +%s) - start )) s)"; }

# The tests' tiny seeded model (31 CMU joints), from the ordinary test build.
cargo test --profile test-release -p mab-abi-tests --test hostile --no-run 2>"$work/build.log" \
    || { cat "$work/build.log"; exit 1; }
hostile="$(sed -n 's/.*Executable tests\/hostile.rs (\(.*\))$/\1/p' "$work/build.log" | tail -n1)"
MAB_WRITE_TINY_MODEL="$work/tiny.safetensors" "$hostile" --ignored --exact write_tiny_model >/dev/null
[ -s "$work/tiny.safetensors" ] || { echo "sanitize: no tiny model"; exit 1; }

asan() {
    say "AddressSanitizer build of libmab"
    local triple=x86_64-unknown-linux-gnu
    # The dev profile: an optimised ASan build of candle takes ~18 min on 2 cores, this one a
    # fraction of it; the example's calls are small. --target keeps build scripts and proc
    # macros uninstrumented.
    RUSTC_BOOTSTRAP=1 RUSTFLAGS="-Zsanitizer=address" CARGO_TARGET_DIR="$root/target-asan" \
        cargo build -p mab-ffi --target "$triple"
    local libdir="$root/target-asan/$triple/debug"
    local rt
    rt="$(rustc --print sysroot)/lib/rustlib/$triple/lib/librustc-stable_rt.asan.a"
    [ -f "$rt" ] || rt="$(ls "$(rustc --print sysroot)/lib/rustlib/$triple/lib/"librustc-*_rt.asan.a | head -n1)"
    say "example.c under AddressSanitizer"
    cc -std=c11 -Wall -Wextra -Werror -g -O1 -fsanitize=address -fno-omit-frame-pointer \
        -I cbindings -c cbindings/example.c -o "$work/example.o"
    # Link rustc's ASan runtime, not the C compiler's: the library's instrumentation and the
    # runtime then come from the same LLVM. -rdynamic exports it to libmab.so.
    cc "$work/example.o" -o "$work/example-asan" -Wl,--whole-archive "$rt" -Wl,--no-whole-archive \
        -rdynamic -lpthread -ldl -lm -lrt -L"$libdir" -lmab -Wl,-rpath,"$libdir"
    export ASAN_OPTIONS="detect_leaks=1:halt_on_error=1:exitcode=23:detect_stack_use_after_return=1"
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

valgrind_tests() {
    say "valgrind on the small libloading cases"
    command -v valgrind >/dev/null || { echo "sanitize: valgrind is not installed"; exit 1; }
    cargo test --profile test-release -p mab-abi-tests --test loader --no-run 2>"$work/build2.log" \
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
    valgrind) valgrind_tests ;;
    *) echo "sanitize: unknown step $s (asan, valgrind)"; exit 2 ;;
    esac
done
say "done"
