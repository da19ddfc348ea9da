#!/usr/bin/env bash
# Build the fuzz targets with libFuzzer's coverage instrumentation on the stable toolchain (the
# flags `cargo fuzz build -s none` passes, without needing cargo-fuzz or nightly), seed each from
# tests/corpus/, and run each for SECONDS (default 120) or RUNS executions, whichever comes first.
# The last stats of every run go to ../docs/results/fuzz-<target>.txt.
#   usage: fuzz/run.sh [SECONDS] [RUNS] [targets...]
set -euo pipefail
cd "$(dirname "$0")"
secs=${1:-120}
runs=${2:-1000000}
shift 2 || true
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(obj off ply gltf repair)
export RUSTFLAGS="-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4 \
-Cllvm-args=-sanitizer-coverage-inline-8bit-counters -Cllvm-args=-sanitizer-coverage-pc-table \
-Cllvm-args=-sanitizer-coverage-trace-compares --cfg fuzzing"
export CARGO_TARGET_DIR="$PWD/target"
# --target: the flags then apply to the targets only, not to build scripts and proc macros
nice -n 10 cargo build --release --bins --target x86_64-unknown-linux-gnu
bin=target/x86_64-unknown-linux-gnu/release
mkdir -p ../docs/results artifacts
for t in "${targets[@]}"; do
  seeds="work/$t"
  mkdir -p "$seeds"
  case $t in
    obj) cp ../tests/corpus/*.obj "$seeds"/ ;;
    off) cp ../tests/corpus/*.off "$seeds"/ ;;
    ply) cp ../tests/corpus/*.ply "$seeds"/ ;;
    gltf) cp ../tests/corpus/*.gltf ../tests/corpus/*.glb "$seeds"/ ;;
    repair) cp ../tests/corpus/*.off ../tests/corpus/*.obj "$seeds"/ ;;
  esac
  out="../docs/results/fuzz-$t.txt"
  {
    echo "# target $t: $(date -u +%FT%TZ), $(nproc) cores ($(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //')), -max_total_time=$secs -runs=$runs"
    nice -n 10 "$bin/$t" "$seeds" -max_total_time="$secs" -runs="$runs" -rss_limit_mb=2048 \
      -timeout=10 -max_len=262144 -print_final_stats=1 -artifact_prefix="artifacts/$t-" 2>&1 \
      | grep -v '^#[0-9]*\s*\(NEW\|REDUCE\)' | tail -n 40 || true
  } > "$out"
  tail -n 12 "$out"
done
