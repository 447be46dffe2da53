//! The anchor table (docs/model.md section 3.3, D8): every start lanelet's anchor paths, after `lanelet2anchors` 0.1.
//! It depends on the map and four anchor settings only, so `trajgraph map compile` computes it once and stores it in
//! the map pack (`super::pack`); per frame only matching, selection and edges run (`crate::scene::anchors`).
//! This module holds the table's data; `super::anchor_paths` builds it from a compiled map, as follows.
//!
//! - **Enumeration** per start lanelet (depth first over the routing graph's Successor, Left and Right relations
//!   in the graph's edge order): a branch stops expanding once the polyline of its lanelets after the start is
//!   longer than `length_m`; a branch with both a left and a right lane change is dropped; every leaf is an
//!   anchor (dead ends give shorter ones).
//! - **Polyline**: the lanelets' centre lines concatenated; consecutive lanelets whose end and start are more than
//!   `lane_change_gap_m` apart are a lane change (runs collapse into one), drawn as a blend of the two centre
//!   lines over `blend_samples` points with the weight `3a^2 - 2a^3` (the PCHIP through (-1,0), (0,0), (1,1),
//!   (2,1) that the package uses); then simplified (Douglas-Peucker, `simplify_tol_m`).
//! - **Diversity order**: distance between two anchors = 1 - IoU of their polylines truncated to the shorter
//!   length and buffered by 1 m; repeatedly remove the anchor with the smallest sum of distances to those left,
//!   then reverse (index 0 is the most distinct). The buffered areas are integrated exactly per scanline
//!   (round caps and joins) rather than with GEOS's 16-segment arcs; see docs/scene.md for the tie rule.

use trajgraph_core::config::AnchorConfig;

use super::geometry::P2;

/// One anchor of the table.
#[derive(Clone, Debug, PartialEq)]
pub struct Anchor {
    /// Routing vertices, from the start lanelet.
    pub vertices: Vec<u32>,
    /// Lanelet OSM ids (negative: driven inverted).
    pub lanelet_ids: Vec<i64>,
    /// The polyline (map frame) and its arc lengths.
    pub line: Vec<P2>,
    pub s: Vec<f64>,
    /// Arc length on `line` of the projection of every segment node of the anchor's lanelets, in vertex order
    /// and then segment order along each lanelet (what the per-frame anchor-k edges compare with the agent's
    /// own projection; static, so computed with the table).
    pub seg_s: Vec<f64>,
}

/// The anchor settings a table was made with: `[length_m, lane_change_gap_m, blend_samples, simplify_tol_m]`,
/// the only fields of [`AnchorConfig`] the table depends on.
pub type AnchorSettings = [f64; 4];

/// The settings of `cfg` that a table depends on.
pub fn settings_of(cfg: &AnchorConfig) -> AnchorSettings {
    [
        cfg.length_m,
        cfg.lane_change_gap_m,
        f64::from(cfg.blend_samples),
        cfg.simplify_tol_m,
    ]
}

/// Every start vertex's anchors in diversity order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct AnchorTable {
    /// The settings it was made with; `None` for an empty table made for no settings.
    pub settings: Option<AnchorSettings>,
    /// Per routing vertex: the range of its anchors in `anchors` (`vertices + 1` entries, or empty).
    pub ptr: Vec<u32>,
    pub anchors: Vec<Anchor>,
}

impl AnchorTable {
    pub(crate) fn from_vertices(cfg: &AnchorConfig, per_vertex: Vec<Vec<Anchor>>) -> AnchorTable {
        let mut t = AnchorTable {
            settings: Some(settings_of(cfg)),
            ptr: Vec::with_capacity(per_vertex.len() + 1),
            anchors: Vec::new(),
        };
        t.ptr.push(0);
        for list in per_vertex {
            t.anchors.extend(list);
            t.ptr.push(t.anchors.len() as u32);
        }
        t
    }

    /// Whether this table was made with the settings of `cfg`.
    pub fn matches(&self, cfg: &AnchorConfig) -> bool {
        self.settings == Some(settings_of(cfg))
    }

    /// The anchors of routing vertex `v`, in diversity order.
    pub fn of(&self, v: u32) -> &[Anchor] {
        if v as usize + 1 >= self.ptr.len() {
            return &[];
        }
        &self.anchors[self.ptr[v as usize] as usize..self.ptr[v as usize + 1] as usize]
    }

    /// Most segments over the lanelets of one anchor (bounds the anchor-k edges of one agent).
    pub fn max_segments(&self) -> usize {
        self.anchors
            .iter()
            .map(|a| a.seg_s.len())
            .max()
            .unwrap_or(0)
    }

    /// Most points of one anchor polyline.
    pub fn max_points(&self) -> usize {
        self.anchors.iter().map(|a| a.line.len()).max().unwrap_or(0)
    }

    /// Bytes held by the table (for memory reports).
    pub fn heap_bytes(&self) -> usize {
        4 * self.ptr.len()
            + self
                .anchors
                .iter()
                .map(|a| {
                    std::mem::size_of::<Anchor>()
                        + 4 * a.vertices.len()
                        + 8 * a.lanelet_ids.len()
                        + 16 * a.line.len()
                        + 8 * (a.s.len() + a.seg_s.len())
                })
                .sum::<usize>()
    }
}
