#!/usr/bin/env bash
# Fuzzes the readers (ASF, AMC, BVH, C3D) and the model-file loader with cargo-fuzz/libFuzzer:
#   scripts/fuzz.sh [SECONDS_PER_TARGET] [TARGET...]      (default 60 s, every target)
# Each target runs for that long under AddressSanitizer with a 2 GiB RSS limit, so a panic, an
# out-of-bounds access, a hang (10 s per input) or unbounded memory is a crash. Exits non-zero if
# any target crashed, printing the crashing input (kept under fuzz/artifacts/TARGET/) and copying
# it to fuzz/regressions/TARGET/, where tests/abi/tests/hostile.rs (small_fuzz_regressions)
# replays it on every test run once it is committed.
# All five targets build together against mab-motion and mab-model without its `network`
# feature (no candle): the modelfile target fuzzes `modelfile::decode`, the byte handling that
# `modelfile::load_bytes` runs before it builds the network.
# Seeds: fuzz/seeds/TARGET (our own small files) plus pieces of the real data in
# ${MAB_DATA:-../shared/data}, cut at run time into fuzz/target/corpus/TARGET (never committed).
# The corpus persists there between runs, so later runs start from what earlier ones found.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
secs="${1:-60}"
shift || true
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(asf amc bvh c3d modelfile)
data="${MAB_DATA:-$root/../shared/data}"
fuzz="$root/fuzz"
corpus="$fuzz/target/corpus"

# cargo-fuzz passes -Zsanitizer and friends; stable rustc accepts them with RUSTC_BOOTSTRAP.
export RUSTC_BOOTSTRAP=1
if ! cargo fuzz --version >/dev/null 2>&1; then
    cargo install cargo-fuzz --locked
fi

cd "$fuzz"
# -a: debug assertions and overflow checks, as the tests have (profile test-release).
# One build of every bin in the crate: the five targets and seed_model.
t0=$(date +%s)
cargo fuzz build -a
echo "fuzz: targets built in $(( $(date +%s) - t0 )) s"
bin="$fuzz/target/x86_64-unknown-linux-gnu/release"

# Longest input per target: a little over the largest seed, so mutations stay near real sizes.
declare -A max_len=([asf]=16384 [amc]=8192 [bvh]=32768 [c3d]=262144 [modelfile]=16384)

seed() {
    local t="$1"
    mkdir -p "$corpus/$t"
    if [ -d "$fuzz/seeds/$t" ]; then
        cp -f "$fuzz/seeds/$t"/* "$corpus/$t"/ 2>/dev/null || true
    fi
    [ -d "$data" ] || { echo "fuzz: no data at $data; seeds from fuzz/seeds only"; return 0; }
    local f n
    case "$t" in
    asf)
        for f in "$data"/cmu/subjects/{01,09,131}/*.asf; do
            [ -f "$f" ] || continue
            n="$(basename "$f" .asf)"
            head -n 60 "$f" >"$corpus/$t/head60_$n"
            if [ "$(stat -c %s "$f")" -le "${max_len[asf]}" ]; then cp -f "$f" "$corpus/$t/whole_$n"; fi
        done
        ;;
    amc)
        for f in "$data"/cmu/subjects/01/01_01.amc "$data"/cmu/subjects/09/09_10.amc; do
            [ -f "$f" ] || continue
            head -n 80 "$f" >"$corpus/$t/head80_$(basename "$f" .amc)"
        done
        ;;
    bvh)
        local i=0
        for f in "$data"/cmu/bvh/*.bvh; do
            [ -f "$f" ] || continue
            i=$((i + 1))
            if [ $i -gt 3 ]; then break; fi
            n="$(basename "$f" .bvh)"
            # The whole hierarchy and two frames: a file that parses.
            awk 'm==0{print; if ($1=="MOTION") m=1; next}
                 m==1 && $1=="Frames:"{print "Frames: 2"; next}
                 m==1 && $1=="Frame"{print; m=2; next}
                 m==2 && k<2{print; k++}' "$f" >"$corpus/$t/two_frames_$n"
            head -n 40 "$f" >"$corpus/$t/head40_$n"
        done
        ;;
    c3d)
        for f in "$data"/c3d/*.c3d; do
            [ -f "$f" ] || continue
            n="$(basename "$f" .c3d)"
            # The header block and the parameter blocks that follow it (blocks are 512 bytes).
            head -c 8192 "$f" >"$corpus/$t/blocks16_$n"
            if [ "$(stat -c %s "$f")" -le "${max_len[c3d]}" ]; then cp -f "$f" "$corpus/$t/whole_$n"; fi
        done
        ;;
    modelfile)
        "$bin/seed_model" "$corpus/$t"
        ;;
    esac
}

failed=()
summary=()
for t in "${targets[@]}"; do
    seed "$t"
    log="$fuzz/target/fuzz-$t.log"
    mkdir -p "$fuzz/artifacts/$t"
    echo "== fuzz $t for ${secs}s (max_len ${max_len[$t]})"
    set +e
    "$bin/$t" "$corpus/$t" -max_total_time="$secs" -rss_limit_mb=2048 -malloc_limit_mb=2048 \
        -max_len="${max_len[$t]}" -timeout=10 -print_final_stats=1 \
        -artifact_prefix="$fuzz/artifacts/$t/" >"$log" 2>&1
    rc=$?
    set -e
    runs="$(sed -n 's/^stat::number_of_executed_units: *//p' "$log" | tail -n1)"
    eps="$(sed -n 's/^stat::average_exec_per_sec: *//p' "$log" | tail -n1)"
    rss="$(sed -n 's/^stat::peak_rss_mb: *//p' "$log" | tail -n1)"
    cov="$( (grep -o 'cov: [0-9]*' "$log" || true) | tail -n1 | cut -d' ' -f2)"
    summary+=("$t: rc=$rc runs=${runs:-?} exec/s=${eps:-?} cov=${cov:-?} peak_rss_mb=${rss:-?}")
    if [ $rc -ne 0 ]; then
        failed+=("$t")
        echo "!! $t crashed (rc $rc); log $log"
        (grep -E 'panicked|ERROR|SUMMARY|Test unit written|out-of-memory|timeout' "$log" || true) | head -n 20
        for a in $(sed -n 's/.*Test unit written to \(.*\)$/\1/p' "$log"); do
            echo "-- crash input $a ($(stat -c %s "$a") bytes):"
            od -A d -c "$a" | head -n 40 || true
            mkdir -p "$fuzz/regressions/$t"
            cp -f "$a" "$fuzz/regressions/$t/$(basename "$a")"
            echo "-- copied to fuzz/regressions/$t/$(basename "$a"): commit it with the fix"
            if [ "$t" = modelfile ]; then
                # The target also runs each input resealed (checksum recomputed); keep that
                # form too, so the replay reaches the checks past the checksum.
                "$bin/seed_model" --reseal "$a" "$fuzz/regressions/$t/$(basename "$a").sealed" \
                    && echo "-- and its resealed form, $(basename "$a").sealed" || true
            fi
        done
    fi
done
echo "== fuzz summary (${secs}s per target)"
printf '%s\n' "${summary[@]}"
if [ ${#failed[@]} -gt 0 ]; then
    echo "fuzz: crashes in: ${failed[*]}"
    exit 1
fi
echo "fuzz: no crashes"
