#!/usr/bin/env bash
# Cross-builds the runtime for aarch64-unknown-linux-gnu and runs, under qemu-aarch64, the kernel suite on every
# kernel the target offers (NEON and the portable one), the flush-to-zero guard (FPCR.FZ), the golden parity
# against PyTorch's committed outputs, determinism, the allocation test (counts scaled by TRAJGRAPH_EMULATED:
# tests/support/emulated.rs), and the same output bytes as x86_64 (tests/same_bits.rs against its committed
# digests: golden graphs, the demo stream and, with the data, a real scene with the MA model).
#   needs: apt-get install gcc-aarch64-linux-gnu qemu-user; rustup target add aarch64-unknown-linux-gnu
set -euo pipefail
cd "$(dirname "$0")/../.."
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -L /usr/aarch64-linux-gnu"
export TRAJGRAPH_EMULATED=1
T=aarch64-unknown-linux-gnu
cargo test --release --target "$T" -p trajgraph --lib cpu:: -- --nocapture
cargo test --release --target "$T" -p trajgraph --test parity_golden --test determinism --test alloc_free --test same_bits
