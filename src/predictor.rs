//! [`Predictor`]: the library's front door. Vehicle software makes one at start-up from a compiled map pack and a
//! weight file, pushes the tracked objects of every frame, and asks for forecasts:
//!
//! ```text
//! Predictor::new(map, weights, options)   every buffer allocated here; memory() reports it
//!   loop: push(frame) -> PushReport        history (typed errors: time not increasing, duplicate ids)
//!         predict() -> &Forecasts          graph -> map latents (cached) -> network -> map-frame forecasts
//! ```
//!
//! A frame's forecasts are bit-identical to a from-scratch computation of that frame (a fresh graph builder with
//! every patch rendered and the network's forward pass on it): what is reused from earlier frames is reused
//! exactly. The reuse:
//! - the anchor table and the anchor lanelets' segment projections are in the map pack (`trajgraph map compile`);
//!   [`Predictor::new`] refuses a pack without a table for the model's anchor settings;
//! - map latents (MA variant) are cached by the bits of each agent node's world pose `(x, y, heading)`: a patch is
//!   rendered from that pose alone and its latent depends on that patch alone
//!   ([`trajgraph_core::model::encode_patches`]), so a hit is the same bits a fresh encoding gives. At 10 Hz a
//!   node's pose repeats for the four later frames in which it is an older history step; only new poses are
//!   rendered and encoded.
//!
//! Policies: an agent with a non-finite or implausible value is left out of its frame and counted
//! ([`PushReport::invalid`]); unknown classes are counted and ignored; over the capacity, the agents nearest to the
//! focus ([`Predictor::set_focus`], e.g. the ego vehicle; default the centre of all agents) are kept and the rest
//! counted in [`Forecasts::dropped`]. A non-finite network output is an error ([`PredictorError::NonFinite`]),
//! never a forecast.
//!
//! Threads and memory: a `Predictor` is `Send` (move it to the thread that runs it) but not shared: `push` and
//! `predict` take `&mut self`. With [`PredictorOptions::threads`] 1 (the default) it runs on the calling thread
//! only. With 2, [`Predictor::new`] (or [`Predictor::set_threads`] later) starts helper threads that live as long
//! as the predictor, and each works only while the calling thread waits for it or works beside it:
//! - in every `predict` of a model with the map autoencoder, one helper renders and encodes the second half of
//!   the frame's map-latent misses (in miss order) while the calling thread does the first half, and the calling
//!   thread waits for it before the network runs (work split over patches: each latent is computed whole by one
//!   thread);
//! - in the network itself, every matrix product of at least 1 M multiply-adds is cut by rows, and every GATv2
//!   aggregation over enough edges by destinations: the calling thread computes the first part, a second helper
//!   the rest (src/cpu/split.rs; work split over output rows). If that
//!   helper has not taken its part by the time the calling thread is done with its own, the calling thread
//!   computes it too, so a busy second core costs at most the wake-up, never a wait for a thread that has not
//!   started.
//!
//! Every output row is computed by one thread with the same kernels and the same reduction order, so the
//! forecasts are bit-identical to one thread's (tests/predictor.rs). The helpers are not pinned (pin the process
//! or give the calling thread a real-time priority as the vehicle's scheduling requires); a second thread is
//! worth it only with a core to spare. Nothing is allocated after [`Predictor::new`], on any thread
//! (tests/predictor.rs counts the calling thread's allocations; the helpers' loops hold no allocating call);
//! [`Predictor::memory`] gives the sizes of its buffers, the helpers' included.

use std::fmt;
use std::path::Path;
use std::time::Instant;

use trajgraph_core::config::ModelConfig;
use trajgraph_core::model::ForwardError;
use trajgraph_core::schema::NodeType;

use crate::backend::Backend;
use crate::cpu::GemmKind;
use crate::engine::{graph_input, Engine, EngineError};
use crate::latent_helper::{Helper, Pending};
use crate::map::anchor_table::{settings_of, AnchorSettings};
use crate::map::compiled::CompiledMap;
use crate::map::osm::MapError;
use crate::map::raster::{render_patch, PatchScratch, PatchSpec};
use crate::ranking::{rank_modes, RankError, RankScratch, Ranking};
use crate::scene::builder::{BuilderOptions, GraphBuilder};
use crate::scene::history::{FrameReport, HistoryOptions};
use crate::scene::{AgentState, Frame, SceneError};
use crate::weights::{Weights, WeightsError};

/// Sizes and policies of a [`Predictor`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PredictorOptions {
    /// Most agents per type (road-bound, non-road-bound) in one prediction.
    pub max_agents: [usize; 2],
    /// Most tracks followed at once (agents seen in the last two seconds).
    pub max_tracks: usize,
    /// Most map segments in one graph (the 190 m crop).
    pub max_map_nodes: usize,
    /// Entries of the map-latent cache (MA variant); 0 turns reuse off (every patch rendered and encoded every
    /// frame). Raised to at least twice the agent nodes of one frame when not 0.
    pub latent_cache: usize,
    /// 1, or 2 for helper threads that share the map-latent work and the network's large matrix products (module
    /// docs: who owns them, what they do).
    pub threads: usize,
    /// The executor of the network: [`Backend::Cpu`], or [`Backend::Wgpu`] (feature `wgpu`: the network and the
    /// map latents on a Vulkan device, one thread only; docs/gpu.md). A backend this build lacks, or no Vulkan
    /// adapter, makes [`Predictor::new`] fail with [`PredictorError::Engine`]. On wgpu the forecasts match the CPU
    /// backend's within the parity tolerance, not bit for bit, and frames are not allocation-free (wgpu allocates
    /// per submission).
    pub backend: Backend,
    /// The order of each agent's modes in [`Forecasts`]: by probability (the default, the benchmarks'
    /// convention) or by expected displacement ([`Ranking::ExpectedAde`], for a planner that takes the first
    /// mode or few; [`crate::ranking`]). Changeable later with [`Predictor::set_ranking`].
    pub ranking: Ranking,
    /// For [`Predictor::open`] with a Lanelet2 OSM file as the map: the origin LAT,LON of the UTM frame it is
    /// projected to (`None`: the nodes' `local_x`/`local_y` tags, as the C ABI's `has_origin = 0`). Map packs
    /// store their own frame and ignore it.
    pub osm_origin: Option<(f64, f64)>,
    /// The CPU backend's matrix-product kernels (`None`: the fastest this CPU supports; one it does not support
    /// falls back to that). Every kernel set gives the same forecast bits (docs/reliability.md, promise 2): a
    /// replay may force the portable kernels and still get the car's forecasts.
    pub kernels: Option<GemmKind>,
}

impl Default for PredictorOptions {
    fn default() -> Self {
        PredictorOptions {
            max_agents: [64, 64],
            max_tracks: 512,
            max_map_nodes: 4096,
            latent_cache: 8 * 128 * 5,
            threads: 1,
            backend: Backend::Cpu,
            ranking: Ranking::Probability,
            osm_origin: None,
            kernels: None,
        }
    }
}

/// Why a predictor could not be made or could not predict. Every variant says what and where.
#[derive(Debug)]
pub enum PredictorError {
    /// The weight file was refused.
    Weights(WeightsError),
    /// The map pack was refused.
    Map(MapError),
    /// The weights do not bind to the engine.
    Engine(EngineError),
    /// The map pack has no anchor table for the model's anchor settings (`[length_m, lane_change_gap_m,
    /// blend_samples, simplify_tol_m]`): recompile it with `trajgraph map compile --config <the model>`.
    AnchorTable {
        model: AnchorSettings,
        pack: Option<AnchorSettings>,
    },
    /// The map pack's segments are not the length the model was trained with.
    SegmentLength { model_m: f64, pack_m: f64 },
    /// An option is out of range.
    Options(&'static str),
    /// A frame or a graph was refused (time not increasing, duplicate ids, a capacity, no agents).
    Scene(SceneError),
    /// The network refused its input (a capacity or an index; a bug if it happens).
    Forward(ForwardError),
    /// The network gave a non-finite value for this track: no forecast is returned for the frame.
    NonFinite { track_id: i64 },
    /// A helper thread of a two-thread predictor could not be started, or the map-latent one panicked (a bug).
    Helper(&'static str),
    /// The modes could not be ranked (their shape does not match the ranking's scratch; a bug if it happens).
    Ranking(RankError),
}

impl fmt::Display for PredictorError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PredictorError::Weights(e) => write!(f, "weights: {e}"),
            PredictorError::Map(e) => write!(f, "map: {e}"),
            PredictorError::Engine(e) => write!(f, "engine: {e}"),
            PredictorError::AnchorTable { model, pack } => write!(
                f,
                "the map pack has {} but the model's anchor settings are {model:?} ([length_m, \
                 lane_change_gap_m, blend_samples, simplify_tol_m]); recompile the map with \
                 `trajgraph map compile --config <the model's .tgw or .json>`",
                match pack {
                    Some(p) => format!("an anchor table for {p:?}"),
                    None => "no anchor table".to_string(),
                }
            ),
            PredictorError::SegmentLength { model_m, pack_m } => write!(
                f,
                "the map pack's segments are at most {pack_m} m, the model's {model_m} m; recompile the map"
            ),
            PredictorError::Options(what) => write!(f, "options: {what}"),
            PredictorError::Scene(e) => write!(f, "{e}"),
            PredictorError::Forward(e) => write!(f, "forward pass: {e}"),
            PredictorError::NonFinite { track_id } => write!(
                f,
                "the network gave a non-finite output for track {track_id} (weights or input out of range); \
                 no forecast for this frame"
            ),
            PredictorError::Helper(what) => write!(f, "helper thread: {what}"),
            PredictorError::Ranking(e) => write!(f, "ranking the modes: {e}"),
        }
    }
}

impl std::error::Error for PredictorError {}

impl From<SceneError> for PredictorError {
    fn from(e: SceneError) -> Self {
        PredictorError::Scene(e)
    }
}

impl From<ForwardError> for PredictorError {
    fn from(e: ForwardError) -> Self {
        PredictorError::Forward(e)
    }
}

/// What happened to the agents of a pushed frame.
pub type PushReport = FrameReport;

/// One point of a forecast: map frame, metres and radians (heading of travel, counter-clockwise from +x).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub heading: f64,
}

#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct AgentInfo {
    track_id: i64,
    kind: Option<NodeType>,
    class: u16,
    now: Pose,
}

/// The forecasts of the last [`Predictor::predict`]: per agent, K modes in the predictor's [`Ranking`] (by default
/// by probability, descending; ties: the lower model mode first), each a path of `future_steps` poses at `step_s`
/// intervals after the frame time.
#[derive(Clone, Debug, Default)]
pub struct Forecasts {
    timestamp_us: i64,
    k: usize,
    steps: usize,
    step_s: f64,
    dropped: usize,
    outside_crop: usize,
    map_nodes: usize,
    agents: Vec<AgentInfo>,
    /// `[agent][rank]`.
    prob: Vec<f32>,
    /// `[agent][rank]`: the model's mode index.
    mode: Vec<u16>,
    /// `[agent][rank][step]`.
    poses: Vec<Pose>,
    /// `[agent][rank]` ranges into `anchor_ids` (rb agents with anchors; empty otherwise).
    anchor_ptr: Vec<(u32, u32)>,
    anchor_ids: Vec<i64>,
    classes: crate::config::ClassTable,
}

/// One agent's forecast, borrowed from [`Forecasts`].
#[derive(Clone, Copy, Debug)]
pub struct AgentForecast<'a> {
    f: &'a Forecasts,
    i: usize,
}

/// One mode of an agent's forecast.
#[derive(Clone, Copy, Debug)]
pub struct Mode<'a> {
    pub probability: f32,
    /// The model's mode index (for rb agents: the anchor head).
    pub model_mode: usize,
    /// `future_steps` poses, map frame.
    pub path: &'a [Pose],
    /// Lanelet ids of the anchor path behind this mode (rb agents; negative: driven against the lanelet's
    /// direction); empty without an anchor.
    pub anchor_lanelets: &'a [i64],
}

impl Forecasts {
    fn with_capacity(
        cfg: &ModelConfig,
        classes: crate::config::ClassTable,
        agents: usize,
        anchor_ids: usize,
    ) -> Forecasts {
        let (k, steps) = (cfg.num_modes as usize, cfg.future_steps as usize);
        Forecasts {
            timestamp_us: 0,
            k,
            steps,
            step_s: f64::from(cfg.step_s),
            dropped: 0,
            outside_crop: 0,
            map_nodes: 0,
            agents: Vec::with_capacity(agents),
            prob: Vec::with_capacity(agents * k),
            mode: Vec::with_capacity(agents * k),
            poses: Vec::with_capacity(agents * k * steps),
            anchor_ptr: Vec::with_capacity(agents * k),
            anchor_ids: Vec::with_capacity(anchor_ids),
            classes,
        }
    }

    fn clear(&mut self) {
        self.agents.clear();
        self.prob.clear();
        self.mode.clear();
        self.poses.clear();
        self.anchor_ptr.clear();
        self.anchor_ids.clear();
        self.dropped = 0;
    }

    /// The frame time, microseconds.
    pub fn timestamp_us(&self) -> i64 {
        self.timestamp_us
    }

    /// Agents with a forecast.
    pub fn len(&self) -> usize {
        self.agents.len()
    }

    pub fn is_empty(&self) -> bool {
        self.agents.is_empty()
    }

    /// Modes per agent.
    pub fn num_modes(&self) -> usize {
        self.k
    }

    /// Poses per mode, and the time between them (s).
    pub fn steps(&self) -> (usize, f64) {
        (self.steps, self.step_s)
    }

    /// Agents left out of the frame because a type had more than the capacity.
    pub fn dropped(&self) -> usize {
        self.dropped
    }

    /// Agents left out because they are outside the scene's crop: the tracked agents did not fit in one crop, and
    /// these were farther than half a crop from the focus (or from the median of all agents); a far ghost
    /// detection is left out this way instead of moving the crop off the traffic.
    pub fn outside_crop(&self) -> usize {
        self.outside_crop
    }

    /// Map nodes (lane segments) in this frame's graph: 0 means the agents were forecast without map context.
    pub fn map_nodes(&self) -> usize {
        self.map_nodes
    }

    pub fn agent(&self, i: usize) -> AgentForecast<'_> {
        assert!(i < self.len(), "agent {i} of {}", self.len());
        AgentForecast { f: self, i }
    }

    pub fn iter(&self) -> impl Iterator<Item = AgentForecast<'_>> {
        (0..self.len()).map(move |i| AgentForecast { f: self, i })
    }
}

impl<'a> AgentForecast<'a> {
    pub fn track_id(&self) -> i64 {
        self.f.agents[self.i].track_id
    }

    /// Road-bound (vehicles) or non-road-bound (walkers, cyclists).
    pub fn kind(&self) -> NodeType {
        self.f.agents[self.i].kind.unwrap_or(NodeType::Rb)
    }

    /// The class name the track was pushed with.
    pub fn class(&self) -> &'a str {
        self.f.classes.name(self.f.agents[self.i].class)
    }

    /// The agent's pose at the frame time (heading: of travel, or its yaw when slow).
    pub fn now(&self) -> Pose {
        self.f.agents[self.i].now
    }

    /// Mode `rank` (0 = first in the predictor's ranking: by default the most probable).
    pub fn mode(&self, rank: usize) -> Mode<'a> {
        let f = self.f;
        let at = self.i * f.k + rank;
        let (lo, hi) = f.anchor_ptr[at];
        Mode {
            probability: f.prob[at],
            model_mode: usize::from(f.mode[at]),
            path: &f.poses[at * f.steps..(at + 1) * f.steps],
            anchor_lanelets: &f.anchor_ids[lo as usize..hi as usize],
        }
    }

    pub fn modes(&self) -> impl Iterator<Item = Mode<'a>> + 'a {
        let me = *self;
        (0..self.f.k).map(move |r| me.mode(r))
    }
}

/// Seconds spent in each stage of the last [`Predictor::predict`] (and `push` for the history).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageTimes {
    pub push: f64,
    /// Graph building: history sampling, map crop and edges, agent-map edges, SSG, anchors.
    pub graph: f64,
    /// Rendering the patches that missed the latent cache.
    pub patches: f64,
    /// Encoding them (map encoder).
    pub encode: f64,
    /// The network after the map encoder.
    pub forward: f64,
    /// Converting to map-frame forecasts and checking them.
    pub output: f64,
}

impl StageTimes {
    pub const NAMES: [&'static str; 6] =
        ["push", "graph", "patches", "encode", "forward", "output"];

    pub fn values(&self) -> [f64; 6] {
        [
            self.push,
            self.graph,
            self.patches,
            self.encode,
            self.forward,
            self.output,
        ]
    }

    pub fn total(&self) -> f64 {
        self.values().iter().sum()
    }
}

/// Multiply-adds of the matrix products of the last [`Predictor::predict`] ([`crate::engine::Engine::last_macs`]):
/// the work that its encode and forward times can be held against the FMA peak with (`trajgraph predict
/// --stream` prints both). Both are 0 on the wgpu backend, whose kernels are not counted.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FrameWork {
    /// The map encoder on the frame's patches that missed the latent cache, on both threads.
    pub encode_macs: u64,
    /// The network after the map encoder.
    pub forward_macs: u64,
}

/// Map-latent reuse of the last frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CacheStats {
    /// Agent nodes of the frame.
    pub nodes: usize,
    /// Of those, latents taken from the cache.
    pub hits: usize,
}

/// Bytes of the predictor's large buffers, all allocated in [`Predictor::new`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MemoryReport {
    /// The engine's arenas, outputs and derived weights, its kernels' packing scratch and the weight panel cache
    /// they reserve (`CpuGemm::cache_weights`: about 1.1 x the weights and derived weights; the INTERACTION
    /// model's 48 MB, of which 22 MB are written in its first frame).
    pub engine: usize,
    /// The weight file (mapped or read).
    pub weights: usize,
    /// The map-latent cache, the per-frame patch and latent buffers, and the helper thread's engine (`threads:
    /// 2`).
    pub latents: usize,
    /// The map's anchor table.
    pub anchor_table: usize,
    /// The forecast buffers and the ranking's scratch.
    pub forecasts: usize,
}

impl MemoryReport {
    pub fn total(&self) -> usize {
        self.engine + self.weights + self.latents + self.anchor_table + self.forecasts
    }
}

const EMPTY: u32 = u32::MAX;

/// Map latents keyed by the bits of a world pose `(x, y, heading)`: open addressing with linear probing over a
/// table twice the entry capacity; when a frame could overflow it, the most recently used half is kept. Which
/// entries are evicted changes only what is recomputed, never a value.
struct LatentCache {
    latent: usize,
    cap: usize,
    table: Vec<u32>,
    keys: Vec<[u64; 3]>,
    stamp: Vec<u64>,
    z: Vec<f32>,
    len: usize,
    frame: u64,
    order: Vec<u32>,
}

impl LatentCache {
    /// Bytes [`LatentCache::new`] reserves for `cap` entries of `latent` floats (saturating): the latents, keys,
    /// stamps, order and the hash table (at most 4 slots an entry).
    fn reserved_bytes(cap: usize, latent: usize) -> u64 {
        let per_entry = 4 * latent as u64 + 24 + 8 + 4 + 4 * 4;
        (cap as u64).saturating_mul(per_entry)
    }

    fn new(cap: usize, latent: usize) -> LatentCache {
        let slots = (2 * cap).next_power_of_two().max(2);
        LatentCache {
            latent,
            cap,
            table: vec![EMPTY; slots],
            keys: vec![[0; 3]; cap],
            stamp: vec![0; cap],
            z: vec![0.0; cap * latent],
            len: 0,
            frame: 0,
            order: Vec::with_capacity(cap),
        }
    }

    fn bytes(&self) -> usize {
        4 * (self.table.len() + self.z.len() + self.order.capacity()) + 32 * self.cap
    }

    fn hash(key: &[u64; 3]) -> u64 {
        let mut h = 0x9e37_79b9_7f4a_7c15u64;
        for &k in key {
            h = (h ^ k).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            h ^= h >> 31;
        }
        h
    }

    /// The table slot holding `key`, or the empty slot where it would go.
    fn probe(&self, key: &[u64; 3]) -> usize {
        let mask = self.table.len() - 1;
        let mut i = (Self::hash(key) as usize) & mask;
        loop {
            let e = self.table[i];
            if e == EMPTY || self.keys[e as usize] == *key {
                return i;
            }
            i = (i + 1) & mask;
        }
    }

    /// Starts a frame that will look up at most `nodes` keys: makes room so that every miss can be inserted.
    fn begin_frame(&mut self, nodes: usize) {
        self.frame += 1;
        if self.len + nodes <= self.cap {
            return;
        }
        // Keep the most recently used entries, at most half the capacity (and room for this frame).
        let keep = (self.cap / 2).min(self.cap.saturating_sub(nodes));
        self.order.clear();
        self.order.extend(0..self.len as u32);
        let stamp = &self.stamp;
        self.order
            .sort_unstable_by(|&a, &b| stamp[b as usize].cmp(&stamp[a as usize]).then(a.cmp(&b)));
        self.order.truncate(keep);
        self.order.sort_unstable();
        self.table.fill(EMPTY);
        for (new, &old) in self.order.iter().enumerate() {
            let (old, new) = (old as usize, new);
            if old != new {
                self.keys[new] = self.keys[old];
                self.stamp[new] = self.stamp[old];
                self.z.copy_within(
                    old * self.latent..(old + 1) * self.latent,
                    new * self.latent,
                );
            }
        }
        self.len = self.order.len();
        for e in 0..self.len {
            let slot = self.probe(&self.keys[e]);
            self.table[slot] = e as u32;
        }
    }

    fn get(&mut self, key: &[u64; 3]) -> Option<&[f32]> {
        let e = self.table[self.probe(key)];
        if e == EMPTY {
            return None;
        }
        self.stamp[e as usize] = self.frame;
        let l = self.latent;
        Some(&self.z[e as usize * l..(e as usize + 1) * l])
    }

    /// Inserts a latent (room was made by `begin_frame`); a key already present is left as it is.
    fn insert(&mut self, key: [u64; 3], z: &[f32]) {
        let slot = self.probe(&key);
        if self.table[slot] != EMPTY || self.len == self.cap {
            return;
        }
        let e = self.len;
        self.len += 1;
        self.table[slot] = e as u32;
        self.keys[e] = key;
        self.stamp[e] = self.frame;
        self.z[e * self.latent..(e + 1) * self.latent].copy_from_slice(z);
    }
}

/// Per-frame map-latent work: which node needs which latent, the patches of the misses.
struct Latents {
    cache: Option<LatentCache>,
    spec: PatchSpec,
    patch_bytes: usize,
    latent: usize,
    /// `[type][node][latent]`: the frame's latents, handed to the network.
    z: [Vec<f32>; 2],
    /// Misses of this frame: (type, node, pose key), their patches and latents.
    misses: Vec<(usize, usize, [u64; 3])>,
    /// The misses' world poses `(x, y, heading)`, in miss order.
    poses: Vec<[f64; 3]>,
    patches: Vec<u8>,
    miss_z: Vec<f32>,
    scratch: PatchScratch,
    stats: CacheStats,
    /// The second thread of `threads: 2`.
    helper: Option<Helper>,
}

/// The streaming predictor (see the module docs).
pub struct Predictor {
    builder: GraphBuilder,
    engine: Engine,
    latents: Option<Latents>,
    forecasts: Forecasts,
    ranking: Ranking,
    rank_scratch: RankScratch,
    order: Vec<usize>,
    heading_now: Vec<f64>,
    times: StageTimes,
    work: FrameWork,
    pushed: bool,
}

const THREADS_1_OR_2: &str = "threads must be 1 or 2";

impl Predictor {
    /// A predictor for `map` (a compiled pack with the anchor table for the model's settings) and `weights`.
    pub fn new(
        map: CompiledMap,
        weights: Weights,
        opts: PredictorOptions,
    ) -> Result<Predictor, PredictorError> {
        let cfg = *weights.config();
        let file = weights.config_file().clone();
        if opts.max_agents[0] + opts.max_agents[1] == 0
            || opts.max_tracks == 0
            || opts.max_map_nodes == 0
        {
            return Err(PredictorError::Options(
                "max_agents, max_tracks and max_map_nodes must be positive",
            ));
        }
        // The map-latent cache's entries (latent floats, key, stamps, table slots), before anything is allocated.
        if cfg.map_ae {
            let bytes = LatentCache::reserved_bytes(opts.latent_cache, cfg.latent_dim());
            if bytes > crate::scene::MAX_RESERVED_BYTES {
                return Err(PredictorError::Scene(SceneError::TooLarge {
                    what: "the map-latent cache (latent_cache entries)",
                    bytes,
                }));
            }
        }
        // Checked here too so that a bad count fails before anything is allocated.
        if !(1..=2).contains(&opts.threads) {
            return Err(PredictorError::Options(THREADS_1_OR_2));
        }
        // The second thread encodes patches and splits products on the CPU; on the wgpu backend the device
        // does that work, and CPU latents beside device latents would break the bit-identity of 1 and 2 threads.
        if opts.threads == 2 && opts.backend != Backend::Cpu {
            return Err(PredictorError::Options(
                "threads 2 is for the cpu backend; the wgpu backend runs the network on its device",
            ));
        }
        if cfg.anchors && !map.anchors.matches(&cfg.graph.anchors) {
            return Err(PredictorError::AnchorTable {
                model: settings_of(&cfg.graph.anchors),
                pack: map.anchors.settings,
            });
        }
        if map.segment_max_m != cfg.graph.segment_max_m {
            return Err(PredictorError::SegmentLength {
                model_m: cfg.graph.segment_max_m,
                pack_m: map.segment_max_m,
            });
        }
        let steps = cfg.history_steps as usize;
        let bopts = BuilderOptions {
            agents: opts.max_agents,
            map_nodes: opts.max_map_nodes,
            history: HistoryOptions {
                max_tracks: opts.max_tracks,
                ..HistoryOptions::default()
            },
            render_patches: false,
            ..BuilderOptions::default()
        };
        let builder = GraphBuilder::new(map, &file, bopts)?;
        let max_lanelets = builder
            .anchor_table()
            .anchors
            .iter()
            .map(|a| a.lanelet_ids.len())
            .max()
            .unwrap_or(0);
        let kernels = opts.kernels.unwrap_or_else(GemmKind::detect);
        let engine = Engine::build(weights, builder.capacity(), opts.backend, kernels)
            .map_err(PredictorError::Engine)?;
        let nodes = [0, 1].map(|t| opts.max_agents[t] * steps);
        let latents = cfg.map_ae.then(|| {
            let me = &cfg.map_encoder;
            let patch_bytes = (me.channels * me.patch_px * me.patch_px / 8) as usize;
            let latent = cfg.latent_dim();
            let all = nodes[0] + nodes[1];
            Latents {
                cache: (opts.latent_cache > 0)
                    .then(|| LatentCache::new(opts.latent_cache.max(2 * all), latent)),
                spec: PatchSpec {
                    px: me.patch_px as usize,
                    size_m: f64::from(me.patch_m),
                    channels: me.channels as usize,
                },
                patch_bytes,
                latent,
                z: nodes.map(|n| vec![0.0; n * latent]),
                misses: Vec::with_capacity(all),
                poses: Vec::with_capacity(all),
                patches: vec![0; all * patch_bytes],
                miss_z: vec![0.0; all * latent],
                scratch: PatchScratch::with_capacity(4096),
                stats: CacheStats::default(),
                helper: None,
            }
        });
        let agents = opts.max_agents[0] + opts.max_agents[1];
        let k = cfg.num_modes as usize;
        let forecasts = Forecasts::with_capacity(
            &cfg,
            builder.history().classes().clone(),
            agents,
            opts.max_agents[0] * k * max_lanelets,
        );
        let mut p = Predictor {
            builder,
            engine,
            latents,
            forecasts,
            ranking: opts.ranking,
            rank_scratch: RankScratch::new(k),
            order: vec![0; k],
            heading_now: vec![0.0; agents],
            times: StageTimes::default(),
            work: FrameWork::default(),
            pushed: false,
        };
        p.set_threads(opts.threads)?;
        Ok(p)
    }

    /// Changes the thread count after [`Predictor::new`]: 2 starts the helper threads of
    /// [`PredictorOptions::threads`] (allocating their buffers), 1 stops and joins them. Forecasts are the same
    /// bits either way. Meant for set-up (the C ABI's `tg_predictor_set_threads`), not for the frame loop:
    /// starting threads allocates.
    pub fn set_threads(&mut self, threads: usize) -> Result<(), PredictorError> {
        match threads {
            1 => {
                self.engine.stop_split_rows();
                if let Some(l) = &mut self.latents {
                    l.helper = None;
                }
            }
            2 => {
                self.engine
                    .split_rows()
                    .map_err(|_| PredictorError::Helper("could not start the row-split thread"))?;
                if let Some(l) = &mut self.latents {
                    if l.helper.is_none() {
                        // Either both helpers run or neither: a failure leaves the predictor on one thread.
                        let started = self
                            .engine
                            .encoder_twin()
                            .map_err(PredictorError::Engine)
                            .and_then(|twin| Helper::start(twin, l.spec, l.patch_bytes, l.latent));
                        match started {
                            Ok(h) => l.helper = Some(h),
                            Err(e) => {
                                self.engine.stop_split_rows();
                                return Err(e);
                            }
                        }
                    }
                }
            }
            _ => return Err(PredictorError::Options(THREADS_1_OR_2)),
        }
        Ok(())
    }

    /// 1, or 2 while the helper threads run.
    pub fn threads(&self) -> usize {
        if self.engine.split_rows_running() {
            2
        } else {
            1
        }
    }

    /// [`Predictor::new`] from files: a map, a pack (`.tgm`, validated completely) or a Lanelet2 OSM file
    /// (compiled in memory with the model's anchor table, projected with [`PredictorOptions::osm_origin`]), and
    /// a weight file (`.tgw`, read and validated completely; see [`Weights::open`]). Files are told apart by their
    /// first bytes: a file of another kind (a checkpoint as the weights, the weights as the map) is an error that
    /// says what it is and what was expected.
    pub fn open(
        map: &Path,
        weights: &Path,
        opts: PredictorOptions,
    ) -> Result<Predictor, PredictorError> {
        let w = Weights::open(weights).map_err(PredictorError::Weights)?;
        let m = crate::map::open_for_model(map, opts.osm_origin, &w.config().graph.anchors)
            .map_err(PredictorError::Map)?;
        Predictor::new(m, w, opts)
    }

    pub fn config(&self) -> &ModelConfig {
        self.engine.config()
    }

    /// The map's origin (latitude, longitude of its UTM frame) as the pack or OSM compile recorded it; `None` for
    /// a map in the OSM file's own `local_x`/`local_y` frame. An integrator checks it against the frame its
    /// perception reports positions in: a pack compiled about another origin is silently metres off.
    pub fn map_origin(&self) -> Option<(f64, f64)> {
        self.builder.map().origin
    }

    /// The model's identity: the weight file's checksum (CRC-64 of its contents, as `trajgraph inspect` prints it)
    /// and its configuration's name.
    pub fn model_identity(&self) -> (u64, &str) {
        let w = self.engine.weights();
        (w.checksum(), w.config_file().name.as_str())
    }

    /// Over capacity, keep the agents nearest to this map-frame point (the ego vehicle); `None`: the centre of
    /// all agents.
    pub fn set_focus(&mut self, focus: Option<[f64; 2]>) {
        self.builder.set_focus(focus);
    }

    /// Forgets every track (a new drive); the map tables and the latent cache stay.
    pub fn reset(&mut self) {
        self.builder.reset();
        self.pushed = false;
    }

    /// Adds the tracked objects of one frame. A frame not newer than the previous one, or with a repeated id, is
    /// refused and changes nothing.
    pub fn push(&mut self, frame: &Frame<'_>) -> Result<PushReport, PredictorError> {
        self.push_with(frame.timestamp_us, frame.agents.len(), |i| frame.agents[i])
    }

    /// [`Predictor::push`] over `n` agents given by `agent(i)`, for agents that are not a slice of [`AgentState`]
    /// (the C ABI reads its callers' arrays in place): `agent` is called several times per agent and must give
    /// the same state each time.
    pub fn push_with<'a>(
        &mut self,
        timestamp_us: i64,
        n: usize,
        agent: impl Fn(usize) -> AgentState<'a>,
    ) -> Result<PushReport, PredictorError> {
        let t = Instant::now();
        let r = self.builder.push_with(timestamp_us, n, agent)?;
        self.times.push = t.elapsed().as_secs_f64();
        self.pushed = true;
        Ok(r)
    }

    /// Forecasts for the agents of the latest frame. Allocation-free.
    pub fn predict(&mut self) -> Result<&Forecasts, PredictorError> {
        if !self.pushed {
            return Err(SceneError::NoFrame.into());
        }
        self.forecasts.clear();
        self.work = FrameWork::default();
        let t0 = Instant::now();
        self.builder.build()?;
        let t1 = Instant::now();
        self.times.graph = (t1 - t0).as_secs_f64();
        self.map_latents()?;
        let t3 = Instant::now();
        let g = self.builder.graph();
        let mut input = graph_input(g, self.engine.config());
        if let Some(l) = &self.latents {
            input.rb.z_map = &l.z[0][..g.rb.num_nodes() * l.latent];
            input.nrb.z_map = &l.z[1][..g.nrb.num_nodes() * l.latent];
        }
        if let Err(e) = self.engine.forward(&input) {
            return Err(match e {
                ForwardError::NonFiniteOutput { ty, agent } => {
                    let nodes = if ty == NodeType::Rb { &g.rb } else { &g.nrb };
                    match nodes.track_id.get(agent) {
                        Some(&track_id) => PredictorError::NonFinite { track_id },
                        None => PredictorError::Forward(e),
                    }
                }
                e => PredictorError::Forward(e),
            });
        }
        let t4 = Instant::now();
        self.times.forward = (t4 - t3).as_secs_f64();
        self.work.forward_macs = self.engine.last_macs().map_or(0, |m| m.forward);
        self.fill_forecasts()?;
        self.times.output = t4.elapsed().as_secs_f64();
        Ok(&self.forecasts)
    }

    /// The latents of every agent node: cached ones copied, the others rendered and encoded (with `threads: 2`
    /// the second half of the misses on the helper thread).
    fn map_latents(&mut self) -> Result<(), PredictorError> {
        let Some(l) = &mut self.latents else {
            self.times.patches = 0.0;
            self.times.encode = 0.0;
            return Ok(());
        };
        let t0 = Instant::now();
        let nodes = self.builder.nodes();
        l.misses.clear();
        l.poses.clear();
        l.stats = CacheStats {
            nodes: nodes.len(),
            hits: 0,
        };
        if let Some(c) = &mut l.cache {
            c.begin_frame(nodes.len());
        }
        let lat = l.latent;
        for n in nodes {
            let (t, i) = (n.ty.index(), n.index as usize);
            let key = [
                n.state.x.to_bits(),
                n.state.y.to_bits(),
                n.heading.to_bits(),
            ];
            if let Some(z) = l.cache.as_mut().and_then(|c| c.get(&key)) {
                l.z[t][i * lat..(i + 1) * lat].copy_from_slice(z);
                l.stats.hits += 1;
                continue;
            }
            l.misses.push((t, i, key));
            l.poses.push([n.state.x, n.state.y, n.heading]);
        }
        let (m, pb) = (l.misses.len(), l.patch_bytes);
        // The calling thread's share: all of it on one thread, the first half (rounded up) with the helper.
        let mine = match &l.helper {
            Some(_) if m >= 2 => m - m / 2,
            _ => m,
        };
        let (patches_mine, patches_theirs) = l.patches[..m * pb].split_at_mut(mine * pb);
        let (z_mine, z_theirs) = l.miss_z[..m * lat].split_at_mut(mine * lat);
        let map = self.builder.map();
        let pending = match &l.helper {
            Some(h) if mine < m => Some(h.post(map, &l.poses[mine..], patches_theirs, z_theirs)),
            _ => None,
        };
        let prims = map.primitives();
        for (k, p) in l.poses[..mine].iter().enumerate() {
            render_patch(
                &prims,
                &l.spec,
                [p[0], p[1]],
                p[2],
                &mut patches_mine[k * pb..(k + 1) * pb],
                &mut l.scratch,
            );
        }
        let t1 = Instant::now();
        let own = if mine > 0 {
            self.engine
                .encode_patches(patches_mine, z_mine)
                .map(|()| self.engine.last_macs().map_or(0, |m| m.encode))
        } else {
            Ok(0)
        };
        // The helper is waited for before anything else: its buffers are ours again only then.
        let helped = pending.map_or(Ok(0), Pending::finish);
        self.work.encode_macs = own? + helped?;
        for (j, &(t, i, key)) in l.misses.iter().enumerate() {
            let z = &l.miss_z[j * lat..(j + 1) * lat];
            l.z[t][i * lat..(i + 1) * lat].copy_from_slice(z);
            if let Some(c) = &mut l.cache {
                c.insert(key, z);
            }
        }
        self.times.patches = (t1 - t0).as_secs_f64();
        self.times.encode = t1.elapsed().as_secs_f64();
        Ok(())
    }

    fn fill_forecasts(&mut self) -> Result<(), PredictorError> {
        let cfg = *self.engine.config();
        let (k, steps) = (cfg.num_modes as usize, cfg.future_steps as usize);
        let g = self.builder.graph();
        let o = g.origin.unwrap_or([0.0, 0.0]);
        let f = &mut self.forecasts;
        f.timestamp_us = self.builder.time_us();
        f.dropped = self.builder.report().dropped_agents;
        f.outside_crop = self.builder.report().outside_crop;
        f.map_nodes = self.builder.report().map_nodes;
        // Heading now of every agent: its tau = 0 node's (velocity direction, or yaw when slow).
        let na = [g.rb.num_agents(), g.nrb.num_agents()];
        for n in self.builder.nodes().iter().filter(|n| n.state.tau == 0) {
            let at = if n.ty == NodeType::Rb { 0 } else { na[0] } + n.agent as usize;
            self.heading_now[at] = n.heading;
        }
        let pred = self.engine.prediction();
        let table = self.builder.anchor_table();
        let selected = &self.builder.anchors().selected;
        for (t, p) in [(NodeType::Rb, &pred.rb), (NodeType::Nrb, &pred.nrb)] {
            let a = g.agents(t);
            for i in 0..a.num_agents() {
                let id = a.track_id[i];
                let cur = a.x[a.cur[i] as usize];
                let now_xy = [f64::from(cur[0]) + o[0], f64::from(cur[1]) + o[1]];
                let at = if t == NodeType::Rb { 0 } else { na[0] } + i;
                let heading = self.heading_now[at];
                f.agents.push(AgentInfo {
                    track_id: id,
                    kind: Some(t),
                    class: self.builder.history().class_of(id).unwrap_or(0),
                    now: Pose {
                        x: now_xy[0],
                        y: now_xy[1],
                        heading,
                    },
                });
                // Finite: the engine refuses a non-finite output (predict maps it to NonFinite).
                let prob = &p.prob[i * k..(i + 1) * k];
                let traj = &p.traj[i * k * steps * 2..(i + 1) * k * steps * 2];
                rank_modes(
                    self.ranking,
                    prob,
                    traj,
                    steps,
                    &mut self.rank_scratch,
                    &mut self.order,
                )
                .map_err(PredictorError::Ranking)?;
                for &m in &self.order {
                    f.prob.push(prob[m]);
                    f.mode.push(m as u16);
                    let mut prev = [now_xy[0], now_xy[1]];
                    let mut h = heading;
                    for s in 0..steps {
                        let q = &traj[(m * steps + s) * 2..(m * steps + s) * 2 + 2];
                        let xy = [f64::from(q[0]) + o[0], f64::from(q[1]) + o[1]];
                        // Heading of travel; kept from the step before while (nearly) standing.
                        if libm::hypot(xy[0] - prev[0], xy[1] - prev[1]) > HEADING_MIN_STEP_M {
                            h = libm::atan2(xy[1] - prev[1], xy[0] - prev[0]);
                        }
                        f.poses.push(Pose {
                            x: xy[0],
                            y: xy[1],
                            heading: h,
                        });
                        prev = xy;
                    }
                    let lo = f.anchor_ids.len() as u32;
                    if t == NodeType::Rb {
                        if let Some(Some(ai)) = selected.get(i * k + m) {
                            f.anchor_ids
                                .extend_from_slice(&table.anchors[*ai as usize].lanelet_ids);
                        }
                    }
                    f.anchor_ptr.push((lo, f.anchor_ids.len() as u32));
                }
            }
        }
        Ok(())
    }

    /// Changes the order of the modes from the next [`Predictor::predict`] on (no allocation; any time).
    pub fn set_ranking(&mut self, ranking: Ranking) {
        self.ranking = ranking;
    }

    /// The order of the modes ([`PredictorOptions::ranking`]).
    pub fn ranking(&self) -> Ranking {
        self.ranking
    }

    /// The forecasts of the last successful [`Predictor::predict`].
    pub fn forecasts(&self) -> &Forecasts {
        &self.forecasts
    }

    /// Stage times of the last push and predict.
    pub fn times(&self) -> &StageTimes {
        &self.times
    }

    /// Multiply-adds of the last predict's matrix products.
    pub fn work(&self) -> FrameWork {
        self.work
    }

    /// Map-latent reuse of the last predict (zero without the map encoder).
    pub fn cache_stats(&self) -> CacheStats {
        self.latents
            .as_ref()
            .map_or(CacheStats::default(), |l| l.stats)
    }

    /// The graph builder (its last graph, timings and reports).
    pub fn builder(&self) -> &GraphBuilder {
        &self.builder
    }

    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    /// Sizes of the large buffers (see [`MemoryReport`]).
    pub fn memory(&self) -> MemoryReport {
        let f = &self.forecasts;
        MemoryReport {
            engine: self.engine.arena_bytes(),
            weights: self.engine.weights().file_len(),
            latents: self.latents.as_ref().map_or(0, |l| {
                l.cache.as_ref().map_or(0, LatentCache::bytes)
                    + 4 * (l.z[0].len() + l.z[1].len() + l.miss_z.len())
                    + l.patches.len()
                    + l.helper.as_ref().map_or(0, |h| h.engine_bytes)
            }),
            anchor_table: self.builder.anchor_table().heap_bytes(),
            forecasts: f.agents.capacity() * std::mem::size_of::<AgentInfo>()
                + 6 * f.prob.capacity()
                + f.poses.capacity() * std::mem::size_of::<Pose>()
                + 8 * (f.anchor_ptr.capacity() + f.anchor_ids.capacity())
                + self.rank_scratch.heap_bytes(),
        }
    }
}

/// A forecast step shorter than this keeps the heading of the step before (no direction from a standstill).
pub const HEADING_MIN_STEP_M: f64 = 0.05;
