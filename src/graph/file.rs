//! The graph interchange file (docs/graph-format.md): reading with full validation, and canonical writing.
//!
//! The checks are those of the reference's `validate_graph`, so a file one side accepts the other accepts too.

use std::fmt;
use std::path::Path;

use trajgraph_core::config::{ModelConfig, NODE_FEATURE_DIM};
use trajgraph_core::schema::{NodeType, Relation};

use crate::tensorfile::{write_atomic, TensorFile, TensorFileWriter, TensorProblem};

/// `format` metadata value of graph files.
pub const GRAPH_FORMAT: &str = "trajgraph.graph";
/// Graph format version this build reads and writes.
pub const GRAPH_VERSION: &str = "1";

/// Largest graph file read (a capacity-sized scene, 128 agents and 6,000 segments, is about 30 MB).
pub const MAX_GRAPH_BYTES: u64 = 1 << 30;

/// Why a graph file was rejected. Every variant names the tensor at fault.
#[derive(Debug)]
pub enum GraphFileError {
    /// The file could not be read or written.
    Io {
        path: String,
        source: std::io::Error,
    },
    /// Not a valid safetensors container (bad header, offsets, trailing bytes, ...).
    Container(String),
    /// The metadata does not mark a graph file of a version this build reads.
    Metadata {
        key: &'static str,
        found: Option<String>,
        expected: &'static str,
    },
    /// A tensor is missing or has the wrong dtype, shape or a non-finite value.
    Tensor {
        name: String,
        problem: TensorProblem,
    },
    /// Agent nodes are not agent-major with a contiguous history down to tau = 0.
    NodeOrder {
        name: String,
        index: usize,
        detail: String,
    },
    /// An edge refers to a node that does not exist.
    EdgeOutOfRange {
        name: String,
        row: usize,
        edge: usize,
        node: i64,
        count: usize,
    },
    /// The anchor polyline offsets are malformed.
    AnchorPtr { detail: String },
    /// A value outside its documented set (masks must be 0 or 1).
    BadValue {
        name: String,
        index: usize,
        detail: String,
    },
    /// Tensors the configuration does not define (for example SSG edges given to an HG model).
    Unknown { names: Vec<String> },
    /// A count that does not fit the engine's 32-bit indices.
    TooLarge { name: String, count: usize },
}

impl fmt::Display for GraphFileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            GraphFileError::Io { path, source } => write!(f, "{path}: {source}"),
            GraphFileError::Container(m) => write!(f, "not a valid safetensors file: {m}"),
            GraphFileError::Metadata {
                key,
                found,
                expected,
            } => {
                write!(f, "metadata {key} is {found:?}, expected {expected:?}")
            }
            GraphFileError::Tensor { name, problem } => write!(f, "{name}: {problem}"),
            GraphFileError::NodeOrder {
                name,
                index,
                detail,
            } => write!(f, "{name}[{index}]: {detail}"),
            GraphFileError::EdgeOutOfRange {
                name,
                row,
                edge,
                node,
                count,
            } => {
                write!(
                    f,
                    "{name}[{row}, {edge}]: node {node} is outside 0..{count}"
                )
            }
            GraphFileError::AnchorPtr { detail } => write!(f, "rb.anchor_ptr: {detail}"),
            GraphFileError::BadValue {
                name,
                index,
                detail,
            } => write!(f, "{name}[{index}]: {detail}"),
            GraphFileError::Unknown { names } => {
                write!(f, "unknown tensor(s) {}", names.join(", "))
            }
            GraphFileError::TooLarge { name, count } => {
                write!(f, "{name}: {count} elements exceed the 32-bit index range")
            }
        }
    }
}

impl std::error::Error for GraphFileError {}

/// The nodes of one agent type.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct AgentNodes {
    /// `[x, y, vx, vy]` per node, scene frame, agent-major and tau descending.
    pub x: Vec<[f32; NODE_FEATURE_DIM]>,
    /// Steps before now (0 = now) per node.
    pub tau: Vec<u32>,
    /// Agent index per node.
    pub agent: Vec<u32>,
    /// Node index of each agent's tau = 0 node.
    pub cur: Vec<u32>,
    /// External track id per agent.
    pub track_id: Vec<i64>,
    /// Bit-packed map patches `[node][channel][row][px/8]`, most significant bit first (MA variant).
    pub patches: Option<Vec<u8>>,
    /// Ground-truth future positions `[agent][step] -> [x, y]`, and the mask of valid steps.
    pub gt: Option<(Vec<[f32; 2]>, Vec<u8>)>,
}

impl AgentNodes {
    pub fn num_nodes(&self) -> usize {
        self.x.len()
    }

    pub fn num_agents(&self) -> usize {
        self.cur.len()
    }
}

/// The edges of one relation, in file order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EdgeList {
    pub src: Vec<u32>,
    pub dst: Vec<u32>,
    /// Raw features, `len() * dim` values.
    pub attr: Vec<f32>,
    pub dim: usize,
}

impl EdgeList {
    pub fn len(&self) -> usize {
        self.src.len()
    }

    pub fn is_empty(&self) -> bool {
        self.src.is_empty()
    }
}

/// Anchor data of the rb agents (AP variant).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Anchors {
    /// `[agent][k]`: 1 if agent has anchor k.
    pub mask: Vec<u8>,
    /// Polyline of `(agent, k)` is `xy[ptr[a*K+k]..ptr[a*K+k+1]]`.
    pub ptr: Vec<u32>,
    /// Anchor polyline points, scene frame.
    pub xy: Vec<[f32; 2]>,
}

/// One scene's heterogeneous graph, owned.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Graph {
    pub rb: AgentNodes,
    pub nrb: AgentNodes,
    /// `[x, y, dx, dy]` per map segment.
    pub m: Vec<[f32; NODE_FEATURE_DIM]>,
    /// One list per relation, in the configuration's canonical order.
    pub edges: Vec<EdgeList>,
    pub anchors: Option<Anchors>,
    /// Scene origin in the map frame (global = scene + origin).
    pub origin: Option<[f64; 2]>,
    /// File metadata other than `format` and `version`.
    pub metadata: std::collections::BTreeMap<String, String>,
}

fn t_err(name: &str) -> impl FnOnce(TensorProblem) -> GraphFileError + '_ {
    move |problem| GraphFileError::Tensor {
        name: name.to_string(),
        problem,
    }
}

fn to_u32(name: &str, v: &[i64], bound: usize, row: usize) -> Result<Vec<u32>, GraphFileError> {
    v.iter()
        .enumerate()
        .map(|(i, &x)| {
            if x < 0 || x as u64 >= bound as u64 {
                Err(GraphFileError::EdgeOutOfRange {
                    name: name.to_string(),
                    row,
                    edge: i,
                    node: x,
                    count: bound,
                })
            } else {
                Ok(x as u32)
            }
        })
        .collect()
}

fn check_u32(name: &str, count: usize) -> Result<(), GraphFileError> {
    if count > u32::MAX as usize {
        return Err(GraphFileError::TooLarge {
            name: name.to_string(),
            count,
        });
    }
    Ok(())
}

/// Names of a relation's tensors.
pub fn edge_tensor_names(r: &Relation) -> (String, String) {
    let key = r.key();
    (format!("edge.{key}.index"), format!("edge.{key}.attr"))
}

impl Graph {
    pub fn agents(&self, t: NodeType) -> &AgentNodes {
        match t {
            NodeType::Rb => &self.rb,
            NodeType::Nrb => &self.nrb,
            NodeType::M => panic!("map nodes are not agents"),
        }
    }

    pub fn num_nodes(&self, t: NodeType) -> usize {
        match t {
            NodeType::Rb => self.rb.num_nodes(),
            NodeType::Nrb => self.nrb.num_nodes(),
            NodeType::M => self.m.len(),
        }
    }

    /// Reads and validates a graph file.
    pub fn read(path: &Path, cfg: &ModelConfig) -> Result<Graph, GraphFileError> {
        let bytes = crate::tensorfile::read_capped(path, MAX_GRAPH_BYTES).map_err(|source| {
            GraphFileError::Io {
                path: path.display().to_string(),
                source,
            }
        })?;
        Self::from_bytes(&bytes, cfg)
    }

    /// Parses and validates a graph file held in memory.
    pub fn from_bytes(bytes: &[u8], cfg: &ModelConfig) -> Result<Graph, GraphFileError> {
        let f = TensorFile::parse(bytes).map_err(GraphFileError::Container)?;
        let meta = f.metadata();
        for (key, expected) in [("format", GRAPH_FORMAT), ("version", GRAPH_VERSION)] {
            if meta.get(key).map(String::as_str) != Some(expected) {
                return Err(GraphFileError::Metadata {
                    key,
                    found: meta.get(key).cloned(),
                    expected,
                });
            }
        }
        let mut known: Vec<String> = Vec::new();
        let mut g = Graph {
            metadata: meta
                .iter()
                .filter(|(k, _)| *k != "format" && *k != "version")
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect(),
            ..Graph::default()
        };
        for t in NodeType::AGENTS {
            let nodes = read_agents(&f, t, cfg, &mut known)?;
            match t {
                NodeType::Rb => g.rb = nodes,
                _ => g.nrb = nodes,
            }
        }
        let name = "m.x".to_string();
        let (shape, xm) = f
            .f32(&name, &[None, Some(NODE_FEATURE_DIM)])
            .map_err(t_err(&name))?;
        check_u32(&name, shape[0])?;
        g.m = xm
            .chunks_exact(NODE_FEATURE_DIM)
            .map(|c| [c[0], c[1], c[2], c[3]])
            .collect();
        known.push(name);

        for r in cfg.relations() {
            let (iname, aname) = edge_tensor_names(&r);
            let (shape, idx) = f.i64(&iname, &[Some(2), None]).map_err(t_err(&iname))?;
            let e = shape[1];
            check_u32(&iname, e)?;
            let (_, attr) = f
                .f32(&aname, &[Some(e), Some(r.edge_dim())])
                .map_err(t_err(&aname))?;
            let src = to_u32(&iname, &idx[..e], g.num_nodes(r.src), 0)?;
            let dst = to_u32(&iname, &idx[e..], g.num_nodes(r.dst), 1)?;
            g.edges.push(EdgeList {
                src,
                dst,
                attr,
                dim: r.edge_dim(),
            });
            known.push(iname);
            known.push(aname);
        }

        if cfg.anchors {
            let na = g.rb.num_agents();
            let k = cfg.num_modes as usize;
            let (_, mask) = f
                .u8("rb.anchor_mask", &[Some(na), Some(k)])
                .map_err(t_err("rb.anchor_mask"))?;
            if let Some(i) = mask.iter().position(|&m| m > 1) {
                return Err(GraphFileError::BadValue {
                    name: "rb.anchor_mask".into(),
                    index: i,
                    detail: "must be 0 or 1".into(),
                });
            }
            let (_, ptr) = f
                .i64("rb.anchor_ptr", &[Some(na * k + 1)])
                .map_err(t_err("rb.anchor_ptr"))?;
            let (shape, xy) = f
                .f32("rb.anchor_xy", &[None, Some(2)])
                .map_err(t_err("rb.anchor_xy"))?;
            let n_pts = shape[0];
            check_u32("rb.anchor_xy", n_pts)?;
            if ptr[0] != 0
                || ptr.windows(2).any(|w| w[1] < w[0])
                || ptr[ptr.len() - 1] != n_pts as i64
            {
                return Err(GraphFileError::AnchorPtr {
                    detail: format!("must start at 0, never decrease and end at {n_pts}"),
                });
            }
            g.anchors = Some(Anchors {
                mask,
                ptr: ptr.iter().map(|&p| p as u32).collect(),
                xy: xy.chunks_exact(2).map(|c| [c[0], c[1]]).collect(),
            });
            known.extend(["rb.anchor_mask", "rb.anchor_ptr", "rb.anchor_xy"].map(String::from));
        }
        if f.contains("scene.origin") {
            let (_, o) = f
                .f64("scene.origin", &[Some(2)])
                .map_err(t_err("scene.origin"))?;
            g.origin = Some([o[0], o[1]]);
            known.push("scene.origin".into());
        }
        let unknown: Vec<String> = f
            .names()
            .into_iter()
            .filter(|n| !known.contains(n))
            .collect();
        if !unknown.is_empty() {
            return Err(GraphFileError::Unknown { names: unknown });
        }
        Ok(g)
    }

    /// The file bytes in the canonical layout (identical to the reference writer's output).
    pub fn to_bytes(&self, cfg: &ModelConfig) -> Vec<u8> {
        let mut w = TensorFileWriter::new();
        w.metadata("format", GRAPH_FORMAT)
            .metadata("version", GRAPH_VERSION);
        for (k, v) in &self.metadata {
            w.metadata(k, v);
        }
        for t in NodeType::AGENTS {
            let a = self.agents(t);
            let p = t.name();
            w.f32(
                &format!("{p}.x"),
                &[a.num_nodes(), NODE_FEATURE_DIM],
                a.x.as_flattened(),
            );
            w.i64(
                &format!("{p}.tau"),
                &[a.num_nodes()],
                a.tau.iter().map(|&v| i64::from(v)),
            );
            w.i64(
                &format!("{p}.agent"),
                &[a.num_nodes()],
                a.agent.iter().map(|&v| i64::from(v)),
            );
            w.i64(
                &format!("{p}.cur"),
                &[a.num_agents()],
                a.cur.iter().map(|&v| i64::from(v)),
            );
            w.i64(
                &format!("{p}.track_id"),
                &[a.num_agents()],
                a.track_id.iter().copied(),
            );
            if let Some(bits) = &a.patches {
                let px = cfg.map_encoder.patch_px as usize;
                w.u8(
                    &format!("{p}.patch"),
                    &[a.num_nodes(), cfg.map_encoder.channels as usize, px, px / 8],
                    bits,
                );
            }
            if let Some((xy, mask)) = &a.gt {
                let f = cfg.future_steps as usize;
                w.f32(
                    &format!("{p}.gt_xy"),
                    &[a.num_agents(), f, 2],
                    xy.as_flattened(),
                );
                w.u8(&format!("{p}.gt_mask"), &[a.num_agents(), f], mask);
            }
        }
        w.f32(
            "m.x",
            &[self.m.len(), NODE_FEATURE_DIM],
            self.m.as_flattened(),
        );
        for (r, e) in cfg.relations().zip(&self.edges) {
            let (iname, aname) = edge_tensor_names(&r);
            let idx = e.src.iter().chain(&e.dst).map(|&v| i64::from(v));
            w.i64(&iname, &[2, e.len()], idx);
            w.f32(&aname, &[e.len(), e.dim], &e.attr);
        }
        if let Some(a) = &self.anchors {
            let k = cfg.num_modes as usize;
            w.u8("rb.anchor_mask", &[self.rb.num_agents(), k], &a.mask);
            w.i64(
                "rb.anchor_ptr",
                &[a.ptr.len()],
                a.ptr.iter().map(|&v| i64::from(v)),
            );
            w.f32("rb.anchor_xy", &[a.xy.len(), 2], a.xy.as_flattened());
        }
        if let Some(o) = self.origin {
            w.f64("scene.origin", &[2], &o);
        }
        w.to_bytes()
    }

    /// Writes the graph to `path` atomically (temporary file + rename).
    pub fn write(&self, path: &Path, cfg: &ModelConfig) -> Result<(), GraphFileError> {
        write_atomic(path, &self.to_bytes(cfg)).map_err(|source| GraphFileError::Io {
            path: path.display().to_string(),
            source,
        })
    }
}

fn read_agents(
    f: &TensorFile<'_>,
    t: NodeType,
    cfg: &ModelConfig,
    known: &mut Vec<String>,
) -> Result<AgentNodes, GraphFileError> {
    let p = t.name();
    let names = ["x", "tau", "agent", "cur", "track_id"].map(|s| format!("{p}.{s}"));
    let (shape, x) = f
        .f32(&names[0], &[None, Some(NODE_FEATURE_DIM)])
        .map_err(t_err(&names[0]))?;
    let n = shape[0];
    check_u32(&names[0], n)?;
    let (_, tau) = f.i64(&names[1], &[Some(n)]).map_err(t_err(&names[1]))?;
    let (_, agent) = f.i64(&names[2], &[Some(n)]).map_err(t_err(&names[2]))?;
    let (shape, cur) = f.i64(&names[3], &[None]).map_err(t_err(&names[3]))?;
    let na = shape[0];
    let (_, track_id) = f.i64(&names[4], &[Some(na)]).map_err(t_err(&names[4]))?;
    known.extend(names.iter().cloned());

    // Node order: agent-major, agents numbered 0.., each agent's history tau = steps-1 .. 0 without gaps.
    let hist = i64::from(cfg.history_steps);
    let (mut i, mut expect_agent) = (0usize, 0i64);
    while i < n {
        if agent[i] != expect_agent {
            return Err(GraphFileError::NodeOrder {
                name: names[2].clone(),
                index: i,
                detail: format!("agent {}, expected {expect_agent} (nodes are agent-major, agents numbered in order)", agent[i]),
            });
        }
        let first = tau[i];
        if !(0..hist).contains(&first) {
            return Err(GraphFileError::NodeOrder {
                name: names[1].clone(),
                index: i,
                detail: format!("{first} is outside 0..{}", hist - 1),
            });
        }
        let steps = (first + 1) as usize;
        for s in 0..steps {
            let j = i + s;
            if j >= n || agent[j] != expect_agent || tau[j] != first - s as i64 {
                return Err(GraphFileError::NodeOrder {
                    name: names[1].clone(),
                    index: j.min(n - 1),
                    detail: format!(
                        "agent {expect_agent}'s history must run tau {first}..0 without gaps"
                    ),
                });
            }
        }
        let a = expect_agent as usize;
        if a >= na || cur[a] != (i + steps - 1) as i64 {
            return Err(GraphFileError::NodeOrder {
                name: names[3].clone(),
                index: a.min(na.saturating_sub(1)),
                detail: format!("agent {a}'s tau 0 node is {}", i + steps - 1),
            });
        }
        i += steps;
        expect_agent += 1;
    }
    if expect_agent as usize != na {
        return Err(GraphFileError::NodeOrder {
            name: names[3].clone(),
            index: 0,
            detail: format!("{na} agents listed, nodes describe {expect_agent}"),
        });
    }
    let mut nodes = AgentNodes {
        x: x.chunks_exact(NODE_FEATURE_DIM)
            .map(|c| [c[0], c[1], c[2], c[3]])
            .collect(),
        tau: tau.iter().map(|&v| v as u32).collect(),
        agent: agent.iter().map(|&v| v as u32).collect(),
        cur: cur.iter().map(|&v| v as u32).collect(),
        track_id,
        patches: None,
        gt: None,
    };
    if cfg.map_ae {
        let name = format!("{p}.patch");
        let px = cfg.map_encoder.patch_px as usize;
        let shape = [
            Some(n),
            Some(cfg.map_encoder.channels as usize),
            Some(px),
            Some(px / 8),
        ];
        nodes.patches = Some(f.u8(&name, &shape).map_err(t_err(&name))?.1);
        known.push(name);
    }
    let (xy_name, mask_name) = (format!("{p}.gt_xy"), format!("{p}.gt_mask"));
    match (f.contains(&xy_name), f.contains(&mask_name)) {
        (false, false) => {}
        (true, true) => {
            let fs = cfg.future_steps as usize;
            let (_, xy) = f
                .f32(&xy_name, &[Some(na), Some(fs), Some(2)])
                .map_err(t_err(&xy_name))?;
            let (_, mask) = f
                .u8(&mask_name, &[Some(na), Some(fs)])
                .map_err(t_err(&mask_name))?;
            nodes.gt = Some((xy.chunks_exact(2).map(|c| [c[0], c[1]]).collect(), mask));
            known.push(xy_name);
            known.push(mask_name);
        }
        _ => {
            return Err(GraphFileError::BadValue {
                name: xy_name,
                index: 0,
                detail: format!("{p}.gt_xy and {p}.gt_mask must be given together"),
            })
        }
    }
    Ok(nodes)
}
