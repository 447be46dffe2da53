//! Iteration counts for tests that also run under an instruction-set emulator (qemu-aarch64 in CI, tens of times
//! slower than the hardware): `TRAJGRAPH_EMULATED=1` divides them by 10 (at least 2), so the same test bodies run
//! on the emulated target within CI's time. Natively the full counts run.

/// Whether the tests run under an emulator (`TRAJGRAPH_EMULATED` set).
#[allow(dead_code)]
pub fn emulated() -> bool {
    std::env::var_os("TRAJGRAPH_EMULATED").is_some()
}

/// `n` natively, `max(n / 10, 2)` under emulation.
#[allow(dead_code)]
pub fn scaled(n: usize) -> usize {
    if emulated() {
        (n / 10).max(2)
    } else {
        n
    }
}
