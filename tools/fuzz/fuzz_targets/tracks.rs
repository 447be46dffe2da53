//! The track-file (INTERACTION CSV) parser on arbitrary text.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        if let Ok(t) = trajgraph_tools::tracks::Tracks::parse(text) {
            let _ = t.timestamps();
        }
    }
});
