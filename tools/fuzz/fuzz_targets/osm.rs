//! The OSM reader, the Lanelet2 loader and the map compiler on arbitrary bytes (no anchor table: that is a
//! bounded search over a valid map, fuzzed through `push`).
#![no_main]
use trajgraph::map::{compile_osm, CompileOptions};

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = compile_osm(data, Some((49.0, 8.4)), &CompileOptions::default());
    let _ = compile_osm(data, None, &CompileOptions::default());
});
