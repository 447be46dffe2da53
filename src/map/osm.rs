//! OSM XML (the Lanelet2 file format) into plain nodes, ways and relations, with every reference checked.

use std::collections::BTreeMap;
use std::fmt;

use super::xml::{Event, Reader, XmlError, XmlLimits};

/// Largest OSM file accepted.
pub const MAX_OSM_BYTES: usize = 256 << 20;

/// Key/value tags in file order.
pub type Tags = Vec<(String, String)>;

/// A node: WGS84 position (and the optional `local_x`/`local_y` tags some maps carry).
#[derive(Clone, Debug, PartialEq)]
pub struct OsmNode {
    pub id: i64,
    pub lat: f64,
    pub lon: f64,
    pub tags: Tags,
}

#[derive(Clone, Debug, PartialEq)]
pub struct OsmWay {
    pub id: i64,
    pub nodes: Vec<i64>,
    pub tags: Tags,
}

/// Member kinds of a relation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MemberKind {
    Node,
    Way,
    Relation,
}

impl MemberKind {
    pub fn name(self) -> &'static str {
        match self {
            MemberKind::Node => "node",
            MemberKind::Way => "way",
            MemberKind::Relation => "relation",
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Member {
    pub kind: MemberKind,
    pub id: i64,
    pub role: String,
}

#[derive(Clone, Debug, PartialEq)]
pub struct OsmRelation {
    pub id: i64,
    pub members: Vec<Member>,
    pub tags: Tags,
}

/// A parsed file, elements in file order, with id indices.
#[derive(Clone, Debug, Default)]
pub struct OsmDoc {
    pub nodes: Vec<OsmNode>,
    pub ways: Vec<OsmWay>,
    pub relations: Vec<OsmRelation>,
    pub node_index: BTreeMap<i64, usize>,
    pub way_index: BTreeMap<i64, usize>,
    pub relation_index: BTreeMap<i64, usize>,
}

/// Why a map file was rejected. Every variant names the element.
#[derive(Debug)]
pub enum MapError {
    /// The file could not be read or written.
    Io {
        path: String,
        source: std::io::Error,
    },
    /// Larger than the limit.
    TooLarge { bytes: usize, limit: usize },
    /// Not UTF-8.
    NotUtf8 { offset: usize },
    /// Malformed XML (or a construct the reader refuses, like a DTD).
    Xml(XmlError),
    /// An element is malformed (`kind` node/way/relation, `problem` says how).
    Element {
        kind: &'static str,
        id: i64,
        problem: String,
    },
    /// Two elements of one kind share an id.
    DuplicateId { kind: &'static str, id: i64 },
    /// An element refers to one that does not exist.
    MissingReference {
        kind: &'static str,
        id: i64,
        ref_kind: &'static str,
        ref_id: i64,
    },
    /// The map is outside what this build handles (coordinates, counts).
    Unsupported { what: String },
    /// A compiled map pack failed validation.
    Pack(String),
    /// The file is not a map: `found` is what its first bytes say it is ([`crate::filekind`]); `accepts`
    /// names what the entry point takes.
    WrongKind {
        path: String,
        found: crate::filekind::FileKind,
        accepts: &'static str,
    },
}

impl fmt::Display for MapError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            MapError::Io { path, source } => write!(f, "{path}: {source}"),
            MapError::TooLarge { bytes, limit } => {
                write!(f, "map file of {bytes} bytes exceeds the limit of {limit}")
            }
            MapError::NotUtf8 { offset } => write!(f, "map file is not UTF-8 (byte {offset})"),
            MapError::Xml(e) => write!(f, "{e}"),
            MapError::Element { kind, id, problem } => write!(f, "{kind} {id}: {problem}"),
            MapError::DuplicateId { kind, id } => write!(f, "{kind} {id} appears twice"),
            MapError::MissingReference {
                kind,
                id,
                ref_kind,
                ref_id,
            } => {
                write!(
                    f,
                    "{kind} {id} refers to {ref_kind} {ref_id}, which does not exist"
                )
            }
            MapError::Unsupported { what } => write!(f, "{what}"),
            MapError::Pack(m) => write!(f, "map pack: {m}"),
            MapError::WrongKind {
                path,
                found,
                accepts,
            } => write!(
                f,
                "{path}: expected {accepts}; this is {found}{}",
                found.map_hint()
            ),
        }
    }
}

impl std::error::Error for MapError {}

impl From<XmlError> for MapError {
    fn from(e: XmlError) -> Self {
        MapError::Xml(e)
    }
}

fn attr<'s>(attrs: &'s [(&str, String)], key: &str) -> Option<&'s str> {
    attrs
        .iter()
        .find(|(k, _)| *k == key)
        .map(|(_, v)| v.as_str())
}

fn elem_err(kind: &'static str, id: i64, problem: impl Into<String>) -> MapError {
    MapError::Element {
        kind,
        id,
        problem: problem.into(),
    }
}

fn parse_id(kind: &'static str, attrs: &[(&str, String)], line: usize) -> Result<i64, MapError> {
    let raw = attr(attrs, "id").ok_or_else(|| MapError::Unsupported {
        what: format!("{kind} on line {line} has no id"),
    })?;
    raw.parse::<i64>().map_err(|_| MapError::Unsupported {
        what: format!("{kind} on line {line}: id {raw:?} is not an integer"),
    })
}

fn deleted(attrs: &[(&str, String)]) -> bool {
    attr(attrs, "action") == Some("delete") || attr(attrs, "visible") == Some("false")
}

impl OsmDoc {
    /// Parses OSM XML bytes.
    pub fn parse(bytes: &[u8]) -> Result<OsmDoc, MapError> {
        if bytes.len() > MAX_OSM_BYTES {
            return Err(MapError::TooLarge {
                bytes: bytes.len(),
                limit: MAX_OSM_BYTES,
            });
        }
        let text = std::str::from_utf8(bytes).map_err(|e| MapError::NotUtf8 {
            offset: e.valid_up_to(),
        })?;
        let mut r = Reader::new(text, XmlLimits::default());
        let mut doc = OsmDoc::default();
        match r.next()? {
            Event::Start {
                name: "osm", empty, ..
            } => {
                if empty {
                    return Ok(doc);
                }
            }
            Event::Start { name, .. } => {
                return Err(MapError::Unsupported {
                    what: format!("root element is <{name}>, expected <osm>"),
                })
            }
            _ => {
                return Err(MapError::Unsupported {
                    what: "no <osm> root element".into(),
                })
            }
        }
        // The element being filled and whether it is skipped (deleted in the editor).
        enum Open {
            None,
            Node(OsmNode, bool),
            Way(OsmWay, bool),
            Relation(OsmRelation, bool),
            Other,
        }
        let mut open = Open::None;
        let mut depth = 1usize;
        loop {
            match r.next()? {
                Event::Eof => break,
                Event::End { name } => {
                    depth -= 1;
                    if depth == 0 {
                        if name != "osm" {
                            return Err(MapError::Unsupported {
                                what: format!("unexpected </{name}>"),
                            });
                        }
                        continue;
                    }
                    if depth == 1 {
                        match std::mem::replace(&mut open, Open::None) {
                            Open::Node(n, false) => doc.push_node(n)?,
                            Open::Way(w, false) => doc.push_way(w)?,
                            Open::Relation(rel, false) => doc.push_relation(rel)?,
                            _ => {}
                        }
                    }
                }
                Event::Start { name, attrs, empty } => {
                    let line = r.line();
                    if depth == 1 {
                        let skip = deleted(&attrs);
                        open = match name {
                            "node" => {
                                let id = parse_id("node", &attrs, line)?;
                                let coord = |k: &str| -> Result<f64, MapError> {
                                    let v = attr(&attrs, k)
                                        .ok_or_else(|| elem_err("node", id, format!("no {k}")))?;
                                    v.trim()
                                        .parse::<f64>()
                                        .ok()
                                        .filter(|x| x.is_finite())
                                        .ok_or_else(|| {
                                            elem_err(
                                                "node",
                                                id,
                                                format!("{k} {v:?} is not a finite number"),
                                            )
                                        })
                                };
                                let (lat, lon) = (coord("lat")?, coord("lon")?);
                                if !(-90.0..=90.0).contains(&lat)
                                    || !(-180.0..=180.0).contains(&lon)
                                {
                                    return Err(elem_err(
                                        "node",
                                        id,
                                        format!("position ({lat:?}, {lon:?}) is not on Earth"),
                                    ));
                                }
                                Open::Node(
                                    OsmNode {
                                        id,
                                        lat,
                                        lon,
                                        tags: Vec::new(),
                                    },
                                    skip,
                                )
                            }
                            "way" => Open::Way(
                                OsmWay {
                                    id: parse_id("way", &attrs, line)?,
                                    nodes: Vec::new(),
                                    tags: Vec::new(),
                                },
                                skip,
                            ),
                            "relation" => Open::Relation(
                                OsmRelation {
                                    id: parse_id("relation", &attrs, line)?,
                                    members: Vec::new(),
                                    tags: Vec::new(),
                                },
                                skip,
                            ),
                            _ => Open::Other,
                        };
                        if empty {
                            match std::mem::replace(&mut open, Open::None) {
                                Open::Node(n, false) => doc.push_node(n)?,
                                Open::Way(w, false) => doc.push_way(w)?,
                                Open::Relation(rel, false) => doc.push_relation(rel)?,
                                _ => {}
                            }
                        } else {
                            depth += 1;
                        }
                    } else {
                        if !empty {
                            depth += 1;
                        }
                        let tag = || -> Result<(String, String), MapError> {
                            let k = attr(&attrs, "k").ok_or_else(|| MapError::Unsupported {
                                what: format!("<tag> without k on line {line}"),
                            })?;
                            let v = attr(&attrs, "v").ok_or_else(|| MapError::Unsupported {
                                what: format!("<tag> without v on line {line}"),
                            })?;
                            Ok((k.to_string(), v.to_string()))
                        };
                        match (&mut open, name) {
                            (Open::Node(n, _), "tag") => n.tags.push(tag()?),
                            (Open::Way(w, _), "tag") => w.tags.push(tag()?),
                            (Open::Relation(rel, _), "tag") => rel.tags.push(tag()?),
                            (Open::Way(w, _), "nd") => {
                                let r = attr(&attrs, "ref")
                                    .and_then(|v| v.parse::<i64>().ok())
                                    .ok_or_else(|| {
                                        elem_err(
                                            "way",
                                            w.id,
                                            format!("<nd> without an integer ref on line {line}"),
                                        )
                                    })?;
                                w.nodes.push(r);
                            }
                            (Open::Relation(rel, _), "member") => {
                                let kind = match attr(&attrs, "type") {
                                    Some("node") => MemberKind::Node,
                                    Some("way") => MemberKind::Way,
                                    Some("relation") => MemberKind::Relation,
                                    Some(other) => return Err(elem_err("relation", rel.id, format!("unknown member type {other:?} on line {line} (node, way or relation)"))),
                                    None => return Err(elem_err("relation", rel.id, format!("member without a type on line {line}"))),
                                };
                                let id = attr(&attrs, "ref")
                                    .and_then(|v| v.parse::<i64>().ok())
                                    .ok_or_else(|| {
                                        elem_err(
                                            "relation",
                                            rel.id,
                                            format!("member without an integer ref on line {line}"),
                                        )
                                    })?;
                                rel.members.push(Member {
                                    kind,
                                    id,
                                    role: attr(&attrs, "role").unwrap_or("").to_string(),
                                });
                            }
                            _ => {}
                        }
                    }
                }
            }
        }
        doc.check_references()?;
        Ok(doc)
    }

    fn push_node(&mut self, n: OsmNode) -> Result<(), MapError> {
        if self.node_index.insert(n.id, self.nodes.len()).is_some() {
            return Err(MapError::DuplicateId {
                kind: "node",
                id: n.id,
            });
        }
        self.nodes.push(n);
        Ok(())
    }

    fn push_way(&mut self, w: OsmWay) -> Result<(), MapError> {
        if self.way_index.insert(w.id, self.ways.len()).is_some() {
            return Err(MapError::DuplicateId {
                kind: "way",
                id: w.id,
            });
        }
        self.ways.push(w);
        Ok(())
    }

    fn push_relation(&mut self, r: OsmRelation) -> Result<(), MapError> {
        if self
            .relation_index
            .insert(r.id, self.relations.len())
            .is_some()
        {
            return Err(MapError::DuplicateId {
                kind: "relation",
                id: r.id,
            });
        }
        self.relations.push(r);
        Ok(())
    }

    fn check_references(&self) -> Result<(), MapError> {
        for w in &self.ways {
            for &n in &w.nodes {
                if !self.node_index.contains_key(&n) {
                    return Err(MapError::MissingReference {
                        kind: "way",
                        id: w.id,
                        ref_kind: "node",
                        ref_id: n,
                    });
                }
            }
        }
        for r in &self.relations {
            for m in &r.members {
                let ok = match m.kind {
                    MemberKind::Node => self.node_index.contains_key(&m.id),
                    MemberKind::Way => self.way_index.contains_key(&m.id),
                    MemberKind::Relation => self.relation_index.contains_key(&m.id),
                };
                if !ok {
                    return Err(MapError::MissingReference {
                        kind: "relation",
                        id: r.id,
                        ref_kind: m.kind.name(),
                        ref_id: m.id,
                    });
                }
            }
        }
        Ok(())
    }

    pub fn node(&self, id: i64) -> &OsmNode {
        &self.nodes[self.node_index[&id]]
    }

    pub fn way(&self, id: i64) -> &OsmWay {
        &self.ways[self.way_index[&id]]
    }
}

/// The value of tag `k`.
pub fn tag<'t>(tags: &'t Tags, k: &str) -> Option<&'t str> {
    tags.iter()
        .find(|(key, _)| key == k)
        .map(|(_, v)| v.as_str())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_elements_and_checks_references() {
        let doc = br#"<?xml version='1.0'?><osm version='0.6'>
            <node id='1' lat='49.0' lon='8.4'><tag k='ele' v='1'/></node>
            <node id='2' lat='49.001' lon='8.4' action='delete'/>
            <node id='3' lat='49.002' lon='8.4'/>
            <way id='10'><nd ref='1'/><nd ref='3'/><tag k='type' v='line_thin'/></way>
            <relation id='20'><member type='way' ref='10' role='left'/><tag k='type' v='lanelet'/></relation>
        </osm>"#;
        let d = OsmDoc::parse(doc).unwrap();
        assert_eq!(d.nodes.len(), 2);
        assert_eq!(d.way(10).nodes, vec![1, 3]);
        assert_eq!(tag(&d.relations[0].tags, "type"), Some("lanelet"));
        let bad = br#"<osm><node id='1' lat='1' lon='1'/><way id='5'><nd ref='2'/></way></osm>"#;
        match OsmDoc::parse(bad).unwrap_err() {
            MapError::MissingReference {
                kind: "way",
                id: 5,
                ref_kind: "node",
                ref_id: 2,
            } => {}
            e => panic!("{e}"),
        }
        let dup = br#"<osm><node id='1' lat='1' lon='1'/><node id='1' lat='1' lon='1'/></osm>"#;
        assert!(matches!(
            OsmDoc::parse(dup).unwrap_err(),
            MapError::DuplicateId {
                kind: "node",
                id: 1
            }
        ));
        let far = br#"<osm><node id='7' lat='91' lon='1'/></osm>"#;
        assert!(OsmDoc::parse(far)
            .unwrap_err()
            .to_string()
            .contains("node 7"));
    }
}
