//! The map-pack (`.tgm`) reader and validator on arbitrary bytes.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = trajgraph::map::pack::from_bytes(data);
});
