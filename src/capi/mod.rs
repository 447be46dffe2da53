//! The C ABI over [`Predictor`] (feature `capi`): what C and C++ vehicle software links.
//!
//! The header `src/capi/trajgraph.h` is generated from this file by cbindgen (tests/capi.rs fails when the
//! checked-in header is stale; `TRAJGRAPH_BLESS=1 cargo test --release --features capi --test capi` rewrites it);
//! `src/capi/trajgraph.hpp` is a C++ RAII wrapper over it. docs/integration.md is the integrator's guide.
//!
//! ```text
//! tg_options_default(&o);  tg_predictor_open(map, weights, &o, &p)     once, at start-up (allocates)
//! loop: tg_predictor_push(p, t_us, agents, n, &report)                 every frame
//!       tg_predictor_predict(p, &frame)                                 forecasts kept inside p
//!       tg_forecast_agent(p, i, &agent); tg_forecast_mode(p, i, rank, &mode, path, cap, ids, cap)
//! tg_predictor_destroy(p)
//! ```
//!
//! Rules of the boundary:
//! - Every function returns a [`TgStatus`]; on failure `tg_last_error()` gives a message (this thread's last
//!   error, NUL-terminated UTF-8, valid until the thread's next failing call). Nothing is written to an output
//!   argument on failure, except the sizes that `TG_STATUS_BUFFER_TOO_SMALL` reports.
//! - No panic crosses the boundary: every entry point runs inside `catch_unwind`. A caught panic (a bug) returns
//!   `TG_STATUS_PANIC` and poisons the handle it ran on: every later call on that handle returns
//!   `TG_STATUS_POISONED` (its state may be half-updated), and only `tg_predictor_destroy` is still valid.
//!   Builds with `panic = "abort"` abort instead, which is what a safety-rated integration should choose.
//! - A handle is used by one thread at a time (the caller serialises); it may move between threads.
//! - No allocation in push, predict or the read calls after the predictor was made (a pushed frame is read in
//!   place; tests/capi.rs counts).

// `Failure` carries the predictor's error by value: reporting a failure allocates nothing (the message goes into a
// fixed thread-local buffer), at the cost of a large `Err` variant.
#![allow(clippy::result_large_err)]

use std::cell::UnsafeCell;
use std::ffi::{c_char, CStr, CString};
use std::fmt::Write as _;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::sync::atomic::{AtomicU8, Ordering};

use trajgraph_core::schema::NodeType;

use crate::predictor::{Predictor, PredictorError, PredictorOptions};
use crate::ranking::Ranking;
use crate::scene::{AgentState, SceneError};
use crate::weights::Weights;

/// What a call did. 0 is success; every other value names a class of failure (the message says what and where).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TgStatus {
    Ok = 0,
    /// A null pointer, a string that is not UTF-8, an option out of range.
    InvalidArgument = 1,
    /// A file could not be read.
    Io = 2,
    /// The weight file was refused (format, checksum, values).
    Weights = 3,
    /// The map pack or OSM file was refused, or does not fit the model (anchor table, segment length).
    Map = 4,
    /// The weights do not bind to the engine.
    Engine = 5,
    /// The frame is not newer than the previous one (nothing changed).
    TimeNotIncreasing = 6,
    /// Two agents of one frame share a track id (nothing changed).
    DuplicateId = 7,
    /// A buffer sized at creation would overflow (raise the options' capacities).
    Capacity = 8,
    /// No agent of a modelled class in the latest frame.
    NoAgents = 9,
    /// `tg_predictor_predict` before any successful push.
    NoFrame = 10,
    /// The network gave a non-finite value: no forecast for this frame.
    NonFinite = 11,
    /// A caller buffer is too small; the sizes needed were written.
    BufferTooSmall = 12,
    /// An agent index or mode rank beyond the last forecasts.
    OutOfRange = 13,
    /// An earlier call on this handle panicked; only destroy is valid.
    Poisoned = 14,
    /// A bug inside the library (a caught panic); the handle is poisoned.
    Panic = 15,
    /// Another thread is in a call on this handle right now (a caller bug: one thread at a time per handle);
    /// nothing was done.
    InUse = 16,
    /// A helper thread could not be started (`tg_predictor_set_threads`); the handle goes on with one thread.
    Thread = 17,
}

/// Capacities and policies of a predictor; fill with `tg_options_default` and change what you need.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TgOptions {
    /// Most road-bound agents (vehicles) in one prediction.
    pub max_rb_agents: u32,
    /// Most non-road-bound agents (walkers, cyclists) in one prediction.
    pub max_nrb_agents: u32,
    /// Most tracks followed at once (agents seen in the last two seconds). A push may hold any number of agents:
    /// the `max_tracks` nearest the focus are tracked, the rest counted in the push report's `untracked`.
    pub max_tracks: u32,
    /// Most map segments in one graph.
    pub max_map_nodes: u32,
    /// Entries of the map-latent cache (models with the map autoencoder); 0 turns reuse off.
    pub latent_cache: u32,
    /// For `.osm` maps given to `tg_predictor_open` only: non-zero to project with `origin_lat`/`origin_lon`
    /// (degrees, UTM); zero to use the nodes' `local_x`/`local_y` tags.
    pub has_origin: u32,
    pub origin_lat: f64,
    pub origin_lon: f64,
}

/// One tracked object of a frame: map frame, metres, m/s, radians.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct TgAgentState {
    /// Stable over frames.
    pub track_id: i64,
    /// NUL-terminated UTF-8 class name (`car`, `pedestrian/bicycle`, `vehicle.car`, ...), read during the call only.
    pub class_name: *const c_char,
    pub x: f64,
    pub y: f64,
    pub vx: f64,
    pub vy: f64,
    /// Walkers and cyclists may pass NaN for yaw, length and width (unknown).
    pub yaw: f64,
    pub length: f64,
    pub width: f64,
}

/// What happened to the agents of a pushed frame.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TgPushReport {
    pub accepted: u32,
    /// Classes the model does not know (ignored).
    pub unknown_class: u32,
    /// Agents with a non-finite or implausible value (left out of the frame).
    pub invalid: u32,
    /// Agents beyond `max_tracks` in this frame, the farthest from the focus (not tracked; the frame is used).
    pub untracked: u32,
    /// Agents farther than 50 m from every map segment (left out of the frame: no map context to forecast with).
    pub off_map: u32,
    /// Of `invalid`: known tracks whose position jumped farther than 150 m/s (+5 m) allows since their last
    /// observation (left out of this frame; the track keeps its history).
    pub jumped: u32,
    /// Known tracks restarted: two observations in a row agreed with each other but not with the track's history
    /// (an id switch, two tracks swapping ids); the first was counted in `jumped` the frame before.
    pub restarted: u32,
    /// 1 when the interval since the previous frame is under 5 ms or over 2 s (timestamps not in µs?), else 0.
    pub implausible_interval: u32,
    /// Microseconds since the previous frame (0 for the first frame).
    pub interval_us: i64,
}

/// The result of a predict.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TgFrameInfo {
    pub timestamp_us: i64,
    /// Agents with a forecast (indices `0 .. num_agents` for `tg_forecast_agent`).
    pub num_agents: u32,
    /// Agents left out because a type had more than its capacity (the ones farthest from the focus).
    pub dropped: u32,
    /// Agents left out because they are outside the scene's crop (the agents did not fit in one crop and these
    /// were farther than half a crop from the focus, or from the median of all agents: a far ghost detection).
    pub outside_crop: u32,
    /// Map nodes (lane segments) in the graph; 0: the agents were forecast without map context.
    pub map_nodes: u32,
}

/// A pose of a forecast: map frame, metres, heading of travel in radians (counter-clockwise from +x).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TgPose {
    pub x: f64,
    pub y: f64,
    pub heading: f64,
}

/// One agent of the last forecasts.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct TgAgentForecast {
    pub track_id: i64,
    /// 0: road-bound (vehicles), 1: non-road-bound (walkers, cyclists).
    pub kind: u32,
    /// Modes (all agents have the same number, in the predictor's ranking: by default by probability, descending;
    /// `tg_predictor_set_ranking`).
    pub num_modes: u32,
    /// Poses per mode.
    pub steps: u32,
    /// Seconds between poses (the first pose is `step_s` after the frame time).
    pub step_s: f64,
    /// The pose at the frame time.
    pub now: TgPose,
    /// NUL-terminated class name as the model's class table spells it; valid while the predictor lives.
    pub class_name: *const c_char,
}

/// One mode of an agent's forecast.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TgMode {
    pub probability: f32,
    /// The model's mode index (for road-bound agents: the anchor head).
    pub model_mode: u32,
    /// Poses of the path (the `path` buffer must hold this many).
    pub steps: u32,
    /// How many lanelet ids the anchor path behind the mode has (0 without an anchor); `tg_forecast_mode` writes
    /// the ids themselves (negative: driven against the lanelet's direction) into its `lanelets` buffer.
    pub num_anchor_lanelets: u32,
}

/// Sizes of a predictor.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TgInfo {
    pub max_rb_agents: u32,
    pub max_nrb_agents: u32,
    pub max_tracks: u32,
    pub num_modes: u32,
    pub steps: u32,
    pub step_s: f64,
    /// Bytes of the predictor's large buffers (engine arenas, weights, caches, forecasts).
    pub memory_bytes: u64,
    /// 1 when the map has a geographic origin (`origin_lat`, `origin_lon`: its UTM frame), 0 for a map in the OSM
    /// file's `local_x`/`local_y` frame. Check it against the frame perception reports in: a pack compiled about
    /// another origin is silently metres off.
    pub has_origin: u32,
    pub origin_lat: f64,
    pub origin_lon: f64,
    /// The weight file's checksum (CRC-64, as `trajgraph inspect` prints it): which model this handle runs.
    pub weights_checksum: u64,
}

/// An opaque predictor handle. Every call checks it first: a pointer that is not a handle, a destroyed handle
/// (`tg_predictor_destroy` frees the predictor and keeps this small header, so a late call reads valid memory and
/// is refused), and a handle another thread is using at that moment are refused with a status, never a crash.
pub struct TgPredictor {
    /// [`HANDLE_MAGIC`] for every handle this library made.
    magic: u64,
    /// [`IDLE`], [`BUSY`] (a call is running) or [`DESTROYED`].
    state: AtomicU8,
    /// The predictor; `None` once destroyed. Only the call that moved `state` from IDLE to BUSY touches it.
    live: UnsafeCell<Option<Box<Live>>>,
}

/// What a handle holds while it lives.
struct Live {
    inner: Predictor,
    opts: PredictorOptions,
    /// The class table's names, NUL-terminated, by class index.
    class_names: Vec<CString>,
    poisoned: bool,
}

const HANDLE_MAGIC: u64 = 0x5447_5052_4544_0001; // "TGPRED", 1
const IDLE: u8 = 1;
const BUSY: u8 = 2;
const DESTROYED: u8 = 3;

/// Destroyed handles' headers (24 bytes each), kept reachable so that leak checkers do not report them.
static GRAVEYARD: std::sync::Mutex<Vec<usize>> = std::sync::Mutex::new(Vec::new());

fn new_handle(live: Live) -> *mut TgPredictor {
    Box::into_raw(Box::new(TgPredictor {
        magic: HANDLE_MAGIC,
        state: AtomicU8::new(IDLE),
        live: UnsafeCell::new(Some(Box::new(live))),
    }))
}

/// Claims the handle for one call: checks the pointer, the magic and the state, and moves IDLE to BUSY.
fn claim<'h>(p: *const TgPredictor) -> Result<&'h TgPredictor, TgStatus> {
    // SAFETY: the caller passes null or a pointer this library returned (checked by the magic below; a
    // destroyed handle's header stays allocated).
    let Some(h) = (unsafe { p.as_ref() }) else {
        return Err(fail(
            TgStatus::InvalidArgument,
            format_args!("the predictor handle is null"),
        ));
    };
    if h.magic != HANDLE_MAGIC {
        return Err(fail(
            TgStatus::InvalidArgument,
            format_args!(
                "not a predictor handle (a pointer tg_predictor_open/_create did not return)"
            ),
        ));
    }
    match h
        .state
        .compare_exchange(IDLE, BUSY, Ordering::Acquire, Ordering::Relaxed)
    {
        Ok(_) => Ok(h),
        Err(DESTROYED) => Err(fail(
            TgStatus::InvalidArgument,
            format_args!("the predictor handle was destroyed"),
        )),
        Err(_) => Err(fail(
            TgStatus::InUse,
            format_args!(
                "the predictor handle is in use by another call right now (one thread at a time per handle)"
            ),
        )),
    }
}

/// The C ABI's version: bumped on every incompatible change of a function or a struct.
pub const TG_ABI_VERSION: u32 = 2;

const VERSION: &CStr =
    match CStr::from_bytes_with_nul(concat!(env!("CARGO_PKG_VERSION"), "\0").as_bytes()) {
        Ok(s) => s,
        Err(_) => panic!("version string"),
    };

/// The library's version, e.g. "0.1.0" (static storage).
#[no_mangle]
pub extern "C" fn tg_version() -> *const c_char {
    VERSION.as_ptr()
}

/// [`TG_ABI_VERSION`] of the library linked (compare with the header's).
#[no_mangle]
pub extern "C" fn tg_abi_version() -> u32 {
    TG_ABI_VERSION
}

/// This thread's last error message (NUL-terminated; empty if none). Valid until this thread's next failing call.
#[no_mangle]
pub extern "C" fn tg_last_error() -> *const c_char {
    LAST_ERROR.with(|b| b.as_ptr().cast())
}

/// Fills `opts` with the defaults (64 + 64 agents, 512 tracks, 4096 map segments, the default latent cache, no
/// origin).
///
/// # Safety
/// `opts` is null or points to writable memory for a `TgOptions`.
#[no_mangle]
pub unsafe extern "C" fn tg_options_default(opts: *mut TgOptions) -> TgStatus {
    guard(|| {
        let out = out_ptr(opts, "opts")?;
        let d = PredictorOptions::default();
        put(
            out,
            TgOptions {
                max_rb_agents: to_u32(d.max_agents[0]),
                max_nrb_agents: to_u32(d.max_agents[1]),
                max_tracks: to_u32(d.max_tracks),
                max_map_nodes: to_u32(d.max_map_nodes),
                latent_cache: to_u32(d.latent_cache),
                has_origin: 0,
                origin_lat: 0.0,
                origin_lon: 0.0,
            },
        );
        Ok(())
    })
}

/// A predictor from files: a map pack (`.tgm`) or a Lanelet2 OSM file (`.osm`: compiled in memory with its anchor
/// table, seconds on a large map; compile it once with `trajgraph map compile` to start in milliseconds), and a
/// weight file (`.tgw`, read and validated completely). `opts` may be null (defaults). On success `*out` owns the
/// predictor; free it with `tg_predictor_destroy`.
///
/// # Safety
/// `map_path` and `weights_path` are NUL-terminated strings; `opts` is null or points to a `TgOptions`; `out`
/// points to writable memory for a pointer.
#[no_mangle]
pub unsafe extern "C" fn tg_predictor_open(
    map_path: *const c_char,
    weights_path: *const c_char,
    opts: *const TgOptions,
    out: *mut *mut TgPredictor,
) -> TgStatus {
    guard(|| {
        let out = out_ptr(out, "out")?;
        let map_path = Path::new(c_str(map_path, "map_path")?);
        let weights_path = Path::new(c_str(weights_path, "weights_path")?);
        let o = options(opts)?;
        let weights = Weights::open(weights_path).map_err(PredictorError::Weights)?;
        let origin = (o.has_origin != 0).then_some((o.origin_lat, o.origin_lon));
        let map = crate::map::open_for_model(map_path, origin, &weights.config().graph.anchors)
            .map_err(PredictorError::Map)?;
        put(out, new_handle(make(map, weights, &o)?));
        Ok(())
    })
}

/// A predictor from caller memory: a map pack's bytes and a weight file's bytes (both validated completely and
/// copied; the caller may free or unmap them when the call returns). `opts` may be null (defaults).
///
/// # Safety
/// `map` points to `map_len` readable bytes, `weights` to `weights_len`; `opts` is null or points to a
/// `TgOptions`; `out` points to writable memory for a pointer.
#[no_mangle]
pub unsafe extern "C" fn tg_predictor_create(
    map: *const u8,
    map_len: usize,
    weights: *const u8,
    weights_len: usize,
    opts: *const TgOptions,
    out: *mut *mut TgPredictor,
) -> TgStatus {
    guard(|| {
        let out = out_ptr(out, "out")?;
        let map = bytes(map, map_len, "map")?;
        let weights = bytes(weights, weights_len, "weights")?;
        let o = options(opts)?;
        let weights = Weights::from_bytes(weights).map_err(PredictorError::Weights)?;
        let map = crate::map::pack::from_bytes(map).map_err(PredictorError::Map)?;
        put(out, new_handle(make(map, weights, &o)?));
        Ok(())
    })
}

/// Frees a predictor (null is ignored). The handle is invalid afterwards.
///
/// # Safety
/// `p` is null or a handle from `tg_predictor_open`/`tg_predictor_create` not yet destroyed.
#[no_mangle]
pub unsafe extern "C" fn tg_predictor_destroy(p: *mut TgPredictor) {
    if p.is_null() {
        return;
    }
    // A second destroy, a foreign pointer or a handle in use by another thread: refused (the message says which),
    // nothing freed twice.
    let Ok(h) = claim(p) else { return };
    // SAFETY: this call holds the handle (state BUSY); nobody else touches `live`.
    let live = unsafe { (*h.live.get()).take() };
    h.state.store(DESTROYED, Ordering::Release);
    if let Ok(mut g) = GRAVEYARD.lock() {
        g.push(p as usize);
    }
    // Dropping frees memory only; a panic in a destructor would be a bug, and must not unwind into C.
    let _ = catch_unwind(AssertUnwindSafe(move || drop(live)));
}

/// Capacities and sizes of a predictor.
///
/// # Safety
/// `p` is a live handle; `info` points to writable memory for a `TgInfo`.
#[no_mangle]
pub unsafe extern "C" fn tg_predictor_info(p: *const TgPredictor, info: *mut TgInfo) -> TgStatus {
    with_handle_ref(p, |h| {
        let out = out_ptr(info, "info")?;
        let cfg = h.inner.config();
        put(
            out,
            TgInfo {
                max_rb_agents: to_u32(h.opts.max_agents[0]),
                max_nrb_agents: to_u32(h.opts.max_agents[1]),
                max_tracks: to_u32(h.opts.max_tracks),
                num_modes: cfg.num_modes,
                steps: cfg.future_steps,
                step_s: f64::from(cfg.step_s),
                memory_bytes: h.inner.memory().total() as u64,
                has_origin: u32::from(h.inner.map_origin().is_some()),
                origin_lat: h.inner.map_origin().map_or(0.0, |o| o.0),
                origin_lon: h.inner.map_origin().map_or(0.0, |o| o.1),
                weights_checksum: h.inner.model_identity().0,
            },
        );
        Ok(())
    })
}

/// Over capacity, keep the agents nearest to (x, y) in the map frame (the ego vehicle); `use_focus = 0`: the
/// centre of all agents (the default).
///
/// # Safety
/// `p` is a live handle.
#[no_mangle]
pub unsafe extern "C" fn tg_predictor_set_focus(
    p: *mut TgPredictor,
    use_focus: u32,
    x: f64,
    y: f64,
) -> TgStatus {
    with_handle(p, |h| {
        if use_focus != 0 && !(x.is_finite() && y.is_finite()) {
            return Err(Failure::Arg(format!("focus ({x}, {y}) is not finite")));
        }
        h.inner.set_focus((use_focus != 0).then_some([x, y]));
        Ok(())
    })
}

/// 1 or 2 threads (default 1): with 2 the predictor starts helper threads that take half of each frame's map
/// patches and of its large matrix products and GATv2 aggregations; forecasts are the same bits either way
/// (`PredictorOptions::threads`, docs/predictor.md). 1 stops them. Call at set-up, not in the frame loop: starting
/// threads allocates. `TG_STATUS_INVALID_ARGUMENT` for another count.
///
/// # Safety
/// `p` is a live handle.
#[no_mangle]
pub unsafe extern "C" fn tg_predictor_set_threads(p: *mut TgPredictor, threads: u32) -> TgStatus {
    with_handle(p, |h| {
        if !(1..=2).contains(&threads) {
            return Err(Failure::Arg(format!("threads {threads}: must be 1 or 2")));
        }
        h.inner.set_threads(threads as usize)?;
        Ok(())
    })
}

/// `tg_predictor_set_ranking`: modes by probability, descending (the default).
pub const TG_RANKING_PROBABILITY: u32 = 0;
/// `tg_predictor_set_ranking`: modes by expected displacement under the network's own mixture (rank 0: the mode
/// with the least expected ADE; docs/predictor.md, "Ranking").
pub const TG_RANKING_EXPECTED_ADE: u32 = 1;

/// The order of each agent's modes from the next `tg_predictor_predict` on: `TG_RANKING_PROBABILITY` (the default)
/// or `TG_RANKING_EXPECTED_ADE` (for a planner that takes the first mode or few). The modes and their
/// probabilities are the same under both; only `rank` in `tg_forecast_mode` changes meaning. Any time, no
/// allocation. `TG_STATUS_INVALID_ARGUMENT` for another value.
///
/// # Safety
/// `p` is a live handle.
#[no_mangle]
pub unsafe extern "C" fn tg_predictor_set_ranking(p: *mut TgPredictor, ranking: u32) -> TgStatus {
    with_handle(p, |h| {
        let r = match ranking {
            TG_RANKING_PROBABILITY => Ranking::Probability,
            TG_RANKING_EXPECTED_ADE => Ranking::ExpectedAde,
            _ => {
                return Err(Failure::Arg(format!(
                    "ranking {ranking}: must be TG_RANKING_PROBABILITY (0) or TG_RANKING_EXPECTED_ADE (1)"
                )))
            }
        };
        h.inner.set_ranking(r);
        Ok(())
    })
}

/// Forgets every track (a new drive); the map tables and the latent cache stay.
///
/// # Safety
/// `p` is a live handle.
#[no_mangle]
pub unsafe extern "C" fn tg_predictor_reset(p: *mut TgPredictor) -> TgStatus {
    with_handle(p, |h| {
        h.inner.reset();
        Ok(())
    })
}

/// Adds the tracked objects of one frame (`timestamp_us` strictly increasing). A refused frame changes nothing.
/// `report` may be null.
///
/// # Safety
/// `p` is a live handle; `agents` points to `n` `TgAgentState`s (may be null when `n` is 0) whose `class_name`s
/// are NUL-terminated strings; `report` is null or writable.
#[no_mangle]
pub unsafe extern "C" fn tg_predictor_push(
    p: *mut TgPredictor,
    timestamp_us: i64,
    agents: *const TgAgentState,
    n: usize,
    report: *mut TgPushReport,
) -> TgStatus {
    with_handle(p, |h| {
        let src: &[TgAgentState] = if n == 0 {
            &[]
        } else if agents.is_null() {
            return Err(Failure::Arg(format!("agents is null with n = {n}")));
        } else {
            // SAFETY: the caller guarantees `n` readable TgAgentStates at `agents`.
            unsafe { std::slice::from_raw_parts(agents, n) }
        };
        // Every class string is checked before anything changes; the frame is then read in place.
        for (i, a) in src.iter().enumerate() {
            if let Err(e) = c_str(a.class_name, "class_name") {
                return Err(Failure::Arg(format!(
                    "agent {i} (track {}): {}",
                    a.track_id,
                    e.message()
                )));
            }
        }
        let agent = |i: usize| {
            let a = &src[i];
            AgentState {
                id: a.track_id,
                // Checked above: never the empty class (which no class table holds).
                class: c_str(a.class_name, "class_name").unwrap_or(""),
                x: a.x,
                y: a.y,
                vx: a.vx,
                vy: a.vy,
                yaw: a.yaw,
                length: a.length,
                width: a.width,
            }
        };
        let pushed = h
            .inner
            .push_with(timestamp_us, n, agent)
            .map_err(Failure::from);
        let r = pushed?;
        if !report.is_null() {
            put(
                report,
                TgPushReport {
                    accepted: to_u32(r.accepted),
                    unknown_class: to_u32(r.unknown_class),
                    invalid: to_u32(r.invalid),
                    untracked: to_u32(r.untracked),
                    off_map: to_u32(r.off_map),
                    jumped: to_u32(r.jumped),
                    restarted: to_u32(r.restarted),
                    implausible_interval: u32::from(r.implausible_interval),
                    interval_us: r.interval_us,
                },
            );
        }
        Ok(())
    })
}

/// Forecasts for the agents of the latest frame, kept inside the predictor until the next predict. `frame` may be
/// null.
///
/// # Safety
/// `p` is a live handle; `frame` is null or writable.
#[no_mangle]
pub unsafe extern "C" fn tg_predictor_predict(
    p: *mut TgPredictor,
    frame: *mut TgFrameInfo,
) -> TgStatus {
    with_handle(p, |h| {
        let f = h.inner.predict()?;
        let info = TgFrameInfo {
            timestamp_us: f.timestamp_us(),
            num_agents: to_u32(f.len()),
            dropped: to_u32(f.dropped()),
            outside_crop: to_u32(f.outside_crop()),
            map_nodes: to_u32(f.map_nodes()),
        };
        if !frame.is_null() {
            put(frame, info);
        }
        Ok(())
    })
}

/// Agent `agent` of the last forecasts.
///
/// # Safety
/// `p` is a live handle; `out` points to writable memory for a `TgAgentForecast`.
#[no_mangle]
pub unsafe extern "C" fn tg_forecast_agent(
    p: *const TgPredictor,
    agent: usize,
    out: *mut TgAgentForecast,
) -> TgStatus {
    with_handle_ref(p, |h| {
        let out = out_ptr(out, "out")?;
        let f = h.inner.forecasts();
        if agent >= f.len() {
            return Err(Failure::Range(format!(
                "agent {agent} of {} forecasts",
                f.len()
            )));
        }
        let a = f.agent(agent);
        let now = a.now();
        let (steps, step_s) = f.steps();
        let class = h
            .inner
            .builder()
            .history()
            .classes()
            .index_of(a.class())
            .and_then(|i| h.class_names.get(usize::from(i)))
            .map_or(EMPTY.as_ptr(), |c| c.as_ptr());
        put(
            out,
            TgAgentForecast {
                track_id: a.track_id(),
                kind: u32::from(a.kind() == NodeType::Nrb),
                num_modes: to_u32(f.num_modes()),
                steps: to_u32(steps),
                step_s,
                now: TgPose {
                    x: now.x,
                    y: now.y,
                    heading: now.heading,
                },
                class_name: class,
            },
        );
        Ok(())
    })
}

/// Mode `rank` (0 = first in the ranking: by default the most probable; `tg_predictor_set_ranking`) of agent
/// `agent`: its summary into `mode`, its `steps` poses into `path` and its anchor lanelet ids into `anchors`.
/// `path`/`anchors` may be null with capacity 0 to ask for the sizes only; a buffer smaller than needed gives
/// `TG_STATUS_BUFFER_TOO_SMALL` with `mode` filled (the sizes).
///
/// # Safety
/// `p` is a live handle; `mode` is writable; `path` holds `path_cap` `TgPose`s and `anchors` `anchors_cap` ids
/// (either may be null when its capacity is 0).
#[no_mangle]
pub unsafe extern "C" fn tg_forecast_mode(
    p: *const TgPredictor,
    agent: usize,
    rank: usize,
    mode: *mut TgMode,
    path: *mut TgPose,
    path_cap: usize,
    anchors: *mut i64,
    anchors_cap: usize,
) -> TgStatus {
    with_handle_ref(p, |h| {
        let out = out_ptr(mode, "mode")?;
        let f = h.inner.forecasts();
        if agent >= f.len() || rank >= f.num_modes() {
            return Err(Failure::Range(format!(
                "agent {agent} rank {rank} of {} agents x {} modes",
                f.len(),
                f.num_modes()
            )));
        }
        let m = f.agent(agent).mode(rank);
        put(
            out,
            TgMode {
                probability: m.probability,
                model_mode: to_u32(m.model_mode),
                steps: to_u32(m.path.len()),
                num_anchor_lanelets: to_u32(m.anchor_lanelets.len()),
            },
        );
        let want_path = !(path.is_null() && path_cap == 0);
        let want_anchors = !(anchors.is_null() && anchors_cap == 0);
        if (want_path && (path.is_null() || path_cap < m.path.len()))
            || (want_anchors && (anchors.is_null() || anchors_cap < m.anchor_lanelets.len()))
        {
            return Err(Failure::Small(format!(
                "path holds {path_cap} poses and anchors {anchors_cap} ids; the mode has {} and {}",
                m.path.len(),
                m.anchor_lanelets.len()
            )));
        }
        if want_path {
            // SAFETY: `path` holds at least `path_cap >= m.path.len()` writable TgPoses (checked above).
            let dst = unsafe { std::slice::from_raw_parts_mut(path, m.path.len()) };
            for (d, s) in dst.iter_mut().zip(m.path) {
                *d = TgPose {
                    x: s.x,
                    y: s.y,
                    heading: s.heading,
                };
            }
        }
        if want_anchors && !m.anchor_lanelets.is_empty() {
            // SAFETY: `anchors` holds at least `anchors_cap >= len` writable ids (checked above).
            let dst = unsafe { std::slice::from_raw_parts_mut(anchors, m.anchor_lanelets.len()) };
            dst.copy_from_slice(m.anchor_lanelets);
        }
        Ok(())
    })
}

// ---- internals ----

static EMPTY: &CStr = c"";

const ERROR_BYTES: usize = 1024;

thread_local! {
    /// This thread's last error, NUL-terminated (fixed size: reporting an error never allocates).
    static LAST_ERROR: std::cell::RefCell<[u8; ERROR_BYTES]> = const { std::cell::RefCell::new([0; ERROR_BYTES]) };
}

/// A failure inside a call, before it becomes a status and a message.
enum Failure {
    Predictor(PredictorError),
    Arg(String),
    Range(String),
    Small(String),
}

impl From<PredictorError> for Failure {
    fn from(e: PredictorError) -> Self {
        Failure::Predictor(e)
    }
}

impl Failure {
    fn status(&self) -> TgStatus {
        use crate::weights::WeightsError;
        match self {
            Failure::Arg(_) => TgStatus::InvalidArgument,
            Failure::Range(_) => TgStatus::OutOfRange,
            Failure::Small(_) => TgStatus::BufferTooSmall,
            Failure::Predictor(e) => match e {
                PredictorError::Weights(WeightsError::Io { .. }) => TgStatus::Io,
                PredictorError::Weights(_) => TgStatus::Weights,
                PredictorError::Map(crate::map::MapError::Io { .. }) => TgStatus::Io,
                PredictorError::Map(_)
                | PredictorError::AnchorTable { .. }
                | PredictorError::SegmentLength { .. } => TgStatus::Map,
                PredictorError::Engine(_) => TgStatus::Engine,
                PredictorError::Options(_) => TgStatus::InvalidArgument,
                PredictorError::Scene(s) => match s {
                    SceneError::TimeNotIncreasing { .. } => TgStatus::TimeNotIncreasing,
                    SceneError::DuplicateId { .. } => TgStatus::DuplicateId,
                    SceneError::Capacity { .. } => TgStatus::Capacity,
                    SceneError::NoAgents { .. } => TgStatus::NoAgents,
                    SceneError::NoFrame => TgStatus::NoFrame,
                    SceneError::TooLarge { .. } => TgStatus::InvalidArgument,
                },
                PredictorError::Forward(_) => TgStatus::Capacity,
                PredictorError::NonFinite { .. } => TgStatus::NonFinite,
                // Only a two-thread predictor has a helper; the C ABI makes one-thread predictors.
                PredictorError::Helper(_) => TgStatus::Thread,
                // The predictor sizes the ranking's scratch for its model: a bug if it happens.
                PredictorError::Ranking(_) => TgStatus::Panic,
            },
        }
    }

    fn message(&self) -> String {
        match self {
            Failure::Predictor(e) => e.to_string(),
            Failure::Arg(s) | Failure::Range(s) | Failure::Small(s) => s.clone(),
        }
    }
}

/// Writes `msg` as this thread's last error (truncated at a character boundary) and returns `status`.
fn fail(status: TgStatus, msg: std::fmt::Arguments<'_>) -> TgStatus {
    struct Fixed<'a> {
        buf: &'a mut [u8; ERROR_BYTES],
        len: usize,
    }
    impl std::fmt::Write for Fixed<'_> {
        fn write_str(&mut self, s: &str) -> std::fmt::Result {
            for ch in s.chars() {
                let mut tmp = [0u8; 4];
                let b = ch.encode_utf8(&mut tmp).as_bytes();
                if self.len + b.len() >= ERROR_BYTES {
                    return Err(std::fmt::Error);
                }
                self.buf[self.len..self.len + b.len()].copy_from_slice(b);
                self.len += b.len();
            }
            Ok(())
        }
    }
    LAST_ERROR.with(|cell| {
        let mut buf = cell.borrow_mut();
        let mut w = Fixed {
            buf: &mut buf,
            len: 0,
        };
        let _ = w.write_fmt(msg);
        let end = w.len;
        buf[end] = 0;
    });
    status
}

fn poisoned() -> TgStatus {
    fail(
        TgStatus::Poisoned,
        format_args!("the predictor is unusable after an internal error (a panic); destroy it"),
    )
}

fn panic_text(payload: &(dyn std::any::Any + Send)) -> &str {
    payload
        .downcast_ref::<&str>()
        .copied()
        .or_else(|| payload.downcast_ref::<String>().map(String::as_str))
        .unwrap_or("(no message)")
}

/// Runs `f`, turning its failure or panic into a status and this thread's message.
fn guard(f: impl FnOnce() -> Result<(), Failure>) -> TgStatus {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(())) => TgStatus::Ok,
        Ok(Err(e)) => fail(e.status(), format_args!("{}", e.message())),
        Err(payload) => fail(
            TgStatus::Panic,
            format_args!("internal error (please report): {}", panic_text(&*payload)),
        ),
    }
}

fn with_handle(p: *mut TgPredictor, f: impl FnOnce(&mut Live) -> Result<(), Failure>) -> TgStatus {
    let h = match claim(p) {
        Ok(h) => h,
        Err(s) => return s,
    };
    // SAFETY: this call holds the handle (state BUSY) until the store below; nobody else touches `live`.
    let live = unsafe { &mut *h.live.get() };
    let status = match live.as_deref_mut() {
        None => fail(
            TgStatus::InvalidArgument,
            format_args!("the predictor handle was destroyed"),
        ),
        Some(l) if l.poisoned => poisoned(),
        Some(l) => {
            let status = guard(|| f(&mut *l));
            if status == TgStatus::Panic {
                l.poisoned = true;
            }
            status
        }
    };
    h.state.store(IDLE, Ordering::Release);
    status
}

fn with_handle_ref(
    p: *const TgPredictor,
    f: impl FnOnce(&Live) -> Result<(), Failure>,
) -> TgStatus {
    let h = match claim(p) {
        Ok(h) => h,
        Err(s) => return s,
    };
    // SAFETY: this call holds the handle (state BUSY) until the store below.
    let live = unsafe { &*h.live.get() };
    let status = match live.as_deref() {
        None => fail(
            TgStatus::InvalidArgument,
            format_args!("the predictor handle was destroyed"),
        ),
        Some(l) if l.poisoned => poisoned(),
        // A panic in a read-only call leaves nothing half-updated: the handle stays usable.
        Some(l) => guard(|| f(l)),
    };
    h.state.store(IDLE, Ordering::Release);
    status
}

/// Checks an output pointer; write through it with [`put`] (the memory may be uninitialised).
fn out_ptr<T>(p: *mut T, what: &str) -> Result<*mut T, Failure> {
    if p.is_null() {
        return Err(Failure::Arg(format!("{what} is null")));
    }
    Ok(p)
}

fn put<T: Copy>(p: *mut T, v: T) {
    // SAFETY: `p` passed `out_ptr` (non-null) and the caller guarantees writable memory for a T; `write` does not
    // read or drop what was there.
    unsafe { p.write(v) }
}

fn c_str<'a>(p: *const c_char, what: &str) -> Result<&'a str, Failure> {
    if p.is_null() {
        return Err(Failure::Arg(format!("{what} is null")));
    }
    // SAFETY: the caller passes a NUL-terminated string that outlives the call.
    let s = unsafe { CStr::from_ptr(p) };
    s.to_str()
        .map_err(|e| Failure::Arg(format!("{what} is not UTF-8 (byte {})", e.valid_up_to())))
}

fn bytes<'a>(p: *const u8, len: usize, what: &str) -> Result<&'a [u8], Failure> {
    if p.is_null() {
        return Err(Failure::Arg(format!("{what} is null")));
    }
    // SAFETY: the caller passes `len` readable bytes at `p`.
    Ok(unsafe { std::slice::from_raw_parts(p, len) })
}

fn options(p: *const TgOptions) -> Result<TgOptions, Failure> {
    // SAFETY: the caller passes null or a readable TgOptions.
    if let Some(o) = unsafe { p.as_ref() } {
        if o.has_origin != 0 && !(o.origin_lat.is_finite() && o.origin_lon.is_finite()) {
            return Err(Failure::Arg(format!(
                "origin ({}, {}) is not finite",
                o.origin_lat, o.origin_lon
            )));
        }
        return Ok(*o);
    }
    let mut d = TgOptions {
        max_rb_agents: 0,
        max_nrb_agents: 0,
        max_tracks: 0,
        max_map_nodes: 0,
        latent_cache: 0,
        has_origin: 0,
        origin_lat: 0.0,
        origin_lon: 0.0,
    };
    // SAFETY: `d` is a live local.
    unsafe { tg_options_default(&mut d) };
    Ok(d)
}

fn make(map: crate::map::CompiledMap, weights: Weights, o: &TgOptions) -> Result<Live, Failure> {
    let opts = PredictorOptions {
        max_agents: [o.max_rb_agents as usize, o.max_nrb_agents as usize],
        max_tracks: o.max_tracks as usize,
        max_map_nodes: o.max_map_nodes as usize,
        latent_cache: o.latent_cache as usize,
        // One thread at first; `tg_predictor_set_threads` starts the helpers (a `threads` field would change
        // TgOptions' layout).
        threads: 1,
        backend: crate::backend::Backend::Cpu,
        // `tg_predictor_set_ranking` changes it (a field would change TgOptions' layout).
        ranking: Ranking::Probability,
        // The map is compiled already (tg_predictor_open passes has_origin to map::open_for_model).
        osm_origin: None,
        // The fastest of this CPU: every kernel set gives the same bits.
        kernels: None,
    };
    let inner = Predictor::new(map, weights, opts)?;
    // The table iterates its names in ascending order, which is the order of its class indices.
    let class_names = inner
        .builder()
        .history()
        .classes()
        .iter()
        .map(|(name, _)| {
            CString::new(name).map_err(|_| Failure::Arg(format!("class name {name:?} holds a NUL")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Live {
        inner,
        opts,
        class_names,
        poisoned: false,
    })
}

fn to_u32(v: usize) -> u32 {
    u32::try_from(v).unwrap_or(u32::MAX)
}
