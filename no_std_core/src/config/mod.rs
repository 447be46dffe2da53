//! The model configuration in its parsed, fixed-size form.
//!
//! The JSON configuration (documented in `docs/model-config.md`) is parsed by the std crate; the weight file
//! carries both the JSON text and this parsed form. Either way the result is checked by [`ModelConfig::validate`],
//! which applies exactly the range rules of the PyTorch reference (`tools/reference/trajgraph_ref/config.py`), so a
//! configuration accepted here is accepted there and vice versa.

use core::fmt;

/// Most map-encoder convolution layers a configuration may list.
pub const MAX_CONV_LAYERS: usize = 16;

pub mod fields;

use fields::{Rule, Slot};

/// Raw features per node: x, y and a velocity or a direction (docs/model.md section 2).
pub const NODE_FEATURE_DIM: usize = 4;
/// Default geometric edge feature `[|d|, dx, dy]`.
pub const GEOM_EDGE_DIM: usize = 3;
/// SSG edge feature `[onehot(lon, lat, int), path_distance, reverse_flag]`.
pub const SSG_EDGE_DIM: usize = 5;

/// How agents of the same time step are connected to each other.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Social {
    /// Semantic scene graph edges (the paper's +SSG), 5-dim features.
    Ssg,
    /// HoliGraph's fully connected per-step edges, geometric 3-dim features.
    Full,
}

/// Layers per message-passing stage.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StageLayers {
    pub agent: u32,
    pub map: u32,
    pub fusion: u32,
    pub merge: u32,
}

/// One map-encoder convolution; `in_px`/`out_px` are the square input and output sizes it implies.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct ConvLayer {
    pub in_ch: u32,
    pub out_ch: u32,
    pub kernel: u32,
    pub stride: u32,
    pub padding: u32,
    pub in_px: u32,
    pub out_px: u32,
}

impl ConvLayer {
    /// Multiply-adds of this layer for one patch.
    pub fn macs(&self) -> u64 {
        u64::from(self.out_ch)
            * u64::from(self.out_px)
            * u64::from(self.out_px)
            * u64::from(self.in_ch)
            * u64::from(self.kernel)
            * u64::from(self.kernel)
    }
}

/// The map autoencoder's encoder (docs/model.md 4.7, D14).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MapEncoderConfig {
    pub channels: u32,
    pub patch_px: u32,
    pub patch_m: f32,
    pub leaky_slope: f32,
    pub bn_eps: f32,
    pub dropout: f32,
    pub n_layers: u32,
    pub layers: [ConvLayer; MAX_CONV_LAYERS],
}

impl MapEncoderConfig {
    /// The configured layers.
    pub fn layers(&self) -> &[ConvLayer] {
        &self.layers[..(self.n_layers as usize).min(MAX_CONV_LAYERS)]
    }
}

/// drives-on edge rule (D5).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DrivesOnConfig {
    pub radius_m: f64,
    pub max_edges: u32,
    pub max_heading_diff_deg: f64,
}

/// gives-traffic-info edge rule (D5).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrafficInfoConfig {
    pub radius_m: f64,
    pub max_edges: u32,
}

/// Semantic scene graph matching and path search (docs/model.md 3.1, D6).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SsgConfig {
    pub match_kappa: f64,
    pub match_pos_var_m2: f64,
    pub match_max_dist_m: f64,
    pub match_eps: f64,
    pub max_path_m: f64,
}

/// Anchor path generation (docs/model.md 3.3, D8).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AnchorConfig {
    pub length_m: f64,
    pub match_pos_var_m2: f64,
    pub match_yaw_std_deg: f64,
    pub match_max_dist_m: f64,
    pub match_closeness_min: f64,
    pub match_prob_min: f64,
    pub edge_back_m: f64,
    pub edge_fwd_m: f64,
    pub lane_change_gap_m: f64,
    pub blend_samples: u32,
    pub simplify_tol_m: f64,
}

/// Graph-building parameters (docs/model.md section 3, D4-D9). The class table stays in the JSON text.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GraphConfig {
    pub segment_max_m: f64,
    pub crop_m: f64,
    pub heading_min_speed_mps: f64,
    pub drives_on: DrivesOnConfig,
    pub traffic_info: TrafficInfoConfig,
    pub ssg: SsgConfig,
    pub anchors: AnchorConfig,
}

/// Loss weights and parameters (docs/model.md section 6).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LossConfig {
    pub smooth_l1_beta: f32,
    pub score_margin: f32,
    pub w_score: f32,
    pub w_yaw: f32,
    pub yaw_min_step_m: f32,
}

/// Every number that shapes the graph or the network.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ModelConfig {
    pub hidden: u32,
    pub num_modes: u32,
    pub history_steps: u32,
    pub future_steps: u32,
    pub step_s: f32,
    pub social: Social,
    pub anchors: bool,
    pub map_ae: bool,
    pub layers: StageLayers,
    pub gat_heads: u32,
    pub gat_negative_slope: f32,
    pub layer_norm_eps: f32,
    pub time_table_len: u32,
    pub map_dilations: u32,
    pub map_encoder: MapEncoderConfig,
    pub graph: GraphConfig,
    pub loss: LossConfig,
}

/// What is wrong with a configuration value.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ConfigProblem {
    /// The value lies outside the accepted closed range.
    OutOfRange { value: f64, min: f64, max: f64 },
    /// A float that is NaN or infinite.
    NotFinite,
    /// `hidden` is not divisible by the number of attention heads.
    HeadsDoNotDivideHidden { hidden: u32, heads: u32 },
    /// `hidden` is odd; the time encoding pairs sin/cos channels.
    HiddenOdd { hidden: u32 },
    /// The patch size is not a multiple of 8 (patches are bit-packed by row).
    PatchNotByteAligned { patch_px: u32 },
    /// A convolution kernel is larger than its padded input.
    KernelDoesNotFit {
        layer: u32,
        kernel: u32,
        in_px: u32,
        padding: u32,
    },
    /// A layer's recorded input/output geometry does not follow from the previous layer.
    InconsistentLayer { layer: u32 },
    /// The encoder's output (channels x px x px) is larger than the supported latent.
    LatentTooLarge { latent: u64 },
}

/// A configuration value that violates the model contract. `field` is the JSON path, e.g. `$.gat_heads`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ConfigError {
    pub field: &'static str,
    pub problem: ConfigProblem,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: ", self.field)?;
        match self.problem {
            ConfigProblem::OutOfRange { value, min, max } => write!(f, "{value} is outside [{min}, {max}]"),
            ConfigProblem::NotFinite => write!(f, "must be finite"),
            ConfigProblem::HeadsDoNotDivideHidden { hidden, heads } => {
                write!(f, "hidden {hidden} is not divisible by {heads} heads")
            }
            ConfigProblem::HiddenOdd { hidden } => {
                write!(f, "{hidden} must be even (the time encoding pairs sin/cos channels)")
            }
            ConfigProblem::PatchNotByteAligned { patch_px } => {
                write!(f, "{patch_px} is not a multiple of 8 (patches are bit-packed)")
            }
            ConfigProblem::KernelDoesNotFit { layer, kernel, in_px, padding } => write!(
                f,
                "layer {layer}: kernel {kernel} does not fit a {in_px} px input with padding {padding}"
            ),
            ConfigProblem::InconsistentLayer { layer } => {
                write!(f, "layer {layer}: input size does not follow from the previous layer")
            }
            ConfigProblem::LatentTooLarge { latent } => write!(f, "latent of {latent} values is too large"),
        }
    }
}

impl core::error::Error for ConfigError {}

fn range_u(field: &'static str, v: u32, min: u32, max: u32) -> Result<(), ConfigError> {
    if v < min || v > max {
        return Err(ConfigError {
            field,
            problem: ConfigProblem::OutOfRange {
                value: f64::from(v),
                min: f64::from(min),
                max: f64::from(max),
            },
        });
    }
    Ok(())
}

fn range_f(field: &'static str, v: f64, min: f64, max: f64) -> Result<(), ConfigError> {
    if !v.is_finite() {
        return Err(ConfigError {
            field,
            problem: ConfigProblem::NotFinite,
        });
    }
    if v < min || v > max {
        return Err(ConfigError {
            field,
            problem: ConfigProblem::OutOfRange { value: v, min, max },
        });
    }
    Ok(())
}

/// Output size of a convolution, or `None` if the kernel does not fit.
pub fn conv_out_px(in_px: u32, kernel: u32, stride: u32, padding: u32) -> Option<u32> {
    let span = (in_px + 2 * padding).checked_sub(kernel)?;
    Some(span / stride.max(1) + 1)
}

impl ModelConfig {
    /// Channels per attention head.
    pub fn gat_channels(&self) -> usize {
        (self.hidden / self.gat_heads.max(1)) as usize
    }

    /// Length of the map-AE latent `z_map` (flattened output of the last encoder layer).
    pub fn latent_dim(&self) -> usize {
        match self.map_encoder.layers().last() {
            Some(l) => (l.out_ch * l.out_px * l.out_px) as usize,
            None => 0,
        }
    }

    /// Feature dimension of the social (SSG or fully connected) edges.
    pub fn social_edge_dim(&self) -> usize {
        match self.social {
            Social::Ssg => SSG_EDGE_DIM,
            Social::Full => GEOM_EDGE_DIM,
        }
    }

    /// Input width of the rb decoder heads: `[z_agent ; z_anchor]` with anchors, `z_agent` without.
    pub fn rb_head_in(&self) -> usize {
        if self.anchors {
            2 * self.hidden as usize
        } else {
            self.hidden as usize
        }
    }

    /// Checks every rule of the reference's parser. Call it on any configuration that came from outside.
    ///
    /// Each field's own rule ([`fields::FIELDS`], in that order), each followed by the rules that relate it to the
    /// fields before it.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let mut c = *self;
        for f in &fields::FIELDS {
            let v = match (f.slot)(&mut c) {
                Slot::U32(v) => Some(f64::from(*v)),
                Slot::F32(v) => Some(f64::from(*v)),
                Slot::F64(v) => Some(*v),
                Slot::Bool(_) | Slot::Social(_) | Slot::ConvLayers(_) | Slot::RecordPad => None,
            };
            if let Some(v) = v {
                match f.rule {
                    Rule::Range { min, max } => range_f(f.path, v, min, max)?,
                    Rule::AtLeastHistorySteps { max } => {
                        range_f(f.path, v, f64::from(self.history_steps), max)?
                    }
                    Rule::Finite => range_f(f.path, v, f64::NEG_INFINITY, f64::INFINITY)?,
                    Rule::Any => {}
                }
            }
            if let Some(then) = f.then {
                then(self)?;
            }
        }
        Ok(())
    }

    fn hidden_is_even(&self) -> Result<(), ConfigError> {
        if self.hidden % 2 != 0 {
            return Err(ConfigError {
                field: "$.hidden",
                problem: ConfigProblem::HiddenOdd {
                    hidden: self.hidden,
                },
            });
        }
        Ok(())
    }

    fn heads_divide_hidden(&self) -> Result<(), ConfigError> {
        if self.hidden % self.gat_heads != 0 {
            return Err(ConfigError {
                field: "$.gat_heads",
                problem: ConfigProblem::HeadsDoNotDivideHidden {
                    hidden: self.hidden,
                    heads: self.gat_heads,
                },
            });
        }
        Ok(())
    }

    fn patch_is_byte_aligned(&self) -> Result<(), ConfigError> {
        let m = &self.map_encoder;
        if m.patch_px % 8 != 0 {
            return Err(ConfigError {
                field: "$.map_encoder.patch_px",
                problem: ConfigProblem::PatchNotByteAligned {
                    patch_px: m.patch_px,
                },
            });
        }
        Ok(())
    }

    fn encoder_layers_are_consistent(&self) -> Result<(), ConfigError> {
        let m = &self.map_encoder;
        range_u(
            "$.map_encoder.layers",
            m.n_layers,
            1,
            MAX_CONV_LAYERS as u32,
        )?;
        let (mut in_ch, mut in_px) = (m.channels, m.patch_px);
        for (i, l) in m.layers().iter().enumerate() {
            let field = "$.map_encoder.layers";
            range_u(field, l.out_ch, 1, 4096)?;
            range_u(field, l.kernel, 1, 16)?;
            range_u(field, l.stride, 1, 16)?;
            range_u(field, l.padding, 0, 16)?;
            let out = conv_out_px(in_px, l.kernel, l.stride, l.padding).ok_or(ConfigError {
                field,
                problem: ConfigProblem::KernelDoesNotFit {
                    layer: i as u32,
                    kernel: l.kernel,
                    in_px,
                    padding: l.padding,
                },
            })?;
            if l.in_ch != in_ch || l.in_px != in_px || l.out_px != out {
                return Err(ConfigError {
                    field,
                    problem: ConfigProblem::InconsistentLayer { layer: i as u32 },
                });
            }
            in_ch = l.out_ch;
            in_px = out;
        }
        let latent = u64::from(in_ch) * u64::from(in_px) * u64::from(in_px);
        if self.map_ae && latent > 65_536 {
            return Err(ConfigError {
                field: "$.map_encoder.layers",
                problem: ConfigProblem::LatentTooLarge { latent },
            });
        }
        Ok(())
    }
}

const fn conv(
    in_ch: u32,
    out_ch: u32,
    kernel: u32,
    stride: u32,
    padding: u32,
    in_px: u32,
    out_px: u32,
) -> ConvLayer {
    ConvLayer {
        in_ch,
        out_ch,
        kernel,
        stride,
        padding,
        in_px,
        out_px,
    }
}

const NO_LAYER: ConvLayer = conv(0, 0, 0, 0, 0, 0, 0);

impl ModelConfig {
    /// The paper-sized default of docs/model.md section 10 (identical to `tools/reference/configs/paper.json`).
    pub const fn paper() -> ModelConfig {
        let mut layers = [NO_LAYER; MAX_CONV_LAYERS];
        layers[0] = conv(10, 32, 4, 2, 1, 128, 64);
        layers[1] = conv(32, 64, 4, 2, 1, 64, 32);
        layers[2] = conv(64, 128, 4, 2, 1, 32, 16);
        layers[3] = conv(128, 128, 4, 2, 1, 16, 8);
        layers[4] = conv(128, 128, 4, 2, 1, 8, 4);
        layers[5] = conv(128, 128, 4, 1, 0, 4, 1);
        ModelConfig {
            hidden: 128,
            num_modes: 10,
            history_steps: 5,
            future_steps: 12,
            step_s: 0.5,
            social: Social::Ssg,
            anchors: true,
            map_ae: true,
            layers: StageLayers {
                agent: 2,
                map: 2,
                fusion: 2,
                merge: 1,
            },
            gat_heads: 4,
            gat_negative_slope: 0.2,
            layer_norm_eps: 1e-5,
            time_table_len: 240,
            map_dilations: 6,
            map_encoder: MapEncoderConfig {
                channels: 10,
                patch_px: 128,
                patch_m: 50.0,
                leaky_slope: 0.2,
                bn_eps: 1e-5,
                dropout: 0.5,
                n_layers: 6,
                layers,
            },
            graph: GraphConfig {
                segment_max_m: 2.0,
                crop_m: 190.0,
                heading_min_speed_mps: 0.5,
                drives_on: DrivesOnConfig {
                    radius_m: 3.0,
                    max_edges: 3,
                    max_heading_diff_deg: 60.0,
                },
                traffic_info: TrafficInfoConfig {
                    radius_m: 20.0,
                    max_edges: 32,
                },
                ssg: SsgConfig {
                    match_kappa: 2.0,
                    match_pos_var_m2: 0.5,
                    match_max_dist_m: 1.0,
                    match_eps: 1e-6,
                    max_path_m: 150.0,
                },
                anchors: AnchorConfig {
                    length_m: 100.0,
                    match_pos_var_m2: 0.5,
                    match_yaw_std_deg: 5.0,
                    match_max_dist_m: 0.5,
                    match_closeness_min: 0.95,
                    match_prob_min: 0.001,
                    edge_back_m: 5.0,
                    edge_fwd_m: 100.0,
                    lane_change_gap_m: 0.1,
                    blend_samples: 100,
                    simplify_tol_m: 0.01,
                },
            },
            loss: LossConfig {
                smooth_l1_beta: 1.0,
                score_margin: 0.2,
                w_score: 1.0,
                w_yaw: 1.0,
                yaw_min_step_m: 0.2,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_config_is_valid_and_sized_as_model_md() {
        let c = ModelConfig::paper();
        c.validate().unwrap();
        assert_eq!(c.latent_dim(), 128);
        assert_eq!(c.gat_channels(), 32);
        let macs: u64 = c.map_encoder.layers().iter().map(ConvLayer::macs).sum();
        assert!((100_000_000..120_000_000).contains(&macs), "{macs}");
    }

    #[test]
    fn validation_names_the_field() {
        let mut c = ModelConfig::paper();
        c.hidden = 130;
        assert_eq!(c.validate().unwrap_err().field, "$.gat_heads");
        let mut c = ModelConfig::paper();
        c.map_encoder.layers[5].kernel = 9;
        let e = c.validate().unwrap_err();
        assert!(
            matches!(e.problem, ConfigProblem::KernelDoesNotFit { layer: 5, .. }),
            "{e:?}"
        );
        let mut c = ModelConfig::paper();
        c.graph.drives_on.radius_m = f64::NAN;
        assert_eq!(c.validate().unwrap_err().problem, ConfigProblem::NotFinite);
        let mut c = ModelConfig::paper();
        c.map_encoder.layers[2].in_px = 31;
        assert!(matches!(
            c.validate().unwrap_err().problem,
            ConfigProblem::InconsistentLayer { layer: 2 }
        ));
    }
}
