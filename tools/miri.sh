#!/usr/bin/env bash
# Miri (the Rust interpreter that detects undefined behaviour) on the code it can execute:
# - the core's kernels (GEMM, convolution, eGCN, LayerNorm, activations: safe code, checked anyway);
# - the runtime's CPU kernels on small odd shapes (tests/kernels_small.rs): the portable kernels and, with
#   AVX2+FMA enabled for the interpreter, the AVX2 tile bodies, their packing and their raw-pointer loads and
#   stores (Miri has no AVX-512, so that kernel is covered by the native suites only; the full-size suite,
#   cpu::tests, ran more than 8 minutes under Miri without finishing and is not run here);
# - the two-thread split (tests/split_small.rs: the operands lent by raw pointer to the helper thread, checked
#   for data races and aliasing; Miri lowers the split thresholds so that the jobs are small);
# - the pickle reader (the converter's parser of hostile input).
# Not under Miri: Weights::map and the anonymous mappings (mmap), the MXCSR/FPCR guard (inline assembly; a no-op
# under Miri), the map-latent helper (src/latent_helper.rs: it needs a whole predictor), and the
# C ABI's integration tests (file I/O and whole predictor runs; the C side runs under ASan and UBSan in CI).
#   tools/miri.sh          the unsafe code only: the CPU kernels (what CI runs, a few minutes)
#   tools/miri.sh --all    also the safe core kernels and the pickle reader (about 10 minutes more)
#   needs: rustup toolchain install nightly --profile minimal --component miri,rust-src
set -euo pipefail
cd "$(dirname "$0")/.."
export MIRIFLAGS="${MIRIFLAGS:-}"
# libm computes fmaf (the kernels' FMA, also the reference's) and sqrt with inline assembly on x86_64, which Miri
# cannot run: its portable versions here (correctly rounded, so the same bits the assembly gives).
RUSTFLAGS="-Ctarget-feature=+avx2,+fma" cargo +nightly miri test -p trajgraph --features libm/force-soft-floats \
    --test kernels_small --test split_small
if [ "${1:-}" = "--all" ]; then
    # GATv2's edge-case test takes more than 10 minutes under the interpreter; it is safe code (the core forbids
    # unsafe), run natively and under the fuzzers' sanitizers.
    cargo +nightly miri test -p trajgraph-core --features libm/force-soft-floats --lib kernels:: -- --skip kernels::gatv2
    cargo +nightly miri test -p trajgraph-tools --lib convert::pickle::
fi
