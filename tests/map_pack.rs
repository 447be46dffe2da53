//! The compiled map pack and its queries: round trip, corruption (truncation, bit flips in the header and the
//! arrays), structural validation of checksum-valid but inconsistent packs, nearest and radius queries against
//! brute force, and the two raster paths against each other.

use trajgraph::map::compiled::CompiledMap;
use trajgraph::map::raster::{render_patch, GlobalRaster, PatchScratch, PatchSpec};
use trajgraph::map::{compile_osm, compile_osm_file, pack, CompileOptions};
use trajgraph_tools::map_dump::dump_json;
use trajgraph_tools::synth::{synth_osm, SynthKind, DEFAULT_ORIGIN};

#[path = "support/data.rs"]
mod data;

/// The Lanelet2 example map, or `None` (after a skip line) without the data.
fn example() -> Option<CompiledMap> {
    let path = data::example_map()?;
    Some(
        compile_osm_file(&path, Some((49.0, 8.4)), &CompileOptions::default())
            .expect("the example map compiles"),
    )
}

/// A small synthesised map with its anchor table (paper settings), as `map compile` makes it.
fn small() -> CompiledMap {
    compile_osm(
        synth_osm(SynthKind::TJunction, 3, DEFAULT_ORIGIN).as_bytes(),
        Some(DEFAULT_ORIGIN),
        &CompileOptions {
            anchors: Some(trajgraph_core::config::ModelConfig::paper().graph.anchors),
            ..CompileOptions::default()
        },
    )
    .unwrap()
}

#[test]
fn anchor_table_round_trips_bit_for_bit_and_does_not_depend_on_threads() {
    let c = small();
    assert!(
        c.anchors.anchors.len() > 10,
        "{} anchors",
        c.anchors.anchors.len()
    );
    let back = pack::from_bytes(&pack::to_bytes(&c)).unwrap();
    assert_eq!(
        back.anchors, c.anchors,
        "every anchor, arc length and segment projection"
    );
    let acfg = trajgraph_core::config::ModelConfig::paper().graph.anchors;
    assert!(back.anchors.matches(&acfg));
    let mut other = acfg;
    other.length_m = 50.0;
    assert!(!back.anchors.matches(&other));
    let one = trajgraph::map::anchor_table::AnchorTable::build(&c, &acfg, 1);
    let three = trajgraph::map::anchor_table::AnchorTable::build(&c, &acfg, 3);
    assert_eq!(one, c.anchors);
    assert_eq!(three, c.anchors);
    // Without settings the table is empty and stays so.
    let mut plain = c.clone();
    plain.anchors = Default::default();
    let back = pack::from_bytes(&pack::to_bytes(&plain)).unwrap();
    assert_eq!(back.anchors, Default::default());
}

#[test]
fn version_1_packs_are_refused_with_a_hint_to_recompile() {
    let bytes = pack::to_bytes(&small());
    let header = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let text = std::str::from_utf8(&bytes[8..header]).unwrap();
    let at = text
        .find("\"version\":\"2\"")
        .expect("version in the header")
        + 8
        + 11;
    let mut old = bytes.clone();
    old[at] = b'1';
    let err = pack::from_bytes(&old).unwrap_err().to_string();
    assert!(
        err.contains("version 1") && err.contains("map compile"),
        "{err}"
    );
}

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * ((self.next() >> 11) as f64 / (1u64 << 53) as f64)
    }
}

#[test]
fn pack_round_trips_exactly_and_is_written_atomically() {
    let Some(c) = example() else {
        return;
    };
    let bytes = pack::to_bytes(&c);
    assert_eq!(bytes, pack::to_bytes(&c), "deterministic");
    let back = pack::from_bytes(&bytes).unwrap();
    assert_eq!(dump_json(&back), dump_json(&c));
    assert_eq!(
        pack::to_bytes(&back),
        bytes,
        "re-encoding a decoded pack gives the same bytes"
    );
    let dir = std::env::temp_dir().join(format!("trajgraph-pack-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.tgm");
    pack::write(&c, &path).unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), bytes);
    // No temporary files left behind.
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
    assert_eq!(pack::to_bytes(&pack::open(&path).unwrap()), bytes);
    // A file over the limit is refused before it is read.
    let big = dir.join("big.tgm");
    std::fs::File::create(&big)
        .unwrap()
        .set_len(pack::MAX_PACK_BYTES + 1)
        .unwrap();
    assert!(pack::open(&big)
        .unwrap_err()
        .to_string()
        .contains("exceeds the limit"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn every_corruption_is_rejected() {
    let bytes = pack::to_bytes(&small());
    let header = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut rejected = 0;
    // Truncation at every length in the header and at many in the data.
    let mut rng = Rng(0x5eed);
    let mut cuts: Vec<usize> = (0..header + 16).collect();
    cuts.extend((0..500).map(|_| rng.below(bytes.len())));
    for n in cuts {
        assert!(
            pack::from_bytes(&bytes[..n]).is_err(),
            "truncated to {n} bytes: accepted"
        );
        rejected += 1;
    }
    // Every bit of the header, and random bits of the arrays.
    let mut positions: Vec<(usize, u8)> = (0..header)
        .flat_map(|i| (0..8).map(move |b| (i, 1u8 << b)))
        .collect();
    positions.extend((0..3000).map(|_| {
        (
            header + rng.below(bytes.len() - header),
            1u8 << rng.below(8),
        )
    }));
    let mut b = bytes.clone();
    for (i, bit) in positions {
        b[i] ^= bit;
        assert!(
            pack::from_bytes(&b).is_err(),
            "bit {bit:#x} of byte {i} flipped: accepted"
        );
        b[i] ^= bit;
        rejected += 1;
    }
    assert_eq!(b, bytes);
    println!("{rejected} corrupted packs rejected");
}

#[test]
fn inconsistent_packs_with_valid_checksums_are_rejected() {
    let base = small();
    type Tamper = fn(&mut CompiledMap);
    let cases: Vec<(&str, Tamper, &str)> = vec![
        (
            "segment of no lanelet",
            |c| c.segment_lanelet[0] = c.lanelet_id.len() as i64,
            "segment.lanelet",
        ),
        (
            "edge to no vertex",
            |c| c.edge[0][0] = c.vertex.len() as i64,
            "routing.edge",
        ),
        ("unknown relation", |c| c.edge[0][1] = 9, "routing.edge"),
        ("negative cost", |c| c.edge_cost[0] = -1.0, "routing.edge"),
        (
            "vertex of no lanelet",
            |c| c.vertex[0][0] = -1,
            "routing.vertex",
        ),
        (
            "decreasing pointers",
            |c| c.segment_ptr.swap(1, 2),
            "segment.ptr",
        ),
        (
            "pointer past the pool",
            |c| *c.ls_ptr.last_mut().unwrap() = c.pool.len() as i64 + 1,
            "ls.ptr",
        ),
        ("NaN coordinate", |c| c.pool[3][1] = f64::NAN, "pool"),
        (
            "infinite segment",
            |c| c.segment[0][2] = f64::INFINITY,
            "segment",
        ),
        (
            "grid item out of range",
            |c| c.segment_grid.items[0] = c.segment.len() as i64,
            "segment_grid.items",
        ),
        (
            "lanelet ids not ascending",
            |c| c.lanelet_id.swap(0, 1),
            "lanelet.id",
        ),
        (
            "missing length",
            |c| {
                c.lanelet_length.pop();
            },
            "lanelet.length",
        ),
        (
            "bound of one point",
            |c| c.lanelet_right[0] = c.lanelet_left[0] + 1,
            "lanelet",
        ),
        ("unknown line kind", |c| c.ls_kind[0] = 99, "line strings"),
        (
            "anchor through no vertex",
            |c| c.anchors.anchors[0].vertices[0] = c.vertex.len() as u32,
            "anchor.path",
        ),
        (
            "anchor pointer table of the wrong size",
            |c| {
                c.anchors.ptr.pop();
            },
            "anchor.ptr",
        ),
        (
            "NaN anchor projection",
            |c| c.anchors.anchors[1].seg_s[0] = f64::NAN,
            "anchor.seg_s",
        ),
        (
            "missing anchor projection",
            |c| {
                c.anchors.anchors[2].seg_s.pop();
            },
            "anchor.seg_s",
        ),
        (
            "anchor without points",
            |c| c.anchors.anchors[3].line.clear(),
            "anchor.line_ptr",
        ),
        (
            "unknown area kind",
            |c| {
                if let Some(k) = c.area_kind.first_mut() {
                    *k = 99
                } else {
                    c.area_kind.push(99)
                }
            },
            "areas",
        ),
    ];
    for (name, tamper, want) in cases {
        let mut c = base.clone();
        tamper(&mut c);
        let err = pack::from_bytes(&pack::to_bytes(&c))
            .err()
            .unwrap_or_else(|| panic!("{name}: accepted"))
            .to_string();
        assert!(
            err.contains(want),
            "{name}: {err:?} does not mention {want:?}"
        );
    }
}

#[test]
fn nearest_and_radius_queries_match_brute_force() {
    let Some(c) = example() else {
        return;
    };
    let mut rng = Rng(42);
    let b = [
        c.segment_grid.x0,
        c.segment_grid.y0,
        c.segment_grid.x0 + c.segment_grid.nx as f64 * c.segment_grid.cell,
        c.segment_grid.y0 + c.segment_grid.ny as f64 * c.segment_grid.cell,
    ];
    let mut out = Vec::new();
    for k in 0..2000 {
        // Mostly on the map, some far outside the grid.
        let margin = if k % 10 == 0 { 300.0 } else { 0.0 };
        let p = [
            rng.range(b[0] - margin, b[2] + margin),
            rng.range(b[1] - margin, b[3] + margin),
        ];
        // libm::hypot, as the pack does (the same bits on every platform; std calls the C library).
        let dist = |i: usize| libm::hypot(c.segment[i][0] - p[0], c.segment[i][1] - p[1]);
        let brute = (0..c.segment.len())
            .min_by(|&i, &j| dist(i).total_cmp(&dist(j)).then(i.cmp(&j)))
            .unwrap();
        let (got, d) = c.nearest_segment(p).unwrap();
        assert_eq!((got, d), (brute, dist(brute)), "nearest to {p:?}");
        let r = rng.range(0.0, 60.0);
        c.segments_within(p, r, &mut out);
        let want: Vec<u32> = (0..c.segment.len())
            .filter(|&i| dist(i) <= r)
            .map(|i| i as u32)
            .collect();
        assert_eq!(out, want, "within {r} m of {p:?}");
    }
    assert!(CompiledMap::default().nearest_segment([0.0, 0.0]).is_none());
}

#[test]
fn global_raster_agrees_with_on_demand_rendering() {
    let Some(c) = example() else {
        return;
    };
    let spec = PatchSpec {
        px: 128,
        size_m: 50.0,
        channels: 10,
    };
    let prims = c.primitives();
    let g = GlobalRaster::build(&prims, 10, 50.0 / 128.0 / 2.0);
    let mut rng = Rng(7);
    let (mut a, mut b) = (vec![0u8; 10 * 128 * 16], vec![0u8; 10 * 128 * 16]);
    let mut scratch = PatchScratch::default();
    let (mut differ, mut set) = (0u32, 0u32);
    for _ in 0..50 {
        // A segment of a lanelet vehicles may use.
        let si = loop {
            let i = rng.below(c.segment.len());
            if c.lanelet_pass[c.segment_lanelet[i] as usize] & 0b11 != 0 {
                break i;
            }
        };
        let s = c.segment[si];
        let heading = s[3].atan2(s[2]);
        render_patch(&prims, &spec, [s[0], s[1]], heading, &mut a, &mut scratch);
        g.sample_patch(&spec, [s[0], s[1]], heading, &mut b);
        differ += a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x ^ y).count_ones())
            .sum::<u32>();
        set += a.iter().map(|x| x.count_ones()).sum::<u32>();
        // The patch is centred on a vehicle lanelet's centre line: the drivable layer covers the centre pixels.
        let centre = 64 * 16 + 8;
        assert!(
            a[centre] & 0x80 != 0 || a[centre - 1] & 0x01 != 0,
            "drivable at the centre of segment {si} (lanelet {})",
            c.lanelet_id[c.segment_lanelet[si] as usize]
        );
    }
    // The two differ only along edges (resampling): under 10% of the set pixels.
    assert!(
        set > 0 && differ * 10 < set,
        "{differ} of {set} set pixels differ"
    );
}
