//! The helper thread of a two-thread [`Predictor`](crate::predictor::Predictor) (`PredictorOptions::threads` 2):
//! it renders and encodes the second half of each frame's map-latent misses while the calling thread does the
//! first half. The hand-off is a mutex and a condition variable made at start-up (no allocation per frame); the
//! buffers are lent by raw pointer for the duration of one job, which is why this module may use `unsafe`.

use std::sync::{Arc, Condvar, Mutex};

use trajgraph_core::model::ForwardError;

use crate::engine::Engine;
use crate::map::compiled::CompiledMap;
use crate::map::raster::{render_patch, PatchScratch, PatchSpec};
use crate::predictor::PredictorError;

/// The helper thread of `threads: 2`: renders and encodes its share of a frame's map-latent misses with an engine
/// of its own over the same weights ([`Engine::encoder_twin`]). Started in [`Predictor::new`], stopped and joined
/// when the predictor is dropped.
pub(crate) struct Helper {
    shared: Arc<HelperShared>,
    thread: Option<std::thread::JoinHandle<()>>,
    /// The helper engine's working memory, for [`Predictor::memory`].
    pub(crate) engine_bytes: usize,
}

struct HelperShared {
    job: Mutex<HelperJob>,
    wake: Condvar,
}

/// One frame's share for the helper: `n` poses in, `n` patches and latents out. The pointers are set by
/// [`Helper::post`] and are valid until [`Pending`] has seen the job done: the posting thread neither reads nor
/// writes what they point at in between, and the map is not changed while a frame is predicted.
struct HelperJob {
    posted: u64,
    done: u64,
    quit: bool,
    map: *const CompiledMap,
    poses: *const [f64; 3],
    patches: *mut u8,
    z: *mut f32,
    n: usize,
    /// `None`: the helper panicked.
    result: Option<Result<(), ForwardError>>,
    /// Multiply-adds of the last job's encoding ([`Engine::last_macs`]; 0 where not counted).
    macs: u64,
}

// SAFETY: the raw pointers are dereferenced only by the helper, between `post` and the completion `Pending`
// waits for, while the posting thread leaves those buffers and the map alone (see `HelperJob`).
unsafe impl Send for HelperJob {}

fn lock(m: &Mutex<HelperJob>) -> std::sync::MutexGuard<'_, HelperJob> {
    // A panic while the lock is held is caught in the helper before it can poison anything that matters: the
    // job's counters stay consistent.
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl Helper {
    pub(crate) fn start(
        mut engine: Engine,
        spec: PatchSpec,
        patch_bytes: usize,
        latent: usize,
    ) -> Result<Helper, PredictorError> {
        let shared = Arc::new(HelperShared {
            job: Mutex::new(HelperJob {
                posted: 0,
                done: 0,
                quit: false,
                map: std::ptr::null(),
                poses: std::ptr::null(),
                patches: std::ptr::null_mut(),
                z: std::ptr::null_mut(),
                n: 0,
                result: Some(Ok(())),
                macs: 0,
            }),
            wake: Condvar::new(),
        });
        let engine_bytes = engine.arena_bytes();
        let theirs = Arc::clone(&shared);
        let thread = std::thread::Builder::new()
            .name("trajgraph-latents".into())
            .spawn(move || {
                let mut scratch = PatchScratch::with_capacity(4096);
                let mut seen = 0u64;
                loop {
                    let (map, poses, patches, z, n) = {
                        let mut j = lock(&theirs.job);
                        while j.posted == seen && !j.quit {
                            j = theirs
                                .wake
                                .wait(j)
                                .unwrap_or_else(std::sync::PoisonError::into_inner);
                        }
                        if j.quit {
                            return;
                        }
                        seen = j.posted;
                        (j.map, j.poses, j.patches, j.z, j.n)
                    };
                    let work = std::panic::AssertUnwindSafe(|| {
                        // SAFETY: valid for this job until it is marked done (`HelperJob`); the slices do not
                        // overlap the poster's share.
                        let (map, poses, patches, z) = unsafe {
                            (
                                &*map,
                                std::slice::from_raw_parts(poses, n),
                                std::slice::from_raw_parts_mut(patches, n * patch_bytes),
                                std::slice::from_raw_parts_mut(z, n * latent),
                            )
                        };
                        let prims = map.primitives();
                        for (k, p) in poses.iter().enumerate() {
                            render_patch(
                                &prims,
                                &spec,
                                [p[0], p[1]],
                                p[2],
                                &mut patches[k * patch_bytes..(k + 1) * patch_bytes],
                                &mut scratch,
                            );
                        }
                        let r = engine.encode_patches(patches, z);
                        (r, engine.last_macs().map_or(0, |m| m.encode))
                    });
                    let (result, macs) = match std::panic::catch_unwind(work) {
                        Ok((r, macs)) => (Some(r), macs),
                        Err(_) => (None, 0),
                    };
                    let mut j = lock(&theirs.job);
                    j.result = result;
                    j.macs = macs;
                    j.done = seen;
                    theirs.wake.notify_all();
                }
            })
            .map_err(|_| PredictorError::Helper("could not start the map-latent thread"))?;
        Ok(Helper {
            shared,
            thread: Some(thread),
            engine_bytes,
        })
    }

    /// Hands the helper `poses` to render into `patches` and encode into `z`; the returned [`Pending`] waits for
    /// it (also when dropped, so the buffers are never left to the helper past this frame).
    pub(crate) fn post<'a>(
        &'a self,
        map: &CompiledMap,
        poses: &[[f64; 3]],
        patches: &mut [u8],
        z: &mut [f32],
    ) -> Pending<'a> {
        let mut j = lock(&self.shared.job);
        j.map = map;
        j.poses = poses.as_ptr();
        j.patches = patches.as_mut_ptr();
        j.z = z.as_mut_ptr();
        j.n = poses.len();
        j.posted += 1;
        self.shared.wake.notify_all();
        Pending {
            helper: self,
            waited: false,
        }
    }
}

impl Drop for Helper {
    fn drop(&mut self) {
        lock(&self.shared.job).quit = true;
        self.shared.wake.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// A job posted to the helper and not yet waited for.
pub(crate) struct Pending<'a> {
    helper: &'a Helper,
    waited: bool,
}

impl Pending<'_> {
    /// Waits for the job; its encoding's multiply-adds.
    fn wait(&mut self) -> Result<u64, PredictorError> {
        let shared = &self.helper.shared;
        let mut j = lock(&shared.job);
        while j.done != j.posted {
            j = shared
                .wake
                .wait(j)
                .unwrap_or_else(std::sync::PoisonError::into_inner);
        }
        self.waited = true;
        match j.result.replace(Ok(())) {
            Some(r) => r.map(|()| j.macs).map_err(PredictorError::Forward),
            None => Err(PredictorError::Helper(
                "the map-latent thread panicked (a bug)",
            )),
        }
    }

    pub(crate) fn finish(mut self) -> Result<u64, PredictorError> {
        self.wait()
    }
}

impl Drop for Pending<'_> {
    fn drop(&mut self) {
        if !self.waited {
            let _ = self.wait();
        }
    }
}
