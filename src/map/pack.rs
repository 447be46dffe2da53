//! The compiled map pack (`.tgm`): one versioned, checksummed file, validated completely at open.
//!
//! Container: the canonical safetensors layout of `crate::tensorfile` (JSON header padded to 8 bytes, arrays in
//! name order), with every array of an 8-byte element type (I64 or F64), so every array starts 8-byte aligned and
//! the file could be memory-mapped and viewed in place (this build reads it and copies the arrays out). Metadata: `format = trajgraph.map`, `version = 1`, the
//! origin, the segment length, and `checksum`: CRC-64/XZ over every array's bytes (in file order) and every other
//! metadata value (in key order). The array names and meanings are those of [`CompiledMap`]'s fields (docs/maps.md).
//! Version 2 added the anchor table (`anchor.*` arrays and the `anchor_settings` metadata); version 1 packs are
//! refused with a message that says to recompile them.
//!
//! [`open`] reads the file, checks the container, the checksum, every shape, every index against what it
//! indexes, pointer arrays for monotonicity and bounds, relation and kind codes, and the finiteness of every
//! coordinate, and only then copies the arrays out into a [`CompiledMap`].

use std::path::Path;

use trajgraph_core::format::crc64::Crc64;

use super::anchor_table::{Anchor, AnchorSettings, AnchorTable};
use super::compiled::{CompiledMap, AREA_KINDS, LINE_KINDS, SUBTYPE_OTHER};
use super::grid::Grid;
use super::osm::MapError;
use super::routing::relation_from_code;
use crate::tensorfile::{write_atomic, ElemType, TensorFile, TensorFileWriter};

pub const PACK_FORMAT: &str = "trajgraph.map";
pub const PACK_VERSION: &str = "2";
/// Largest pack accepted.
pub const MAX_PACK_BYTES: u64 = 4 << 30;

enum Arr<'a> {
    I(&'a [i64], Vec<usize>),
    F(&'a [f64], Vec<usize>),
}

fn arrays(c: &CompiledMap) -> Vec<(&'static str, Arr<'_>)> {
    use Arr::{F, I};
    fn flat2(v: &[[f64; 2]]) -> &[f64] {
        v.as_flattened()
    }
    vec![
        ("pool", F(flat2(&c.pool), vec![c.pool.len(), 2])),
        ("point.id", I(&c.point_id, vec![c.point_id.len()])),
        ("point.xy", F(flat2(&c.point_xy), vec![c.point_xy.len(), 2])),
        ("lanelet.id", I(&c.lanelet_id, vec![c.lanelet_id.len()])),
        (
            "lanelet.subtype",
            I(&c.lanelet_subtype, vec![c.lanelet_subtype.len()]),
        ),
        (
            "lanelet.pass",
            I(&c.lanelet_pass, vec![c.lanelet_pass.len()]),
        ),
        (
            "lanelet.left_ls",
            I(&c.lanelet_left_ls, vec![c.lanelet_left_ls.len()]),
        ),
        (
            "lanelet.right_ls",
            I(&c.lanelet_right_ls, vec![c.lanelet_right_ls.len()]),
        ),
        (
            "lanelet.left",
            I(&c.lanelet_left, vec![c.lanelet_left.len()]),
        ),
        (
            "lanelet.right",
            I(&c.lanelet_right, vec![c.lanelet_right.len()]),
        ),
        (
            "lanelet.center",
            I(&c.lanelet_center, vec![c.lanelet_center.len()]),
        ),
        (
            "lanelet.length",
            F(&c.lanelet_length, vec![c.lanelet_length.len()]),
        ),
        (
            "routing.vertex",
            I(c.vertex.as_flattened(), vec![c.vertex.len(), 2]),
        ),
        ("routing.edge_ptr", I(&c.edge_ptr, vec![c.edge_ptr.len()])),
        (
            "routing.edge",
            I(c.edge.as_flattened(), vec![c.edge.len(), 2]),
        ),
        (
            "routing.edge_cost",
            F(&c.edge_cost, vec![c.edge_cost.len()]),
        ),
        ("segment.ptr", I(&c.segment_ptr, vec![c.segment_ptr.len()])),
        (
            "segment.xy",
            F(c.segment.as_flattened(), vec![c.segment.len(), 4]),
        ),
        (
            "segment.s",
            F(c.segment_s.as_flattened(), vec![c.segment_s.len(), 2]),
        ),
        (
            "segment.lanelet",
            I(&c.segment_lanelet, vec![c.segment_lanelet.len()]),
        ),
        (
            "segment_grid.ptr",
            I(&c.segment_grid.ptr, vec![c.segment_grid.ptr.len()]),
        ),
        (
            "segment_grid.items",
            I(&c.segment_grid.items, vec![c.segment_grid.items.len()]),
        ),
        ("prim.layers", I(&c.prim_layers, vec![c.prim_layers.len()])),
        (
            "prim.polygon",
            I(&c.prim_polygon, vec![c.prim_polygon.len()]),
        ),
        ("prim.width", F(&c.prim_width, vec![c.prim_width.len()])),
        ("prim.ptr", I(&c.prim_ptr, vec![c.prim_ptr.len()])),
        (
            "prim_grid.ptr",
            I(&c.prim_grid.ptr, vec![c.prim_grid.ptr.len()]),
        ),
        (
            "prim_grid.items",
            I(&c.prim_grid.items, vec![c.prim_grid.items.len()]),
        ),
        ("ls.id", I(&c.ls_id, vec![c.ls_id.len()])),
        ("ls.kind", I(&c.ls_kind, vec![c.ls_kind.len()])),
        ("ls.dashed", I(&c.ls_dashed, vec![c.ls_dashed.len()])),
        ("ls.ptr", I(&c.ls_ptr, vec![c.ls_ptr.len()])),
        ("area.id", I(&c.area_id, vec![c.area_id.len()])),
        ("area.kind", I(&c.area_kind, vec![c.area_kind.len()])),
        ("area.ptr", I(&c.area_ptr, vec![c.area_ptr.len()])),
    ]
}

fn grid_meta(g: &Grid) -> String {
    format!("{:?},{:?},{:?},{},{}", g.x0, g.y0, g.cell, g.nx, g.ny)
}

fn parse_grid_meta(s: &str) -> Option<(f64, f64, f64, usize, usize)> {
    let p: Vec<&str> = s.split(',').collect();
    if p.len() != 5 {
        return None;
    }
    Some((
        p[0].parse().ok()?,
        p[1].parse().ok()?,
        p[2].parse().ok()?,
        p[3].parse().ok()?,
        p[4].parse().ok()?,
    ))
}

fn metadata(c: &CompiledMap) -> Vec<(&'static str, String)> {
    vec![
        (
            "origin",
            c.origin
                .map_or("local".to_string(), |(a, b)| format!("{a:?},{b:?}")),
        ),
        ("segment_max_m", format!("{:?}", c.segment_max_m)),
        ("segment_grid", grid_meta(&c.segment_grid)),
        ("prim_grid", grid_meta(&c.prim_grid)),
        (
            "anchor_settings",
            c.anchors.settings.map_or("none".to_string(), |v| {
                format!("{:?},{:?},{:?},{:?}", v[0], v[1], v[2], v[3])
            }),
        ),
    ]
}

/// The anchor table as flat arrays: `anchor.ptr` (per routing vertex, into the anchors), `anchor.path_ptr` /
/// `anchor.path` (each anchor's routing vertices), `anchor.line_ptr` / `anchor.line` (its polyline) and
/// `anchor.seg_s` (its segment projections; the count per anchor follows from its lanelets).
fn anchor_arrays(t: &AnchorTable) -> [(&'static str, Owned); 6] {
    let mut path_ptr = vec![0i64];
    let mut line_ptr = vec![0i64];
    let (mut path, mut line, mut seg_s) = (Vec::new(), Vec::new(), Vec::new());
    for a in &t.anchors {
        path.extend(a.vertices.iter().map(|&v| i64::from(v)));
        path_ptr.push(path.len() as i64);
        line.extend(a.line.iter().flat_map(|p| [p[0], p[1]]));
        line_ptr.push((line.len() / 2) as i64);
        seg_s.extend_from_slice(&a.seg_s);
    }
    let owned_i = |v: Vec<i64>| {
        let n = v.len();
        Owned::I(v, vec![n])
    };
    let nl = line.len() / 2;
    let ns = seg_s.len();
    [
        (
            "anchor.ptr",
            owned_i(t.ptr.iter().map(|&v| i64::from(v)).collect()),
        ),
        ("anchor.path_ptr", owned_i(path_ptr)),
        ("anchor.path", owned_i(path)),
        ("anchor.line_ptr", owned_i(line_ptr)),
        ("anchor.line", Owned::F(line, vec![nl, 2])),
        ("anchor.seg_s", Owned::F(seg_s, vec![ns])),
    ]
}

enum Owned {
    I(Vec<i64>, Vec<usize>),
    F(Vec<f64>, Vec<usize>),
}

fn checksum(data: &[&[u8]], meta: &[(&str, &str)]) -> u64 {
    let mut crc = Crc64::new();
    for d in data {
        crc.update(d);
    }
    let mut m: Vec<_> = meta.to_vec();
    m.sort();
    for (k, v) in m {
        crc.update(k.as_bytes());
        crc.update(&[0]);
        crc.update(v.as_bytes());
        crc.update(&[0]);
    }
    crc.finish()
}

/// The pack bytes of a compiled map.
pub fn to_bytes(c: &CompiledMap) -> Vec<u8> {
    let mut w = TensorFileWriter::new();
    let le_i = |v: &[i64]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
    let le_f = |v: &[f64]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
    let mut all: Vec<(&str, ElemType, Vec<usize>, Vec<u8>)> = arrays(c)
        .into_iter()
        .map(|(name, a)| match a {
            Arr::I(v, s) => (name, ElemType::I64, s, le_i(v)),
            Arr::F(v, s) => (name, ElemType::F64, s, le_f(v)),
        })
        .collect();
    all.extend(
        anchor_arrays(&c.anchors)
            .into_iter()
            .map(|(name, a)| match a {
                Owned::I(v, s) => (name, ElemType::I64, s, le_i(&v)),
                Owned::F(v, s) => (name, ElemType::F64, s, le_f(&v)),
            }),
    );
    all.sort_by_key(|a| a.0);
    let mut data: Vec<Vec<u8>> = Vec::new();
    for (name, ty, shape, bytes) in all {
        w.raw(name, ty, &shape, bytes.clone());
        data.push(bytes);
    }
    let meta = metadata(c);
    let meta_ref: Vec<(&str, &str)> = meta.iter().map(|(k, v)| (*k, v.as_str())).collect();
    let sum = checksum(
        &data.iter().map(|d| d.as_slice()).collect::<Vec<_>>(),
        &meta_ref,
    );
    w.metadata("format", PACK_FORMAT)
        .metadata("version", PACK_VERSION);
    for (k, v) in &meta {
        w.metadata(k, v);
    }
    w.metadata("checksum", &format!("{sum:016x}"));
    w.to_bytes()
}

/// Writes a pack atomically.
pub fn write(c: &CompiledMap, path: &Path) -> Result<(), MapError> {
    write_atomic(path, &to_bytes(c)).map_err(|source| MapError::Io {
        path: path.display().to_string(),
        source,
    })
}

fn perr(m: impl Into<String>) -> MapError {
    MapError::Pack(m.into())
}

/// Reads and validates a pack.
pub fn open(path: &Path) -> Result<CompiledMap, MapError> {
    let io = |source| MapError::Io {
        path: path.display().to_string(),
        source,
    };
    let len = std::fs::metadata(path).map_err(io)?.len();
    if len > MAX_PACK_BYTES {
        return Err(MapError::TooLarge {
            bytes: len as usize,
            limit: MAX_PACK_BYTES as usize,
        });
    }
    // Read, not mapped: the arrays are copied out after validation anyway, and a read needs no `unsafe`.
    let bytes =
        crate::tensorfile::read_capped(path, MAX_PACK_BYTES).map_err(|source| MapError::Io {
            path: path.display().to_string(),
            source,
        })?;
    check_kind(&bytes, path)?;
    parse(&bytes)
}

/// Validates pack bytes into a compiled map.
pub fn from_bytes(bytes: &[u8]) -> Result<CompiledMap, MapError> {
    check_kind(bytes, Path::new("<memory>"))?;
    parse(bytes)
}

/// Refuses bytes that are recognisably not a pack (a weight file, an OSM file, a checkpoint, JSON, another
/// safetensors file) with a [`MapError::WrongKind`] that names them; unrecognisable bytes go to the pack's own
/// checks.
fn check_kind(bytes: &[u8], path: &Path) -> Result<(), MapError> {
    use crate::filekind::{sniff_bytes, FileKind};
    match sniff_bytes(&bytes[..bytes.len().min(crate::filekind::SNIFF_BYTES)]) {
        FileKind::MapPack | FileKind::Unknown(_) => Ok(()),
        found => Err(MapError::WrongKind {
            path: path.display().to_string(),
            accepts: if found == FileKind::Osm {
                "a map pack (.tgm); compile an OSM map with `trajgraph map compile`, or open it with \
                 `map::open_for_model`, which compiles it in memory"
            } else {
                "a map pack (.tgm, from `trajgraph map compile`)"
            },
            found,
        }),
    }
}

fn parse(bytes: &[u8]) -> Result<CompiledMap, MapError> {
    let f = TensorFile::parse(bytes).map_err(perr)?;
    let meta = f.metadata();
    if meta.get("format").map(String::as_str) != Some(PACK_FORMAT) {
        return Err(perr(format!(
            "format is {:?}, expected {PACK_FORMAT:?}",
            meta.get("format")
        )));
    }
    match meta.get("version").map(String::as_str) {
        Some(PACK_VERSION) => {}
        Some("1") => {
            return Err(perr(format!(
                "version 1 pack: it has no stored anchor table (this build reads version {PACK_VERSION}); \
                 recompile it from the .osm with `trajgraph map compile`"
            )))
        }
        v => {
            return Err(perr(format!(
                "version {v:?}, this build reads {PACK_VERSION}"
            )))
        }
    }
    // Checksum first, over the arrays in file (name) order and the other metadata.
    let names = f.names();
    let mut data = Vec::new();
    for n in &names {
        let (_, b) = f
            .get(n, ElemType::I64, &[None])
            .or_else(|_| f.get(n, ElemType::I64, &[None, None]))
            .or_else(|_| f.get(n, ElemType::F64, &[None]))
            .or_else(|_| f.get(n, ElemType::F64, &[None, None]))
            .map_err(|e| perr(format!("{n}: {e}")))?;
        data.push(b);
    }
    let others: Vec<(&str, &str)> = meta
        .iter()
        .filter(|(k, _)| !matches!(k.as_str(), "format" | "version" | "checksum"))
        .map(|(k, v)| (k.as_str(), v.as_str()))
        .collect();
    let want = meta.get("checksum").ok_or_else(|| perr("no checksum"))?;
    let got = format!("{:016x}", checksum(&data, &others));
    if *want != got {
        return Err(perr(format!(
            "checksum mismatch: stored {want}, computed {got} (file corrupted)"
        )));
    }
    let ints = |name: &str, cols: Option<usize>| -> Result<Vec<i64>, MapError> {
        let shape: Vec<Option<usize>> = match cols {
            None => vec![None],
            Some(c) => vec![None, Some(c)],
        };
        f.i64(name, &shape)
            .map(|(_, v)| v)
            .map_err(|e| perr(format!("{name}: {e}")))
    };
    let floats = |name: &str, cols: Option<usize>| -> Result<Vec<f64>, MapError> {
        let shape: Vec<Option<usize>> = match cols {
            None => vec![None],
            Some(c) => vec![None, Some(c)],
        };
        f.f64(name, &shape)
            .map(|(_, v)| v)
            .map_err(|e| perr(format!("{name}: {e}")))
    };
    let pairs =
        |v: Vec<f64>| -> Vec<[f64; 2]> { v.chunks_exact(2).map(|c| [c[0], c[1]]).collect() };
    let ipairs =
        |v: Vec<i64>| -> Vec<[i64; 2]> { v.chunks_exact(2).map(|c| [c[0], c[1]]).collect() };
    let grid = |key: &str, ptr: Vec<i64>, items: Vec<i64>| -> Result<Grid, MapError> {
        let (x0, y0, cell, nx, ny) = meta
            .get(key)
            .and_then(|s| parse_grid_meta(s))
            .ok_or_else(|| perr(format!("metadata {key} is malformed")))?;
        if !(x0.is_finite() && y0.is_finite() && cell.is_finite() && cell > 0.0)
            || nx == 0
            || ny == 0
            || nx.checked_mul(ny).is_none_or(|c| c + 1 != ptr.len())
        {
            return Err(perr(format!("{key}: inconsistent grid")));
        }
        Ok(Grid {
            x0,
            y0,
            cell,
            nx,
            ny,
            ptr,
            items,
        })
    };
    let origin = match meta.get("origin").map(String::as_str) {
        Some("local") => None,
        Some(s) => {
            let p: Vec<f64> = s.split(',').filter_map(|x| x.parse().ok()).collect();
            match p[..] {
                [a, b] if a.is_finite() && b.is_finite() => Some((a, b)),
                _ => return Err(perr("metadata origin is malformed")),
            }
        }
        None => return Err(perr("no origin")),
    };
    let segment_max_m: f64 = meta
        .get("segment_max_m")
        .and_then(|s| s.parse().ok())
        .filter(|v: &f64| v.is_finite() && *v > 0.0)
        .ok_or_else(|| perr("segment_max_m is malformed"))?;
    let c = CompiledMap {
        origin,
        segment_max_m,
        pool: pairs(floats("pool", Some(2))?),
        point_id: ints("point.id", None)?,
        point_xy: pairs(floats("point.xy", Some(2))?),
        lanelet_id: ints("lanelet.id", None)?,
        lanelet_subtype: ints("lanelet.subtype", None)?,
        lanelet_pass: ints("lanelet.pass", None)?,
        lanelet_left_ls: ints("lanelet.left_ls", None)?,
        lanelet_right_ls: ints("lanelet.right_ls", None)?,
        lanelet_left: ints("lanelet.left", None)?,
        lanelet_right: ints("lanelet.right", None)?,
        lanelet_center: ints("lanelet.center", None)?,
        lanelet_length: floats("lanelet.length", None)?,
        vertex: ipairs(ints("routing.vertex", Some(2))?),
        edge_ptr: ints("routing.edge_ptr", None)?,
        edge: ipairs(ints("routing.edge", Some(2))?),
        edge_cost: floats("routing.edge_cost", None)?,
        segment_ptr: ints("segment.ptr", None)?,
        segment: floats("segment.xy", Some(4))?
            .chunks_exact(4)
            .map(|c| [c[0], c[1], c[2], c[3]])
            .collect(),
        segment_s: pairs(floats("segment.s", Some(2))?),
        segment_lanelet: ints("segment.lanelet", None)?,
        segment_grid: grid(
            "segment_grid",
            ints("segment_grid.ptr", None)?,
            ints("segment_grid.items", None)?,
        )?,
        prim_layers: ints("prim.layers", None)?,
        prim_polygon: ints("prim.polygon", None)?,
        prim_width: floats("prim.width", None)?,
        prim_ptr: ints("prim.ptr", None)?,
        prim_grid: grid(
            "prim_grid",
            ints("prim_grid.ptr", None)?,
            ints("prim_grid.items", None)?,
        )?,
        ls_id: ints("ls.id", None)?,
        ls_kind: ints("ls.kind", None)?,
        ls_dashed: ints("ls.dashed", None)?,
        ls_ptr: ints("ls.ptr", None)?,
        area_id: ints("area.id", None)?,
        area_kind: ints("area.kind", None)?,
        area_ptr: ints("area.ptr", None)?,
        anchors: AnchorTable::default(),
    };
    validate(&c)?;
    let settings = match meta.get("anchor_settings").map(String::as_str) {
        Some("none") => None,
        Some(s) => {
            let v: Vec<f64> = s.split(',').filter_map(|x| x.parse().ok()).collect();
            match v[..] {
                [a, b, n, t] if v.iter().all(|x| x.is_finite()) => Some([a, b, n, t]),
                _ => return Err(perr("metadata anchor_settings is malformed")),
            }
        }
        None => return Err(perr("no anchor_settings")),
    };
    let anchors = read_anchors(
        &c,
        settings,
        [
            ints("anchor.ptr", None)?,
            ints("anchor.path_ptr", None)?,
            ints("anchor.path", None)?,
            ints("anchor.line_ptr", None)?,
        ],
        floats("anchor.line", Some(2))?,
        floats("anchor.seg_s", None)?,
    )?;
    Ok(CompiledMap { anchors, ..c })
}

/// The anchor table from its arrays, every pointer, index and value checked against the (validated) map.
fn read_anchors(
    c: &CompiledMap,
    settings: Option<AnchorSettings>,
    [ptr, path_ptr, path, line_ptr]: [Vec<i64>; 4],
    line: Vec<f64>,
    seg_s: Vec<f64>,
) -> Result<AnchorTable, MapError> {
    let nv = c.vertex.len();
    if settings.is_none() {
        if !ptr.is_empty()
            || path_ptr != [0]
            || !path.is_empty()
            || line_ptr != [0]
            || !seg_s.is_empty()
        {
            return Err(perr("anchor arrays without anchor_settings"));
        }
        return Ok(AnchorTable::default());
    }
    let na = path_ptr
        .len()
        .checked_sub(1)
        .ok_or_else(|| perr("anchor.path_ptr is empty"))?;
    // Pointers from 0, never decreasing, ending at the length of what they index; `strict`: no empty range.
    let ptrs = |name: &str, v: &[i64], end: usize, strict: bool| -> Result<(), MapError> {
        let ok = v.first() == Some(&0)
            && v.last() == Some(&(end as i64))
            && v.windows(2)
                .all(|w| if strict { w[1] > w[0] } else { w[1] >= w[0] });
        if ok {
            Ok(())
        } else {
            Err(perr(format!(
                "{name}: pointers must start at 0, {} and end at {end}",
                if strict { "increase" } else { "never decrease" }
            )))
        }
    };
    if ptr.len() != nv + 1 {
        return Err(perr(format!(
            "anchor.ptr has {} entries, the map has {nv} routing vertices (+1)",
            ptr.len()
        )));
    }
    ptrs("anchor.ptr", &ptr, na, false)?;
    ptrs("anchor.path_ptr", &path_ptr, path.len(), true)?;
    ptrs("anchor.line_ptr", &line_ptr, line.len() / 2, true)?;
    if let Some(i) = path.iter().position(|&v| v < 0 || v as usize >= nv) {
        return Err(perr(format!(
            "anchor.path[{i}] = {} is not a routing vertex (0..{nv})",
            path[i]
        )));
    }
    if line.iter().chain(&seg_s).any(|v| !v.is_finite()) {
        return Err(perr("anchor.line / anchor.seg_s: non-finite value"));
    }
    let mut anchors = Vec::with_capacity(na);
    let mut seg_at = 0usize;
    for a in 0..na {
        let vertices: Vec<u32> = path[path_ptr[a] as usize..path_ptr[a + 1] as usize]
            .iter()
            .map(|&v| v as u32)
            .collect();
        let segs: usize = vertices
            .iter()
            .map(|&v| {
                let l = c.vertex[v as usize][0] as usize;
                (c.segment_ptr[l + 1] - c.segment_ptr[l]) as usize
            })
            .sum();
        let s_of = seg_s
            .get(seg_at..seg_at + segs)
            .ok_or_else(|| perr(format!("anchor.seg_s ends before anchor {a}'s segments")))?;
        seg_at += segs;
        let pts: Vec<[f64; 2]> = line[2 * line_ptr[a] as usize..2 * line_ptr[a + 1] as usize]
            .chunks_exact(2)
            .map(|q| [q[0], q[1]])
            .collect();
        anchors.push(Anchor::with_segment_projections(
            c,
            vertices,
            pts,
            s_of.to_vec(),
        ));
    }
    if seg_at != seg_s.len() {
        return Err(perr(format!(
            "anchor.seg_s has {} values, the anchors' lanelets have {seg_at} segments",
            seg_s.len()
        )));
    }
    Ok(AnchorTable {
        settings,
        ptr: ptr.iter().map(|&v| v as u32).collect(),
        anchors,
    })
}

/// Every index, pointer and code of a compiled map (see the module docs).
pub fn validate(c: &CompiledMap) -> Result<(), MapError> {
    let np = c.pool.len() as i64;
    if c.pool
        .iter()
        .any(|p| !p[0].is_finite() || !p[1].is_finite())
    {
        return Err(perr("pool: non-finite coordinate"));
    }
    let monotone = |name: &str, v: &[i64], len: usize, hi: i64| -> Result<(), MapError> {
        if v.len() != len
            || v.first().is_some_and(|&f| f < 0)
            || v.windows(2).any(|w| w[1] < w[0])
            || v.last().is_some_and(|&l| l > hi)
        {
            return Err(perr(format!(
                "{name}: pointers must have {len} entries, never decrease and stay within 0..={hi}"
            )));
        }
        Ok(())
    };
    let in_range = |name: &str, v: &[i64], hi: usize| -> Result<(), MapError> {
        match v.iter().position(|&x| x < 0 || x as usize >= hi) {
            Some(i) => Err(perr(format!("{name}[{i}] = {} is outside 0..{hi}", v[i]))),
            None => Ok(()),
        }
    };
    if c.point_id.len() != c.point_xy.len()
        || c.point_xy
            .iter()
            .any(|p| !p[0].is_finite() || !p[1].is_finite())
        || c.point_id.windows(2).any(|w| w[1] <= w[0])
    {
        return Err(perr("points: ids must ascend, one finite position each"));
    }
    let nl = c.lanelet_id.len();
    for (name, v) in [
        ("lanelet.subtype", &c.lanelet_subtype),
        ("lanelet.pass", &c.lanelet_pass),
        ("lanelet.left_ls", &c.lanelet_left_ls),
        ("lanelet.right_ls", &c.lanelet_right_ls),
        ("lanelet.right", &c.lanelet_right),
        ("lanelet.center", &c.lanelet_center),
    ] {
        if v.len() != nl {
            return Err(perr(format!(
                "{name}: {} entries for {nl} lanelets",
                v.len()
            )));
        }
    }
    if c.lanelet_length.len() != nl || c.lanelet_length.iter().any(|l| !l.is_finite() || *l < 0.0) {
        return Err(perr(
            "lanelet.length: one finite, non-negative length per lanelet",
        ));
    }
    monotone("lanelet.left", &c.lanelet_left, nl + 1, np)?;
    for i in 0..nl {
        let (l, r, ce, e) = (
            c.lanelet_left[i],
            c.lanelet_right[i],
            c.lanelet_center[i],
            c.lanelet_left[i + 1],
        );
        if !(l <= r && r <= ce && ce <= e) || r - l < 2 || ce - r < 2 {
            return Err(perr(format!(
                "lanelet {}: polylines out of order or bounds with fewer than 2 points",
                c.lanelet_id[i]
            )));
        }
    }
    if c.lanelet_subtype
        .iter()
        .any(|&s| !(0..=SUBTYPE_OTHER).contains(&s))
        || c.lanelet_pass.iter().any(|&p| !(0..64).contains(&p))
    {
        return Err(perr("lanelet subtype or passability code out of range"));
    }
    if c.lanelet_id.windows(2).any(|w| w[1] <= w[0]) {
        return Err(perr("lanelet.id must be strictly ascending"));
    }
    let nv = c.vertex.len();
    for (i, v) in c.vertex.iter().enumerate() {
        if v[0] < 0 || v[0] as usize >= nl || !(0..=1).contains(&v[1]) {
            return Err(perr(format!(
                "routing.vertex[{i}] is not a lanelet direction"
            )));
        }
    }
    monotone("routing.edge_ptr", &c.edge_ptr, nv + 1, c.edge.len() as i64)?;
    if c.edge_ptr.last().copied() != Some(c.edge.len() as i64) || c.edge_cost.len() != c.edge.len()
    {
        return Err(perr("routing edges and costs disagree"));
    }
    for (i, e) in c.edge.iter().enumerate() {
        if e[0] < 0
            || e[0] as usize >= nv
            || relation_from_code(e[1]).is_none()
            || !c.edge_cost[i].is_finite()
            || c.edge_cost[i] < 0.0
        {
            return Err(perr(format!("routing.edge[{i}] is malformed")));
        }
    }
    let ns = c.segment.len();
    monotone("segment.ptr", &c.segment_ptr, nl + 1, ns as i64)?;
    if c.segment_ptr.last().copied() != Some(ns as i64)
        || c.segment_s.len() != ns
        || c.segment_lanelet.len() != ns
    {
        return Err(perr("segment arrays disagree"));
    }
    in_range("segment.lanelet", &c.segment_lanelet, nl)?;
    if c.segment.iter().any(|s| s.iter().any(|v| !v.is_finite()))
        || c.segment_s
            .iter()
            .any(|s| !s[0].is_finite() || !s[1].is_finite())
    {
        return Err(perr("segment: non-finite value"));
    }
    for (name, g, n) in [
        ("segment_grid", &c.segment_grid, ns),
        ("prim_grid", &c.prim_grid, c.prim_layers.len()),
    ] {
        monotone(
            &format!("{name}.ptr"),
            &g.ptr,
            g.nx * g.ny + 1,
            g.items.len() as i64,
        )?;
        in_range(&format!("{name}.items"), &g.items, n)?;
    }
    let nk = c.prim_layers.len();
    if c.prim_polygon.len() != nk
        || c.prim_width.len() != nk
        || c.prim_polygon.iter().any(|&p| !(0..=1).contains(&p))
        || c.prim_width.iter().any(|w| !w.is_finite() || *w < 0.0)
        || c.prim_layers.iter().any(|&l| !(0..1024).contains(&l))
    {
        return Err(perr("raster primitives are malformed"));
    }
    monotone("prim.ptr", &c.prim_ptr, nk + 1, np)?;
    let nls = c.ls_id.len();
    if c.ls_kind.len() != nls
        || c.ls_dashed.len() != nls
        || c.ls_kind
            .iter()
            .any(|&k| !(0..LINE_KINDS.len() as i64).contains(&k))
    {
        return Err(perr("line strings are malformed"));
    }
    monotone("ls.ptr", &c.ls_ptr, nls + 1, np)?;
    if c.area_kind.len() != c.area_id.len()
        || c.area_kind
            .iter()
            .any(|&k| !(0..AREA_KINDS.len() as i64).contains(&k))
    {
        return Err(perr("areas are malformed"));
    }
    monotone("area.ptr", &c.area_ptr, c.area_id.len() + 1, np)?;
    Ok(())
}
