//! The PyTorch checkpoint reader (zip container and closed-world pickle) on arbitrary bytes.
#![no_main]
use trajgraph_tools::convert::{read_checkpoint, Limits};

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    // Limits scaled down so that one input cannot take the fuzzer's whole memory budget legitimately.
    let mut limits = Limits::default();
    limits.max_tensor_elements = 1 << 22;
    limits.max_total_elements = 1 << 24;
    let _ = read_checkpoint(data, &limits);
});
