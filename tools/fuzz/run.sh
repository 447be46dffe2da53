#!/usr/bin/env bash
# Builds the fuzz targets with libFuzzer's instrumentation and AddressSanitizer (the flags cargo-fuzz passes, so no
# cargo-fuzz install is needed) and runs each for SECONDS (default 30), seeded from the committed hostile files and
# fixtures. New corpus entries go to $FUZZ_WORK (default /tmp/trajgraph-fuzz); a crash leaves its input there and
# fails the script.
#   tools/fuzz/run.sh [SECONDS] [TARGET...]
# Needs: rustup toolchain install nightly --profile minimal. Longer runs: tools/fuzz/run.sh 3600 push
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"; ROOT="$(cd "$HERE/../.." && pwd)"
SECONDS_EACH="${1:-30}"; shift || true
TARGETS=("$@"); [ ${#TARGETS[@]} -gt 0 ] || TARGETS=(tgw checkpoint osm tgm tracks push)
WORK="${FUZZ_WORK:-/tmp/trajgraph-fuzz}"
HOST="$(rustc -vV | sed -n 's/^host: //p')"
export RUSTFLAGS="-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4 \
 -Cllvm-args=-sanitizer-coverage-inline-8bit-counters -Cllvm-args=-sanitizer-coverage-pc-table \
 -Cllvm-args=-sanitizer-coverage-trace-compares --cfg fuzzing -Zsanitizer=address -Cdebug-assertions \
 -Coverflow-checks"
cargo +nightly build --release --manifest-path "$HERE/Cargo.toml" --target "$HOST" \
    $(printf -- '--bin %s ' "${TARGETS[@]}")
BIN="$HERE/target/$HOST/release"

# Seeds: every committed file of the kind, so each run starts from real structure.
seed() {
    local t="$1" d="$WORK/seeds/$1"; rm -rf "$d"; mkdir -p "$d"
    case "$t" in
        tgw) cp "$ROOT"/weights/golden/golden_hg.tgw "$d"/ ;;
        checkpoint) cp "$ROOT"/tools/tests/data/hostile/*.pt "$d"/ ;;
        osm) cp "$ROOT"/weights/demo-map.osm "$d"/
             head -c 60000 "$ROOT"/weights/demo-map.osm > "$d"/truncated.osm ;;
        tgm) "$ROOT"/target/release/trajgraph map compile "$ROOT"/weights/demo-map.osm -o "$d"/demo.tgm >/dev/null ;;
        tracks) head -n 200 "$ROOT"/weights/demo-tracks.csv > "$d"/demo.csv ;;
        push) printf '\x05\x01' > "$d"/empty-frames ;;
    esac
}

status=0
for t in "${TARGETS[@]}"; do
    seed "$t"
    mkdir -p "$WORK/corpus/$t" "$WORK/artifacts/$t"
    echo "== fuzz $t for ${SECONDS_EACH}s"
    if ! "$BIN/$t" -max_total_time="$SECONDS_EACH" -rss_limit_mb=3072 -max_len=1048576 -timeout=30 \
        -artifact_prefix="$WORK/artifacts/$t/" -print_final_stats=1 \
        "$WORK/corpus/$t" "$WORK/seeds/$t" 2>"$WORK/$t.log"; then
        echo "fuzz $t FAILED (input in $WORK/artifacts/$t/):"; tail -n 40 "$WORK/$t.log"; status=1
    fi
    grep -E "^stat::(number_of_executed_units|peak_rss_mb)|^#[0-9]+ +DONE" "$WORK/$t.log" || true
    echo "corpus $t: $(ls "$WORK/corpus/$t" | wc -l) files"
done
exit $status
