//! The `.tgw` weight-file parser and validator on arbitrary bytes.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    if let Ok(w) = trajgraph::weights::Weights::from_bytes(data) {
        // A file that validates must bind to the engine or say why.
        let _ = trajgraph::engine::Engine::new(
            w,
            trajgraph_core::model::Capacity::uniform([1, 1], 1, 0),
        );
    }
});
