//! The configuration's fields, described once: JSON path, value slot and range rule of every field of
//! [`ModelConfig`], in the weight-file record's order.
//!
//! The three consumers walk [`FIELDS`]: the JSON loader of the std crate (which key goes where, with which type;
//! the expected keys of every object), the weight-file record (`format::config_record`: the bytes, in this order)
//! and [`ModelConfig::validate`] (the range of each field; the rules that relate fields to each other follow it
//! there). The reference's parser is checked against the same list (tools/reference/tests/test_config.py, through
//! `trajgraph config --fields`).
//!
//! JSON-only entries (`schema`, `schema_version`, `name`, `graph.classes`, `train`) are not part of the model and
//! not listed; the std loader adds them.

use super::{MapEncoderConfig, ModelConfig, Social};

/// Where a field's value lives.
pub enum Slot<'a> {
    U32(&'a mut u32),
    F32(&'a mut f32),
    F64(&'a mut f64),
    Bool(&'a mut bool),
    /// `"ssg"` or `"full"` in JSON, one flag byte (1 = SSG) in the record.
    Social(&'a mut Social),
    /// The encoder's layer list: in JSON objects `{out, kernel, stride, padding}` (the channel and pixel counts
    /// follow from the previous layer); in the record the layer count and every layer's seven numbers.
    ConvLayers(&'a mut MapEncoderConfig),
    /// One zero byte of the record that keeps the next numbers 4-byte aligned; not a configuration field.
    RecordPad,
}

/// What values a field accepts (checked by [`ModelConfig::validate`], in [`FIELDS`] order).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Rule {
    /// Finite and within `[min, max]`.
    Range { min: f64, max: f64 },
    /// Within `[history_steps, max]` (the time-encoding table covers the history).
    AtLeastHistorySteps { max: f64 },
    /// Finite (JSON numbers always are; a decoded record may not be).
    Finite,
    /// Any value of its type (flags, the social choice; the encoder layers have their own rules).
    Any,
}

/// One field of the configuration.
pub struct Field {
    /// JSON path from the root, e.g. `$.graph.drives_on.radius_m` (empty for [`Slot::RecordPad`]).
    pub path: &'static str,
    pub rule: Rule,
    /// The field of a configuration.
    pub slot: for<'a> fn(&'a mut ModelConfig) -> Slot<'a>,
}

const fn range(min: f64, max: f64) -> Rule {
    Rule::Range { min, max }
}

macro_rules! field {
    ($path:literal, $rule:expr, $kind:ident, |$c:ident| $place:expr) => {
        Field {
            path: $path,
            rule: $rule,
            slot: |$c: &mut ModelConfig| Slot::$kind(&mut $place),
        }
    };
}

/// Every field, in record order.
pub const FIELDS: [Field; 54] = [
    field!("$.hidden", range(1.0, 4096.0), U32, |c| c.hidden),
    field!("$.num_modes", range(1.0, 64.0), U32, |c| c.num_modes),
    field!("$.history_steps", range(1.0, 64.0), U32, |c| c
        .history_steps),
    field!("$.future_steps", range(1.0, 256.0), U32, |c| c.future_steps),
    field!("$.step_s", range(1e-3, 10.0), F32, |c| c.step_s),
    field!("$.variant.social", Rule::Any, Social, |c| c.social),
    field!("$.variant.anchors", Rule::Any, Bool, |c| c.anchors),
    field!("$.variant.map_ae", Rule::Any, Bool, |c| c.map_ae),
    Field {
        path: "",
        rule: Rule::Any,
        slot: |_| Slot::RecordPad,
    },
    field!("$.layers.agent", range(0.0, 16.0), U32, |c| c.layers.agent),
    field!("$.layers.map", range(0.0, 16.0), U32, |c| c.layers.map),
    field!("$.layers.fusion", range(0.0, 16.0), U32, |c| c
        .layers
        .fusion),
    field!("$.layers.merge", range(0.0, 16.0), U32, |c| c.layers.merge),
    field!("$.gat_heads", range(1.0, 64.0), U32, |c| c.gat_heads),
    field!("$.gat_negative_slope", range(0.0, 1.0), F32, |c| c
        .gat_negative_slope),
    field!("$.layer_norm_eps", range(1e-12, 1e-1), F32, |c| c
        .layer_norm_eps),
    field!(
        "$.time_table_len",
        Rule::AtLeastHistorySteps { max: 100_000.0 },
        U32,
        |c| c.time_table_len
    ),
    field!("$.map_dilations", range(1.0, 32.0), U32, |c| c
        .map_dilations),
    field!("$.map_encoder.channels", range(1.0, 64.0), U32, |c| c
        .map_encoder
        .channels),
    field!("$.map_encoder.patch_px", range(8.0, 1024.0), U32, |c| c
        .map_encoder
        .patch_px),
    field!("$.map_encoder.patch_m", range(1.0, 1000.0), F32, |c| c
        .map_encoder
        .patch_m),
    field!("$.map_encoder.leaky_slope", range(0.0, 1.0), F32, |c| c
        .map_encoder
        .leaky_slope),
    field!("$.map_encoder.bn_eps", range(1e-12, 1e-1), F32, |c| c
        .map_encoder
        .bn_eps),
    field!("$.map_encoder.dropout", range(0.0, 0.99), F32, |c| c
        .map_encoder
        .dropout),
    field!("$.map_encoder.layers", Rule::Any, ConvLayers, |c| c
        .map_encoder),
    field!("$.graph.segment_max_m", range(0.05, 100.0), F64, |c| c
        .graph
        .segment_max_m),
    field!("$.graph.crop_m", range(1.0, 10_000.0), F64, |c| c
        .graph
        .crop_m),
    field!("$.graph.heading_min_speed_mps", Rule::Finite, F64, |c| c
        .graph
        .heading_min_speed_mps),
    field!("$.graph.drives_on.radius_m", range(0.0, 1000.0), F64, |c| c
        .graph
        .drives_on
        .radius_m),
    field!("$.graph.drives_on.max_edges", range(0.0, 64.0), U32, |c| c
        .graph
        .drives_on
        .max_edges),
    field!(
        "$.graph.drives_on.max_heading_diff_deg",
        Rule::Finite,
        F64,
        |c| c.graph.drives_on.max_heading_diff_deg
    ),
    field!(
        "$.graph.gives_traffic_info.radius_m",
        range(0.0, 1000.0),
        F64,
        |c| c.graph.traffic_info.radius_m
    ),
    field!(
        "$.graph.gives_traffic_info.max_edges",
        range(0.0, 1024.0),
        U32,
        |c| c.graph.traffic_info.max_edges
    ),
    field!("$.graph.ssg.match_kappa", Rule::Finite, F64, |c| c
        .graph
        .ssg
        .match_kappa),
    field!("$.graph.ssg.match_pos_var_m2", Rule::Finite, F64, |c| c
        .graph
        .ssg
        .match_pos_var_m2),
    field!("$.graph.ssg.match_max_dist_m", Rule::Finite, F64, |c| c
        .graph
        .ssg
        .match_max_dist_m),
    field!("$.graph.ssg.match_eps", Rule::Finite, F64, |c| c
        .graph
        .ssg
        .match_eps),
    field!("$.graph.ssg.max_path_m", Rule::Finite, F64, |c| c
        .graph
        .ssg
        .max_path_m),
    field!("$.graph.anchors.length_m", Rule::Finite, F64, |c| c
        .graph
        .anchors
        .length_m),
    field!("$.graph.anchors.match_pos_var_m2", Rule::Finite, F64, |c| c
        .graph
        .anchors
        .match_pos_var_m2),
    field!(
        "$.graph.anchors.match_yaw_std_deg",
        Rule::Finite,
        F64,
        |c| c.graph.anchors.match_yaw_std_deg
    ),
    field!("$.graph.anchors.match_max_dist_m", Rule::Finite, F64, |c| c
        .graph
        .anchors
        .match_max_dist_m),
    field!(
        "$.graph.anchors.match_closeness_min",
        Rule::Finite,
        F64,
        |c| c.graph.anchors.match_closeness_min
    ),
    field!("$.graph.anchors.match_prob_min", Rule::Finite, F64, |c| c
        .graph
        .anchors
        .match_prob_min),
    field!("$.graph.anchors.edge_back_m", Rule::Finite, F64, |c| c
        .graph
        .anchors
        .edge_back_m),
    field!("$.graph.anchors.edge_fwd_m", Rule::Finite, F64, |c| c
        .graph
        .anchors
        .edge_fwd_m),
    field!(
        "$.graph.anchors.lane_change_gap_m",
        Rule::Finite,
        F64,
        |c| c.graph.anchors.lane_change_gap_m
    ),
    field!(
        "$.graph.anchors.blend_samples",
        range(2.0, 100_000.0),
        U32,
        |c| c.graph.anchors.blend_samples
    ),
    field!("$.graph.anchors.simplify_tol_m", Rule::Finite, F64, |c| c
        .graph
        .anchors
        .simplify_tol_m),
    field!("$.loss.smooth_l1_beta", range(1e-6, 100.0), F32, |c| c
        .loss
        .smooth_l1_beta),
    field!("$.loss.score_margin", Rule::Finite, F32, |c| c
        .loss
        .score_margin),
    field!("$.loss.w_score", Rule::Finite, F32, |c| c.loss.w_score),
    field!("$.loss.w_yaw", Rule::Finite, F32, |c| c.loss.w_yaw),
    field!("$.loss.yaw_min_step_m", Rule::Finite, F32, |c| c
        .loss
        .yaw_min_step_m),
];
