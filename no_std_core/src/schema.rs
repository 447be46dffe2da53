//! The relation schema a configuration implies: node types, relations, their operators and stages.
//!
//! Relations have one canonical order, shared by graph files, weight files, the reference and the engine:
//!
//! | range | relations | op |
//! |---|---|---|
//! | 0..4 | rb suc, rb pre, nrb suc, nrb pre | eGCN |
//! | 4..8 | social (ssg or social) rb->rb, rb->nrb, nrb->rb, nrb->nrb | GATv2 |
//! | 8..8+2D+2 | m suc1..sucD, pre1..preD, left, right | eGCN |
//! | next 4 | rb drives_on m, nrb drives_on m, m traffic_info rb, m traffic_info nrb | GATv2 |
//! | next 2 | rb merge rb, nrb merge nrb | GATv2 |
//! | next K (anchors only) | m anchor0..anchorK-1 rb | GATv2 |
//!
//! Every stage is a contiguous range of this order: agent = temporal + social, map = the map relations,
//! fusion = agent + map + agent-map, merge = the two merge relations.

use core::fmt;
use core::ops::Range;

use crate::config::{ModelConfig, Social, GEOM_EDGE_DIM};

/// Node types of the heterogeneous graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum NodeType {
    /// Road-bound agent state at one history step.
    Rb,
    /// Non-road-bound agent state at one history step.
    Nrb,
    /// Map segment (centre-line piece).
    M,
}

impl NodeType {
    pub const ALL: [NodeType; 3] = [NodeType::Rb, NodeType::Nrb, NodeType::M];
    pub const AGENTS: [NodeType; 2] = [NodeType::Rb, NodeType::Nrb];

    /// Name used in files: `rb`, `nrb`, `m`.
    pub fn name(self) -> &'static str {
        match self {
            NodeType::Rb => "rb",
            NodeType::Nrb => "nrb",
            NodeType::M => "m",
        }
    }

    /// Position in [`NodeType::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }
}

/// The graph operator of a relation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Op {
    /// Edge-enhanced graph convolution (docs/model.md 4.3).
    Egcn,
    /// GATv2 with PyG semantics (docs/model.md 4.4).
    Gatv2,
}

/// What a relation means.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RelKind {
    /// Agent node (a, tau) -> (a, tau - 1).
    Suc,
    /// Agent node (a, tau - 1) -> (a, tau).
    Pre,
    /// Between agents of the same step; `ssg` selects the SSG (5-dim features) over full connection.
    Social { ssg: bool },
    /// Segment -> its i-th successor (1-based).
    MapSuc(u8),
    /// Segment -> its i-th predecessor (1-based).
    MapPre(u8),
    /// Segment -> nearest segment of the left neighbour lanelet.
    Left,
    /// Segment -> nearest segment of the right neighbour lanelet.
    Right,
    /// Agent node -> segments it is on.
    DrivesOn,
    /// Segments -> agent node.
    TrafficInfo,
    /// Every node of an agent -> its tau = 0 node.
    Merge,
    /// Segments of anchor path k -> the rb agent's tau = 0 node.
    Anchor(u8),
}

/// One relation `(src, kind, dst)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Relation {
    pub src: NodeType,
    pub kind: RelKind,
    pub dst: NodeType,
}

impl Relation {
    /// The operator that runs over this relation.
    pub fn op(&self) -> Op {
        match self.kind {
            RelKind::Suc
            | RelKind::Pre
            | RelKind::MapSuc(_)
            | RelKind::MapPre(_)
            | RelKind::Left
            | RelKind::Right => Op::Egcn,
            _ => Op::Gatv2,
        }
    }

    /// Raw edge-feature width.
    pub fn edge_dim(&self) -> usize {
        match self.kind {
            RelKind::Social { ssg: true } => crate::config::SSG_EDGE_DIM,
            _ => GEOM_EDGE_DIM,
        }
    }

    /// The `src__rel__dst` key used in graph files and state dicts.
    pub fn key(&self) -> RelationKey {
        RelationKey(*self)
    }
}

/// Displays a relation as its file key, e.g. `m__suc3__m`.
#[derive(Clone, Copy, Debug)]
pub struct RelationKey(Relation);

impl fmt::Display for RelationKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let r = self.0;
        write!(f, "{}__", r.src.name())?;
        match r.kind {
            RelKind::Suc => write!(f, "suc")?,
            RelKind::Pre => write!(f, "pre")?,
            RelKind::Social { ssg: true } => write!(f, "ssg")?,
            RelKind::Social { ssg: false } => write!(f, "social")?,
            RelKind::MapSuc(i) => write!(f, "suc{i}")?,
            RelKind::MapPre(i) => write!(f, "pre{i}")?,
            RelKind::Left => write!(f, "left")?,
            RelKind::Right => write!(f, "right")?,
            RelKind::DrivesOn => write!(f, "drives_on")?,
            RelKind::TrafficInfo => write!(f, "traffic_info")?,
            RelKind::Merge => write!(f, "merge")?,
            RelKind::Anchor(k) => write!(f, "anchor{k}")?,
        }
        write!(f, "__{}", r.dst.name())
    }
}

/// Message-passing stages (docs/model.md 4.6).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    Agent,
    Map,
    Fusion,
    Merge,
}

impl Stage {
    pub const ALL: [Stage; 4] = [Stage::Agent, Stage::Map, Stage::Fusion, Stage::Merge];

    pub fn name(self) -> &'static str {
        match self {
            Stage::Agent => "agent",
            Stage::Map => "map",
            Stage::Fusion => "fusion",
            Stage::Merge => "merge",
        }
    }
}

/// Most relations any valid configuration has: 8 agent relations, 2 x 32 dilations + left/right, 4 agent-map,
/// 2 merge and 64 anchor relations.
pub const MAX_RELATIONS: usize = 8 + 2 * 32 + 2 + 4 + 2 + 64;

const TEMPORAL: usize = 4;
const SOCIAL: usize = 4;
const AGENT_MAP: usize = 4;
const MERGE: usize = 2;

impl ModelConfig {
    fn n_map_relations(&self) -> usize {
        2 * self.map_dilations as usize + 2
    }

    /// Number of relations (the length of the canonical order).
    pub fn num_relations(&self) -> usize {
        TEMPORAL
            + SOCIAL
            + self.n_map_relations()
            + AGENT_MAP
            + MERGE
            + self.anchor_relations().len()
    }

    /// Indices of the anchor relations (empty without anchor paths).
    pub fn anchor_relations(&self) -> Range<usize> {
        let start = TEMPORAL + SOCIAL + self.n_map_relations() + AGENT_MAP + MERGE;
        let k = if self.anchors {
            self.num_modes as usize
        } else {
            0
        };
        start..start + k
    }

    /// Indices of the relations a stage runs.
    pub fn stage_relations(&self, stage: Stage) -> Range<usize> {
        let map_end = TEMPORAL + SOCIAL + self.n_map_relations();
        match stage {
            Stage::Agent => 0..TEMPORAL + SOCIAL,
            Stage::Map => TEMPORAL + SOCIAL..map_end,
            Stage::Fusion => 0..map_end + AGENT_MAP,
            Stage::Merge => map_end + AGENT_MAP..map_end + AGENT_MAP + MERGE,
        }
    }

    /// Layers configured for a stage.
    pub fn stage_layers(&self, stage: Stage) -> usize {
        (match stage {
            Stage::Agent => self.layers.agent,
            Stage::Map => self.layers.map,
            Stage::Fusion => self.layers.fusion,
            Stage::Merge => self.layers.merge,
        }) as usize
    }

    /// Node types a stage updates (those that are some relation's destination), in [`NodeType::ALL`] order.
    pub fn stage_dst_types(&self, stage: Stage) -> &'static [NodeType] {
        match stage {
            Stage::Agent | Stage::Merge => &NodeType::AGENTS,
            Stage::Map => &[NodeType::M],
            Stage::Fusion => &NodeType::ALL,
        }
    }

    /// The relation at position `i` of the canonical order.
    ///
    /// # Panics
    /// If `i >= self.num_relations()`.
    #[track_caller]
    pub fn relation(&self, i: usize) -> Relation {
        use NodeType::{Nrb, Rb, M};
        let d = self.map_dilations as usize;
        let ssg = self.social == Social::Ssg;
        let rel = |src, kind, dst| Relation { src, kind, dst };
        assert!(i < self.num_relations(), "relation index {i} out of range");
        match i {
            0 => rel(Rb, RelKind::Suc, Rb),
            1 => rel(Rb, RelKind::Pre, Rb),
            2 => rel(Nrb, RelKind::Suc, Nrb),
            3 => rel(Nrb, RelKind::Pre, Nrb),
            4 => rel(Rb, RelKind::Social { ssg }, Rb),
            5 => rel(Rb, RelKind::Social { ssg }, Nrb),
            6 => rel(Nrb, RelKind::Social { ssg }, Rb),
            7 => rel(Nrb, RelKind::Social { ssg }, Nrb),
            _ => {
                let j = i - 8;
                if j < d {
                    return rel(M, RelKind::MapSuc(j as u8 + 1), M);
                }
                if j < 2 * d {
                    return rel(M, RelKind::MapPre((j - d) as u8 + 1), M);
                }
                match j - 2 * d {
                    0 => rel(M, RelKind::Left, M),
                    1 => rel(M, RelKind::Right, M),
                    2 => rel(Rb, RelKind::DrivesOn, M),
                    3 => rel(Nrb, RelKind::DrivesOn, M),
                    4 => rel(M, RelKind::TrafficInfo, Rb),
                    5 => rel(M, RelKind::TrafficInfo, Nrb),
                    6 => rel(Rb, RelKind::Merge, Rb),
                    7 => rel(Nrb, RelKind::Merge, Nrb),
                    k => rel(M, RelKind::Anchor((k - 8) as u8), Rb),
                }
            }
        }
    }

    /// All relations in canonical order.
    pub fn relations(&self) -> impl Iterator<Item = Relation> + '_ {
        (0..self.num_relations()).map(move |i| self.relation(i))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::string::ToString;
    use std::vec::Vec;

    #[test]
    fn canonical_order_matches_the_reference() {
        let cfg = ModelConfig::paper();
        let keys: Vec<_> = cfg.relations().map(|r| r.key().to_string()).collect();
        assert_eq!(keys.len(), 38);
        assert_eq!(
            &keys[..8],
            &[
                "rb__suc__rb",
                "rb__pre__rb",
                "nrb__suc__nrb",
                "nrb__pre__nrb",
                "rb__ssg__rb",
                "rb__ssg__nrb",
                "nrb__ssg__rb",
                "nrb__ssg__nrb",
            ]
        );
        assert_eq!(keys[8], "m__suc1__m");
        assert_eq!(keys[14], "m__pre1__m");
        assert_eq!(keys[20], "m__left__m");
        assert_eq!(keys[22], "rb__drives_on__m");
        assert_eq!(keys[25], "m__traffic_info__nrb");
        assert_eq!(keys[26], "rb__merge__rb");
        assert_eq!(keys[28], "m__anchor0__rb");
        assert_eq!(keys[37], "m__anchor9__rb");
    }

    #[test]
    fn stages_are_the_documented_ranges() {
        let mut cfg = ModelConfig::paper();
        cfg.anchors = false;
        cfg.social = Social::Full;
        assert_eq!(cfg.num_relations(), 28);
        assert_eq!(cfg.stage_relations(Stage::Agent), 0..8);
        assert_eq!(cfg.stage_relations(Stage::Map), 8..22);
        assert_eq!(cfg.stage_relations(Stage::Fusion), 0..26);
        assert_eq!(cfg.stage_relations(Stage::Merge), 26..28);
        assert!(cfg.anchor_relations().is_empty());
        assert_eq!(cfg.relation(4).key().to_string(), "rb__social__rb");
        assert_eq!(cfg.relation(4).edge_dim(), 3);
        for stage in Stage::ALL {
            for i in cfg.stage_relations(stage) {
                assert!(cfg.stage_dst_types(stage).contains(&cfg.relation(i).dst));
            }
        }
    }
}
