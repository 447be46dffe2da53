//! The malformed-map corpus: a small valid Lanelet2 map, broken one way at a time (missing references, duplicate
//! ids, a lanelet without a bound, empty and degenerate ways, DTD and entity expansion, absurd coordinates,
//! inconsistent regulatory elements, malformed XML, a file over the size limit). Every case must fail with a
//! typed error that names the offending element, never panic, and stay within a memory bound.
//!
//! One test function: the peak-memory measurement uses a process-wide counting allocator.

#[path = "support/counting.rs"]
mod counting;

#[global_allocator]
static A: counting::Counting = counting::Counting;

use trajgraph::map::{compile_osm, compile_osm_file, osm::MAX_OSM_BYTES, CompileOptions, MapError};

const ORIGIN: Option<(f64, f64)> = Some((49.0, 8.4));

/// Two consecutive lanelets with a traffic light, a crosswalk area. Node ids 1-8, ways 10-15, relations 20-31.
const BASE: &str = r#"<?xml version="1.0" encoding="UTF-8"?>
<osm version="0.6">
  <node id="1" lat="49.0000" lon="8.4000"/>
  <node id="2" lat="49.0001" lon="8.4000"/>
  <node id="3" lat="49.0002" lon="8.4000"/>
  <node id="4" lat="49.0000" lon="8.40005"/>
  <node id="5" lat="49.0001" lon="8.40005"/>
  <node id="6" lat="49.0002" lon="8.40005"/>
  <node id="7" lat="49.00011" lon="8.40007"/>
  <node id="8" lat="49.00011" lon="8.40008"/>
  <way id="10"><nd ref="1"/><nd ref="2"/><tag k="type" v="line_thin"/><tag k="subtype" v="solid"/></way>
  <way id="11"><nd ref="4"/><nd ref="5"/><tag k="type" v="curbstone"/></way>
  <way id="12"><nd ref="2"/><nd ref="3"/><tag k="type" v="line_thin"/><tag k="subtype" v="solid"/></way>
  <way id="13"><nd ref="5"/><nd ref="6"/><tag k="type" v="curbstone"/></way>
  <way id="14"><nd ref="2"/><nd ref="5"/><tag k="type" v="stop_line"/></way>
  <way id="15"><nd ref="7"/><nd ref="8"/><tag k="type" v="traffic_light"/></way>
  <way id="16"><nd ref="3"/><nd ref="6"/><nd ref="8"/><nd ref="3"/></way>
  <relation id="20"><member type="way" ref="10" role="left"/><member type="way" ref="11" role="right"/><member type="relation" ref="30" role="regulatory_element"/><tag k="type" v="lanelet"/><tag k="subtype" v="road"/></relation>
  <relation id="21"><member type="way" ref="12" role="left"/><member type="way" ref="13" role="right"/><tag k="type" v="lanelet"/><tag k="subtype" v="road"/></relation>
  <relation id="30"><member type="way" ref="15" role="refers"/><member type="way" ref="14" role="ref_line"/><tag k="type" v="regulatory_element"/><tag k="subtype" v="traffic_light"/></relation>
  <relation id="31"><member type="way" ref="16" role="outer"/><tag k="type" v="multipolygon"/><tag k="subtype" v="parking"/></relation>
</osm>
"#;

fn edit(from: &str, to: &str) -> Vec<u8> {
    assert!(BASE.contains(from), "corpus edit {from:?} does not apply");
    BASE.replacen(from, to, 1).into_bytes()
}

/// (name, bytes, origin, substrings the error must contain).
fn corpus() -> Vec<(&'static str, Vec<u8>, Option<(f64, f64)>, Vec<&'static str>)> {
    let laughs = {
        let mut s =
            String::from("<?xml version=\"1.0\"?>\n<!DOCTYPE osm [\n <!ENTITY lol \"lol\">\n");
        for i in 1..10 {
            s.push_str(&format!(
                " <!ENTITY lol{i} \"{}\">\n",
                format!(
                    "&lol{};",
                    if i == 1 {
                        String::new()
                    } else {
                        (i - 1).to_string()
                    }
                )
                .repeat(10)
            ));
        }
        s.push_str("]>\n<osm><node id=\"1\" lat=\"0\" lon=\"0\"><tag k=\"x\" v=\"&lol9;\"/></node></osm>\n");
        s.into_bytes()
    };
    let deep = format!(
        "<osm>{}{}</osm>",
        "<a>".repeat(10_000),
        "</a>".repeat(10_000)
    )
    .into_bytes();
    let many_nodes = {
        // Many valid nodes referring to nothing: fine by itself, so break the last way instead.
        let nodes: String = (100..20_100)
            .map(|i| format!("  <node id=\"{i}\" lat=\"49.0\" lon=\"8.4\"/>\n"))
            .collect();
        BASE.replacen("  <node id=\"1\"", &format!("{nodes}  <node id=\"1\""), 1)
            .replacen(
                "<nd ref=\"6\"/><nd ref=\"8\"/>",
                "<nd ref=\"6\"/><nd ref=\"999999\"/>",
                1,
            )
            .into_bytes()
    };
    // Lanelet 20's left bound made of 4,097 points (nodes 1 and 2 alternating): over the bound-point limit.
    let long_bound = edit(
        r#"<way id="10"><nd ref="1"/><nd ref="2"/>"#,
        &format!(
            r#"<way id="10">{}<nd ref="1"/>"#,
            r#"<nd ref="1"/><nd ref="2"/>"#.repeat(2048)
        ),
    );
    // 514 copies of lanelet 20 on their own nodes, each shifted by 0.07 mm: every copy overlaps all the others,
    // more than the conflicting-relation limit allows one lanelet.
    let stacked = {
        let mut extra = String::new();
        for i in 0..514 {
            let (n, w, r) = (1000 + 4 * i, 10_000 + 2 * i, 50_000 + i);
            let dx = 1e-9 * f64::from(i);
            for (k, (lat, lon)) in [
                (0, (49.0, 8.4)),
                (1, (49.0001, 8.4)),
                (2, (49.0, 8.40005)),
                (3, (49.0001, 8.40005)),
            ] {
                extra.push_str(&format!(
                    "  <node id=\"{}\" lat=\"{lat}\" lon=\"{}\"/>\n",
                    n + k,
                    lon + dx
                ));
            }
            extra.push_str(&format!(
                "  <way id=\"{w}\"><nd ref=\"{n}\"/><nd ref=\"{}\"/></way>\n  <way id=\"{}\"><nd ref=\"{}\"/><nd ref=\"{}\"/></way>\n",
                n + 1, w + 1, n + 2, n + 3
            ));
            extra.push_str(&format!(
                "  <relation id=\"{r}\"><member type=\"way\" ref=\"{w}\" role=\"left\"/><member type=\"way\" ref=\"{}\" role=\"right\"/><tag k=\"type\" v=\"lanelet\"/><tag k=\"subtype\" v=\"road\"/><tag k=\"one_way\" v=\"yes\"/></relation>\n",
                w + 1
            ));
        }
        BASE.replacen("</osm>", &format!("{extra}</osm>"), 1)
            .into_bytes()
    };
    vec![
        ("bound over the point limit", long_bound, ORIGIN, vec!["relation 20", "4097 points", "limit of 4096"]),
        ("lanelet overlapping too many others", stacked, ORIGIN, vec!["overlaps more than 512 other lanelets"]),
        ("missing node reference", edit(r#"<nd ref="1"/><nd ref="2"/>"#, r#"<nd ref="1"/><nd ref="99"/>"#), ORIGIN, vec!["way 10", "node 99"]),
        ("missing member way", edit(r#"ref="11" role="right""#, r#"ref="77" role="right""#), ORIGIN, vec!["relation 20", "way 77"]),
        ("missing member relation", edit(r#"ref="30" role="regulatory_element""#, r#"ref="88" role="regulatory_element""#), ORIGIN, vec!["relation 20", "relation 88"]),
        ("duplicate node id", edit(r#"<node id="8""#, r#"<node id="7""#), ORIGIN, vec!["node 7", "twice"]),
        ("duplicate way id", edit(r#"<way id="13">"#, r#"<way id="12">"#), ORIGIN, vec!["way 12", "twice"]),
        ("duplicate relation id", edit(r#"<relation id="21">"#, r#"<relation id="20">"#), ORIGIN, vec!["relation 20", "twice"]),
        ("lanelet without a right bound", edit(r#"<member type="way" ref="11" role="right"/>"#, ""), ORIGIN, vec!["relation 20", "right bound"]),
        ("lanelet with two left bounds", edit(r#"<member type="way" ref="10" role="left"/>"#, r#"<member type="way" ref="10" role="left"/><member type="way" ref="12" role="left"/>"#), ORIGIN, vec!["relation 20", "left bound"]),
        ("lanelet bound is a node", edit(r#"<member type="way" ref="11" role="right"/>"#, r#"<member type="node" ref="4" role="right"/>"#), ORIGIN, vec!["relation 20", "not a way"]),
        ("empty way", edit(r#"<way id="11"><nd ref="4"/><nd ref="5"/>"#, r#"<way id="11">"#), ORIGIN, vec!["way 11", "no nodes"]),
        ("degenerate bound", edit(r#"<way id="11"><nd ref="4"/><nd ref="5"/>"#, r#"<way id="11"><nd ref="4"/>"#), ORIGIN, vec!["relation 20", "fewer than 2 points"]),
        ("open area ring", edit(r#"<nd ref="8"/><nd ref="3"/></way>"#, r#"<nd ref="8"/></way>"#), ORIGIN, vec!["relation 31", "ring"]),
        ("DTD with entity expansion", laughs, ORIGIN, vec!["line 2", "document type declarations"]),
        ("undeclared entity", edit(r#"v="road"/></relation>"#, r#"v="&road;"/></relation>"#), ORIGIN, vec!["line 18", "entity"]),
        ("latitude beyond the pole", edit(r#"lat="49.0002" lon="8.4000""#, r#"lat="1e308" lon="8.4000""#), ORIGIN, vec!["node 3", "not on Earth"]),
        ("NaN longitude", edit(r#"lat="49.0001" lon="8.40005""#, r#"lat="49.0001" lon="NaN""#), ORIGIN, vec!["node 5", "finite"]),
        ("node far from the origin", edit(r#"lat="49.0000" lon="8.40005""#, r#"lat="-40.0" lon="8.40005""#), ORIGIN, vec!["node 4", "from the origin"]),
        ("origin outside UTM", BASE.as_bytes().to_vec(), Some((89.5, 0.0)), vec!["origin", "UTM"]),
        ("no local coordinates without an origin", BASE.as_bytes().to_vec(), None, vec!["node 1", "local_x"]),
        ("local_x not a number", BASE.replace(r#"lat="49.0000" lon="8.4000"/>"#, r#"lat="49.0000" lon="8.4000"><tag k="local_x" v="east"/><tag k="local_y" v="0"/></node>"#).into_bytes(), None, vec!["node 1", "local_x"]),
        ("traffic light with two stop lines", edit(r#"<member type="way" ref="14" role="ref_line"/>"#, r#"<member type="way" ref="14" role="ref_line"/><member type="way" ref="11" role="ref_line"/>"#), ORIGIN, vec!["relation 30", "stop line"]),
        ("traffic light without a light", edit(r#"<member type="way" ref="15" role="refers"/>"#, ""), ORIGIN, vec!["relation 30", "traffic light"]),
        ("regulatory element without subtype", edit(r#"<tag k="subtype" v="traffic_light"/>"#, ""), ORIGIN, vec!["relation 30", "subtype"]),
        ("non-integer id", edit(r#"<way id="14">"#, r#"<way id="fourteen">"#), ORIGIN, vec!["way", "line 15", "fourteen"]),
        ("unknown member type", edit(r#"<member type="way" ref="16""#, r#"<member type="area" ref="16""#), ORIGIN, vec!["relation 31", "member type"]),
        ("truncated file", BASE.as_bytes()[..BASE.len() / 2].to_vec(), ORIGIN, vec!["document ends"]),
        ("mismatched closing tag", edit("</way>\n  <way id=\"12\">", "</node>\n  <way id=\"12\">"), ORIGIN, vec!["line 12", "closes"]),
        ("nesting too deep", deep, ORIGIN, vec!["nested too deeply"]),
        ("attribute too long", edit(r#"v="parking""#, &format!("v=\"{}\"", "p".repeat(100_000))), ORIGIN, vec!["too long"]),
        ("not UTF-8", { let mut b = BASE.as_bytes().to_vec(); b[60] = 0xff; b }, ORIGIN, vec!["UTF-8", "byte 60"]),
        ("empty file", Vec::new(), ORIGIN, vec!["no root element"]),
        ("many nodes, one broken way", many_nodes, ORIGIN, vec!["way 16", "node 999999"]),
    ]
}

fn must_fail(
    name: &str,
    result: Result<trajgraph::map::CompiledMap, MapError>,
    want: &[&str],
) -> String {
    let err = match result {
        Ok(_) => panic!("{name}: accepted"),
        Err(e) => e.to_string(),
    };
    for w in want {
        assert!(
            err.contains(w),
            "{name}: error {err:?} does not mention {w:?}"
        );
    }
    err
}

/// The peak counter is process-wide: tests of this file that allocate run one at a time, so that one test's
/// allocations never count in another's peak (the far-apart lanelets test once pushed the corpus over its bound).
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn malformed_maps_fail_with_errors_naming_the_element() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    // The base map itself is valid.
    let ok = compile_osm(BASE.as_bytes(), ORIGIN, &CompileOptions::default())
        .expect("the base map compiles");
    assert_eq!(ok.num_lanelets(), 2);
    assert_eq!(
        ok.edge.iter().filter(|e| e[1] == 0).count(),
        1,
        "lanelet 20 -> 21"
    );

    let mut report = Vec::new();
    for (name, bytes, origin, want) in corpus() {
        let base = counting::start_peak();
        let t = std::time::Instant::now();
        let err = must_fail(
            name,
            compile_osm(&bytes, origin, &CompileOptions::default()),
            &want,
        );
        let grown = counting::peak_since(base);
        // Memory stays within a small multiple of the input.
        let bound = 16 * bytes.len() + (4 << 20);
        assert!(
            grown < bound,
            "{name}: {grown} bytes at peak for {} bytes of input",
            bytes.len()
        );
        report.push(format!(
            "{name:<40} {:>7.2} ms {:>9} B peak  {err}",
            t.elapsed().as_secs_f64() * 1e3,
            grown
        ));
    }
    println!("{}", report.join("\n"));

    // A file over the size limit is refused before it is read (a sparse file: no disk, no memory).
    let dir = std::env::temp_dir().join(format!("trajgraph-malformed-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let big = dir.join("big.osm");
    std::fs::File::create(&big)
        .unwrap()
        .set_len(MAX_OSM_BYTES as u64 + 1)
        .unwrap();
    let base = counting::start_peak();
    must_fail(
        "file over the size limit",
        compile_osm_file(&big, ORIGIN, &CompileOptions::default()),
        &["exceeds the limit"],
    );
    assert!(
        counting::peak_since(base) < 1 << 20,
        "the big file was read"
    );
    // The same limit holds for bytes handed in directly.
    let huge = vec![b' '; MAX_OSM_BYTES + 1];
    must_fail(
        "bytes over the size limit",
        compile_osm(&huge, ORIGIN, &CompileOptions::default()),
        &["exceeds the limit"],
    );
    drop(huge);
    must_fail(
        "missing file",
        compile_osm_file(&dir.join("absent.osm"), ORIGIN, &CompileOptions::default()),
        &["absent.osm"],
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Regression (hostile maps): the map-pack size grew with the extent squared: a 1.3 KB OSM with two lanelets 42 km
/// apart gave a 167 MB pack of empty 10 m grid cells (60 km: 225 MB; 200 km asked for 5.2 GB and aborted). The
/// grids now coarsen past a cell budget; queries answer as before.
#[test]
fn lanelets_far_apart_make_a_small_pack_and_queries_still_answer() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    use trajgraph::map::grid::{MAX_GRID_CELLS, MAX_GRID_ENTRIES};
    // Lanelet 21 moved 0.3 degrees north and east (about 33 km and 22 km).
    let far = BASE
        .replace(r#"<node id="3" lat="49.0002" lon="8.4000"/>"#, r#"<node id="3" lat="49.3002" lon="8.7000"/>"#)
        .replace(r#"<node id="6" lat="49.0002" lon="8.40005"/>"#, r#"<node id="6" lat="49.3002" lon="8.70005"/>"#)
        .replace(r#"<node id="2" lat="49.0001" lon="8.4000"/>"#, r#"<node id="2" lat="49.0001" lon="8.4000"/><node id="40" lat="49.3001" lon="8.7000"/>"#)
        .replace(r#"<node id="5" lat="49.0001" lon="8.40005"/>"#, r#"<node id="5" lat="49.0001" lon="8.40005"/><node id="41" lat="49.3001" lon="8.70005"/>"#)
        .replace(r#"<way id="12"><nd ref="2"/>"#, r#"<way id="12"><nd ref="40"/>"#)
        .replace(r#"<way id="13"><nd ref="5"/>"#, r#"<way id="13"><nd ref="41"/>"#)
        .replace(r#"<way id="16"><nd ref="3"/><nd ref="6"/><nd ref="8"/><nd ref="3"/></way>"#, r#"<way id="16"><nd ref="1"/><nd ref="4"/><nd ref="8"/><nd ref="1"/></way>"#);
    let c = compile_osm(far.as_bytes(), ORIGIN, &CompileOptions::default()).unwrap();
    let bytes = trajgraph::map::pack::to_bytes(&c);
    assert!(bytes.len() < 16 << 20, "{} bytes", bytes.len());
    for g in [&c.segment_grid, &c.prim_grid] {
        assert!(g.nx * g.ny <= MAX_GRID_CELLS && g.items.len() <= MAX_GRID_ENTRIES);
    }
    assert!(
        c.segment_grid.cell > 10.0,
        "the cell grew: {}",
        c.segment_grid.cell
    );
    // Nearest segment from points near each lanelet and in between: the brute-force answer.
    let far_end = c
        .segment
        .iter()
        .fold([f64::MIN; 2], |m, s| [m[0].max(s[0]), m[1].max(s[1])]);
    for p in [
        [0.0, 0.0],
        [3.0, 12.0],
        far_end,
        [far_end[0] / 2.0, far_end[1] / 3.0],
        [-500.0, 9e3],
    ] {
        let brute = c
            .segment
            .iter()
            .enumerate()
            .map(|(i, s)| (i, (s[0] - p[0]).hypot(s[1] - p[1])))
            .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)))
            .unwrap();
        assert_eq!(c.nearest_segment(p), Some(brute), "{p:?}");
    }
    // And the pack round-trips.
    let back = trajgraph::map::pack::from_bytes(&bytes).unwrap();
    assert_eq!(back.segment_grid, c.segment_grid);
}
