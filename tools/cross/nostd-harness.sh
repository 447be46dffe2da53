#!/usr/bin/env bash
# The no_std core on a no_std target: builds no_std_core/harness as a staticlib for aarch64-unknown-none (no std,
# no alloc, panic = abort), links it into the freestanding harness no_std_core/harness/start.c (no libc, raw
# system calls) and runs it under qemu-aarch64: the golden fixture's forward pass, checked against PyTorch's
# outputs from inside the program.
#   needs: apt-get install gcc-aarch64-linux-gnu qemu-user; rustup target add aarch64-unknown-none
set -euo pipefail
cd "$(dirname "$0")/../.."
H=no_std_core/harness
OUT=target/nostd-harness
cargo build --release --manifest-path "$H/Cargo.toml" --target aarch64-unknown-none --target-dir "$OUT"
aarch64-linux-gnu-gcc -O2 -ffreestanding -nostdlib -static -no-pie -fno-stack-protector \
    "$H/start.c" "$OUT/aarch64-unknown-none/release/libtrajgraph_nostd_harness.a" -o "$OUT/harness"
ls -l "$OUT/harness"
qemu-aarch64 "$OUT/harness"
