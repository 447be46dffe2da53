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

use super::{ConfigError, MapEncoderConfig, ModelConfig, Social};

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
    /// A rule that relates this field to others, checked right after its own [`Rule`] (so that a configuration
    /// with several faults reports the same one first as before the list existed).
    pub then: Option<fn(&ModelConfig) -> Result<(), ConfigError>>,
}

const fn range(min: f64, max: f64) -> Rule {
    Rule::Range { min, max }
}

macro_rules! field {
    ($path:literal, $rule:expr, $kind:ident, $($place:ident).+) => {
        field!($path, $rule, $kind, $($place).+; None)
    };
    ($path:literal, $rule:expr, $kind:ident, $($place:ident).+; $then:expr) => {
        Field {
            path: $path,
            rule: $rule,
            slot: |c: &mut ModelConfig| Slot::$kind(&mut c.$($place).+),
            then: $then,
        }
    };
}

const FINITE: Rule = Rule::Finite;
const ANY: Rule = Rule::Any;

/// Every field, in record order.
#[rustfmt::skip]
pub const FIELDS: [Field; 54] = [
    field!("$.hidden", range(1.0, 4096.0), U32, hidden; Some(ModelConfig::hidden_is_even)),
    field!("$.num_modes", range(1.0, 64.0), U32, num_modes),
    field!("$.history_steps", range(1.0, 64.0), U32, history_steps),
    field!("$.future_steps", range(1.0, 256.0), U32, future_steps),
    field!("$.step_s", range(1e-3, 10.0), F32, step_s),
    field!("$.variant.social", ANY, Social, social),
    field!("$.variant.anchors", ANY, Bool, anchors),
    field!("$.variant.map_ae", ANY, Bool, map_ae),
    Field { path: "", rule: ANY, slot: |_| Slot::RecordPad, then: None },
    field!("$.layers.agent", range(0.0, 16.0), U32, layers.agent),
    field!("$.layers.map", range(0.0, 16.0), U32, layers.map),
    field!("$.layers.fusion", range(0.0, 16.0), U32, layers.fusion),
    field!("$.layers.merge", range(0.0, 16.0), U32, layers.merge),
    field!("$.gat_heads", range(1.0, 64.0), U32, gat_heads; Some(ModelConfig::heads_divide_hidden)),
    field!("$.gat_negative_slope", range(0.0, 1.0), F32, gat_negative_slope),
    field!("$.layer_norm_eps", range(1e-12, 1e-1), F32, layer_norm_eps),
    field!("$.time_table_len", Rule::AtLeastHistorySteps { max: 100_000.0 }, U32, time_table_len),
    field!("$.map_dilations", range(1.0, 32.0), U32, map_dilations),
    field!("$.map_encoder.channels", range(1.0, 64.0), U32, map_encoder.channels),
    field!("$.map_encoder.patch_px", range(8.0, 1024.0), U32, map_encoder.patch_px;
        Some(ModelConfig::patch_is_byte_aligned)),
    field!("$.map_encoder.patch_m", range(1.0, 1000.0), F32, map_encoder.patch_m),
    field!("$.map_encoder.leaky_slope", range(0.0, 1.0), F32, map_encoder.leaky_slope),
    field!("$.map_encoder.bn_eps", range(1e-12, 1e-1), F32, map_encoder.bn_eps),
    field!("$.map_encoder.dropout", range(0.0, 0.99), F32, map_encoder.dropout),
    field!("$.map_encoder.layers", ANY, ConvLayers, map_encoder;
        Some(ModelConfig::encoder_layers_are_consistent)),
    field!("$.graph.segment_max_m", range(0.05, 100.0), F64, graph.segment_max_m),
    field!("$.graph.crop_m", range(1.0, 10_000.0), F64, graph.crop_m),
    field!("$.graph.heading_min_speed_mps", FINITE, F64, graph.heading_min_speed_mps),
    field!("$.graph.drives_on.radius_m", range(0.0, 1000.0), F64, graph.drives_on.radius_m),
    field!("$.graph.drives_on.max_edges", range(0.0, 64.0), U32, graph.drives_on.max_edges),
    field!("$.graph.drives_on.max_heading_diff_deg", FINITE, F64, graph.drives_on.max_heading_diff_deg),
    field!("$.graph.gives_traffic_info.radius_m", range(0.0, 1000.0), F64, graph.traffic_info.radius_m),
    field!("$.graph.gives_traffic_info.max_edges", range(0.0, 1024.0), U32, graph.traffic_info.max_edges),
    field!("$.graph.ssg.match_kappa", FINITE, F64, graph.ssg.match_kappa),
    field!("$.graph.ssg.match_pos_var_m2", FINITE, F64, graph.ssg.match_pos_var_m2),
    field!("$.graph.ssg.match_max_dist_m", FINITE, F64, graph.ssg.match_max_dist_m),
    field!("$.graph.ssg.match_eps", FINITE, F64, graph.ssg.match_eps),
    field!("$.graph.ssg.max_path_m", FINITE, F64, graph.ssg.max_path_m),
    field!("$.graph.anchors.length_m", FINITE, F64, graph.anchors.length_m),
    field!("$.graph.anchors.match_pos_var_m2", FINITE, F64, graph.anchors.match_pos_var_m2),
    field!("$.graph.anchors.match_yaw_std_deg", FINITE, F64, graph.anchors.match_yaw_std_deg),
    field!("$.graph.anchors.match_max_dist_m", FINITE, F64, graph.anchors.match_max_dist_m),
    field!("$.graph.anchors.match_closeness_min", FINITE, F64, graph.anchors.match_closeness_min),
    field!("$.graph.anchors.match_prob_min", FINITE, F64, graph.anchors.match_prob_min),
    field!("$.graph.anchors.edge_back_m", FINITE, F64, graph.anchors.edge_back_m),
    field!("$.graph.anchors.edge_fwd_m", FINITE, F64, graph.anchors.edge_fwd_m),
    field!("$.graph.anchors.lane_change_gap_m", FINITE, F64, graph.anchors.lane_change_gap_m),
    field!("$.graph.anchors.blend_samples", range(2.0, 100_000.0), U32, graph.anchors.blend_samples),
    field!("$.graph.anchors.simplify_tol_m", FINITE, F64, graph.anchors.simplify_tol_m),
    field!("$.loss.smooth_l1_beta", range(1e-6, 100.0), F32, loss.smooth_l1_beta),
    field!("$.loss.score_margin", FINITE, F32, loss.score_margin),
    field!("$.loss.w_score", FINITE, F32, loss.w_score),
    field!("$.loss.w_yaw", FINITE, F32, loss.w_yaw),
    field!("$.loss.yaw_min_step_m", FINITE, F32, loss.yaw_min_step_m),
];
