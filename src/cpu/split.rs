//! Row splitting of large matrix products over two threads (`PredictorOptions::threads` 2, `Engine::split_rows`).
//!
//! A product's rows are independent: every output element is one reduction in a fixed order over its own row of
//! `A`, whatever rows are computed with it (the kernel suite's `check_row_independence` holds every kernel to it).
//! So a product of `m` rows can be cut at a row `h`: the calling thread computes rows `0..h`, a helper thread
//! rows `h..m`, and `C` holds the same bits as one thread's product.
//!
//! Hand-off: a mutex and two condition variables made at start-up (no allocation per product). The caller posts
//! the job, computes its own rows, then either finds the job still untaken and computes the rest itself, or
//! waits for the helper that took it. A helper that is slow to wake (the other core busy) therefore costs at
//! most the caller's own half, never a missed product. The operands are lent by raw pointer for the duration
//! of one job, which is why this module may use `unsafe`.

use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};

use trajgraph_core::kernels::conv::ConvGeom;
use trajgraph_core::kernels::gatv2::{gatv2_aggregate, GatOperands};
use trajgraph_core::kernels::gemm::{check_product, Gemm, Im2col, Lhs, Mat, MatMut};

use super::{CpuGemm, GemmKind};

/// Products with fewer multiply-adds stay on one thread: waking the helper (tens of microseconds) would cost
/// more than half of the product saves. (Under Miri, 4,096, so that tests/split_small.rs interprets split jobs
/// in seconds; the splitting logic is the same.)
pub const SPLIT_MIN_MACS: usize = if cfg!(miri) { 1 << 12 } else { 1 << 20 };

/// GATv2 aggregations with fewer edges times channels stay on one thread (512 edges at H = 128, about 0.2 M
/// floating-point operations; under Miri 1,024).
pub const GAT_SPLIT_MIN: usize = if cfg!(miri) { 1 << 10 } else { 1 << 16 };

/// Split points are multiples of this many rows (every kernel's tile height divides it), so both halves run full
/// tiles.
const ROW_QUANTUM: usize = 24;

/// `B` and the helper's rows of `C`, lent for one job.
#[derive(Clone, Copy)]
struct Lent {
    b: *const f32,
    b_len: usize,
    ldb: usize,
    c: *mut f32,
    c_len: usize,
    ldc: usize,
}

impl Lent {
    fn new(b: &[f32], ldb: usize, c: &mut [f32], ldc: usize) -> Lent {
        Lent {
            b: b.as_ptr(),
            b_len: b.len(),
            ldb,
            c: c.as_mut_ptr(),
            c_len: c.len(),
            ldc,
        }
    }

    /// # Safety
    /// The slices it was made from are alive and nobody else touches the `C` rows.
    unsafe fn parts<'a>(self) -> (&'a [f32], &'a mut [f32]) {
        // SAFETY: forwarded from the caller.
        unsafe {
            (
                std::slice::from_raw_parts(self.b, self.b_len),
                std::slice::from_raw_parts_mut(self.c, self.c_len),
            )
        }
    }
}

/// One lent product: the helper's rows only.
#[derive(Clone, Copy)]
enum Op {
    None,
    Dense {
        m: usize,
        n: usize,
        k: usize,
        a: *const f32,
        a_len: usize,
        lda: usize,
        out: Lent,
        accumulate: bool,
    },
    Indirect {
        m: usize,
        n: usize,
        taps: usize,
        ch: usize,
        input: *const f32,
        input_len: usize,
        offsets: *const u32,
        offsets_len: usize,
        img_rows: usize,
        img_stride: usize,
        out: Lent,
    },
    /// A GATv2 aggregation's later destinations: their operands (on the posting thread's stack) and their rows
    /// of the output, which start at destination `first_row`.
    Gat {
        ops: *const GatOperands<'static>,
        out: *mut f32,
        out_len: usize,
        first_row: usize,
    },
}

struct Job {
    posted: u64,
    /// Of `posted`, the GATv2 aggregations.
    gat_posted: u64,
    /// Of `posted`, the jobs the posting thread took back and computed itself (the helper had not started them).
    taken_back: u64,
    taken: u64,
    done: u64,
    /// The helper panicked on the last job it took (a bug): the caller computes those rows itself.
    failed: bool,
    quit: bool,
    op: Op,
}

// SAFETY: the pointers of `op` are dereferenced only by the helper, between taking the job and marking it done,
// while the posting thread waits and leaves those rows alone (see `RowSplit::run`).
unsafe impl Send for Job {}

struct Shared {
    job: Mutex<Job>,
    wake: Condvar,
    finished: Condvar,
}

fn lock(m: &Mutex<Job>) -> MutexGuard<'_, Job> {
    // A helper panic is caught before it can leave the counters inconsistent.
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// Counts of a [`RowSplit`]'s jobs since it started.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SplitStats {
    /// Products and GATv2 aggregations split (whichever thread computed their second part).
    pub jobs: u64,
    /// Of `jobs`, the GATv2 aggregations.
    pub aggregations: u64,
    /// Of `jobs`, those whose second part the calling thread computed itself because the helper had not started
    /// it (a busy or slow-waking second core).
    pub taken_back: u64,
}

/// The helper thread that computes the second part of split products, with a kernel (and packing scratch) of its
/// own. Stopped and joined on drop.
pub struct RowSplit {
    shared: Arc<Shared>,
    thread: Option<std::thread::JoinHandle<()>>,
    /// The helper kernel's packing scratch and its GATv2 score scratch.
    pub scratch_bytes: usize,
    /// Floats of the helper's GATv2 score scratch: aggregations whose caller's scratch is longer stay whole.
    gat_scratch: usize,
}

impl std::fmt::Debug for RowSplit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("RowSplit")
    }
}

impl RowSplit {
    /// Starts the helper with a kernel of `kind` reserved for inner dimensions up to `max_k` and a GATv2 score
    /// scratch of `gat_scratch` floats (the forward plan's).
    pub fn start(kind: GemmKind, max_k: usize, gat_scratch: usize) -> std::io::Result<RowSplit> {
        let shared = Arc::new(Shared {
            job: Mutex::new(Job {
                posted: 0,
                gat_posted: 0,
                taken_back: 0,
                taken: 0,
                done: 0,
                failed: false,
                quit: false,
                op: Op::None,
            }),
            wake: Condvar::new(),
            finished: Condvar::new(),
        });
        let theirs = Arc::clone(&shared);
        let mut gemm = CpuGemm::new(kind, max_k);
        let mut scores = vec![0.0f32; gat_scratch];
        let scratch_bytes = gemm.scratch_bytes() + 4 * gat_scratch;
        let thread = std::thread::Builder::new()
            .name("trajgraph-rows".into())
            .spawn(move || {
                // The products this thread takes are parts of `Engine::forward`, which flushes subnormals on the
                // calling thread (src/cpu/fpmode.rs): this thread computes in the same mode for its whole life,
                // or its rows would round differently from the caller's.
                let _fp = super::fpmode::FlushSubnormals::new();
                helper_loop(&theirs, &mut gemm, &mut scores)
            })?;
        Ok(RowSplit {
            shared,
            thread: Some(thread),
            scratch_bytes,
            gat_scratch,
        })
    }

    /// What has been split so far (see [`SplitStats`]).
    pub fn stats(&self) -> SplitStats {
        let j = lock(&self.shared.job);
        SplitStats {
            jobs: j.posted,
            aggregations: j.gat_posted,
            taken_back: j.taken_back,
        }
    }

    /// Lends `op` to the helper, runs `mine` on this thread, then makes sure `op` is done: by the helper if it
    /// took it, else here, with `gemm` and `scratch` (a GATv2 job's score scratch; empty for products).
    fn split(
        &self,
        gemm: &mut CpuGemm,
        scratch: &mut [f32],
        op: Op,
        mine: impl FnOnce(&mut CpuGemm, &mut [f32]),
    ) {
        let seq = {
            let mut j = lock(&self.shared.job);
            j.posted += 1;
            j.gat_posted += u64::from(matches!(op, Op::Gat { .. }));
            j.op = op;
            j.posted
        };
        self.shared.wake.notify_one();
        mine(gemm, scratch);
        let mut j = lock(&self.shared.job);
        if j.taken < seq {
            // Not taken: withdraw it and compute it here.
            j.taken = seq;
            j.done = seq;
            j.taken_back += 1;
            drop(j);
            // SAFETY: the operands are the caller's and valid; the helper will not see this job.
            unsafe { run(gemm, scratch, op) };
            return;
        }
        while j.done < seq {
            j = self
                .shared
                .finished
                .wait(j)
                .unwrap_or_else(PoisonError::into_inner);
        }
        let failed = std::mem::replace(&mut j.failed, false);
        drop(j);
        if failed {
            // SAFETY: as above; the helper has let go of the job.
            unsafe { run(gemm, scratch, op) };
        }
    }
}

/// The helper's loop: wait for a job, take it, compute it, mark it done; until `quit`.
fn helper_loop(theirs: &Shared, gemm: &mut CpuGemm, scores: &mut [f32]) {
    loop {
        let (op, seq) = {
            let mut j = lock(&theirs.job);
            while j.taken == j.posted && !j.quit {
                j = theirs.wake.wait(j).unwrap_or_else(PoisonError::into_inner);
            }
            if j.quit {
                return;
            }
            j.taken = j.posted;
            (j.op, j.posted)
        };
        let ok = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            // SAFETY: valid until this job is marked done (`Job`); the rows are the helper's alone.
            unsafe { run(gemm, scores, op) }
        }))
        .is_ok();
        let mut j = lock(&theirs.job);
        j.done = seq;
        j.failed = !ok;
        drop(j);
        theirs.finished.notify_one();
    }
}

impl Drop for RowSplit {
    fn drop(&mut self) {
        lock(&self.shared.job).quit = true;
        self.shared.wake.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// # Safety
/// Every pointer of `op` is valid for its length, and no other thread touches the rows of `C` it names.
unsafe fn run(g: &mut CpuGemm, scratch: &mut [f32], op: Op) {
    // SAFETY: forwarded from the caller.
    unsafe {
        match op {
            Op::None => {}
            Op::Dense {
                m,
                n,
                k,
                a,
                a_len,
                lda,
                out,
                accumulate,
            } => {
                let (b, c) = out.parts();
                let a = std::slice::from_raw_parts(a, a_len);
                g.matmul(
                    MatMut::new(c, m, n, out.ldc),
                    Mat::new(a, m, k, lda).into(),
                    Mat::new(b, k, n, out.ldb),
                    accumulate,
                )
            }
            Op::Indirect {
                m,
                n,
                taps,
                ch,
                input,
                input_len,
                offsets,
                offsets_len,
                img_rows,
                img_stride,
                out,
            } => {
                let (b, c) = out.parts();
                let input = std::slice::from_raw_parts(input, input_len);
                let offsets = std::slice::from_raw_parts(offsets, offsets_len);
                g.matmul(
                    MatMut::new(c, m, n, out.ldc),
                    Im2col::new(input, offsets, m, taps, ch, img_rows, img_stride).into(),
                    Mat::new(b, taps * ch, n, out.ldb),
                    false,
                )
            }
            Op::Gat {
                ops,
                out,
                out_len,
                first_row,
            } => {
                let out = std::slice::from_raw_parts_mut(out, out_len);
                gatv2_aggregate(out, first_row, &*ops, scratch)
            }
        }
    }
}

/// A [`Gemm`] that splits large products between the calling thread (`gemm`) and `split`'s helper; small ones,
/// and every product when `split` is `None`, run on `gemm` alone.
pub struct SplitGemm<'a> {
    pub gemm: &'a mut CpuGemm,
    pub split: Option<&'a RowSplit>,
}

impl SplitGemm<'_> {
    /// The row to cut `m` rows at, if the product is worth splitting.
    fn cut(&self, m: usize, macs: usize) -> Option<usize> {
        self.split?;
        if macs < SPLIT_MIN_MACS || m < 2 * ROW_QUANTUM {
            return None;
        }
        Some((m / 2).div_ceil(ROW_QUANTUM) * ROW_QUANTUM)
    }

    fn strided(&mut self, c: MatMut<'_>, a: Mat<'_>, b: Mat<'_>, accumulate: bool) {
        let (m, n, k) = (c.rows(), c.cols(), a.cols());
        let (Some(h), Some(split)) = (self.cut(m, m * n * k), self.split) else {
            return self.gemm.matmul(c, a.into(), b, accumulate);
        };
        let ldc = c.ld();
        let (c0, c1) = c.split_rows(h);
        let a1 = a.rows_from(h);
        let op = Op::Dense {
            m: m - h,
            n,
            k,
            a: a1.data().as_ptr(),
            a_len: a1.data().len(),
            lda: a.ld(),
            out: Lent::new(b.data(), b.ld(), c1.into_data(), ldc),
            accumulate,
        };
        let a0 = a.first_rows(h);
        split.split(self.gemm, &mut [], op, |g, _| {
            g.matmul(c0, a0.into(), b, accumulate)
        });
    }

    fn indirect(&mut self, c: MatMut<'_>, a: Im2col<'_>, b: Mat<'_>) {
        let (m, n) = (c.rows(), c.cols());
        // Cut between images (the map encoder's batches of patches), so that each part is a whole batch.
        let (img_rows, img_stride) = (a.img_rows(), a.img_stride());
        let images = m.checked_div(img_rows).unwrap_or(0);
        let cut = (images >= 2 && images * img_rows == m && img_stride > 0)
            .then(|| self.split.map(|s| (s, images.div_ceil(2) * img_rows)))
            .flatten()
            .filter(|_| m * n * a.cols() >= SPLIT_MIN_MACS);
        let Some((split, h)) = cut else {
            return self.gemm.matmul(c, a.into(), b, false);
        };
        let ldc = c.ld();
        let (c0, c1) = c.split_rows(h);
        let a1 = a.images_from(h);
        let op = Op::Indirect {
            m: m - h,
            n,
            taps: a.taps(),
            ch: a.ch(),
            input: a1.input().as_ptr(),
            input_len: a1.input().len(),
            offsets: a.offsets().as_ptr(),
            offsets_len: a.offsets().len(),
            img_rows,
            img_stride,
            out: Lent::new(b.data(), b.ld(), c1.into_data(), ldc),
        };
        let a0 = a.first_rows(h);
        split.split(self.gemm, &mut [], op, |g, _| {
            g.matmul(c0, a0.into(), b, false)
        });
    }
}

impl Gemm for SplitGemm<'_> {
    #[track_caller]
    fn matmul(&mut self, c: MatMut<'_>, a: Lhs<'_>, b: Mat<'_>, accumulate: bool) {
        check_product(&c, &a, &b, accumulate);
        match a {
            Lhs::Strided(a) => self.strided(c, a, b, accumulate),
            Lhs::Im2col(a) => self.indirect(c, a, b),
        }
    }

    fn prefers_indirect(&self) -> bool {
        self.gemm.prefers_indirect()
    }

    fn bit_conv(&mut self, out: &mut [f32], bits: &[u8], geom: &ConvGeom, tables: &[f32]) {
        self.gemm.bit_conv(out, bits, geom, tables)
    }

    fn gat_aggregate(&mut self, out: &mut [f32], ops: &GatOperands<'_>, scratch: &mut [f32]) {
        // Cut between destinations, edges balanced: the first part's rows all lie before `active[p]` (the list
        // ascends), the second's from it, so each thread has its own rows of `out`.
        // A malformed call (`out` too short) stays whole, to fail on this thread with the kernel's message.
        let h = ops.att.len();
        let rows = ops.active.last().map_or(0, |&r| r as usize + 1);
        let cut = self
            .split
            .filter(|s| {
                ops.edges() * h >= GAT_SPLIT_MIN
                    && scratch.len() <= s.gat_scratch
                    && rows * h <= out.len()
            })
            .map(|s| (s, ops.balanced_cut()))
            .filter(|&(_, p)| p > 0 && p < ops.active.len());
        let Some((split, p)) = cut else {
            return self.gemm.gat_aggregate(out, ops, scratch);
        };
        let row = ops.active[p] as usize;
        let (out0, out1) = out.split_at_mut(row * h);
        let (mine, theirs) = (ops.part(0, p), ops.part(p, ops.active.len()));
        let op = Op::Gat {
            ops: &theirs as *const GatOperands<'_> as *const GatOperands<'static>,
            out: out1.as_mut_ptr(),
            out_len: out1.len(),
            first_row: row,
        };
        split.split(self.gemm, scratch, op, |_, s| {
            gatv2_aggregate(out0, 0, &mine, s)
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use trajgraph_core::kernels::gemm::suite;

    #[test]
    fn split_products_are_bit_identical_to_one_thread() {
        let kind = GemmKind::detect();
        let split = RowSplit::start(kind, 512, 0).expect("helper thread");
        let mut one = CpuGemm::new(kind, 512);
        let mut two_inner = CpuGemm::new(kind, 512);
        let mut next = suite::uniform(0x2545_f491);
        for &(m, n, k) in &[
            (1500usize, 128usize, 128usize),
            (97, 130, 256),
            (60, 70, 512),
        ] {
            let a: Vec<f32> = (0..m * k).map(|_| next()).collect();
            let b: Vec<f32> = (0..k * n).map(|_| next()).collect();
            for accumulate in [false, true] {
                let c0: Vec<f32> = (0..m * n).map(|_| next()).collect();
                let (mut c1, mut c2) = (c0.clone(), c0.clone());
                one.matmul(
                    MatMut::dense(&mut c1, m, n),
                    Mat::dense(&a, m, k).into(),
                    Mat::dense(&b, k, n),
                    accumulate,
                );
                let mut two = SplitGemm {
                    gemm: &mut two_inner,
                    split: Some(&split),
                };
                two.matmul(
                    MatMut::dense(&mut c2, m, n),
                    Mat::dense(&a, m, k).into(),
                    Mat::dense(&b, k, n),
                    accumulate,
                );
                assert!(crate::cpu::same_bits(&c1, &c2));
            }
        }
        // Indirect, a batch of 8 images of 64 rows (the map encoder's layer shapes, reduced).
        let (taps, ch, img_rows, n, img_len) = (16usize, 32usize, 64usize, 128usize, 4096usize);
        let input: Vec<f32> = (0..8 * img_len).map(|_| next()).collect();
        let offsets: Vec<u32> = (0..img_rows * taps)
            .map(|q| {
                if q % 11 == 5 {
                    trajgraph_core::kernels::gemm::PAD
                } else {
                    ((q * 37) % (img_len - ch)) as u32
                }
            })
            .collect();
        let b: Vec<f32> = (0..taps * ch * n).map(|_| next()).collect();
        let m = 8 * img_rows;
        let (mut c1, mut c2) = (vec![0.0f32; m * n], vec![1.0f32; m * n]);
        one.matmul(
            MatMut::dense(&mut c1, m, n),
            Im2col::new(&input, &offsets, m, taps, ch, img_rows, img_len).into(),
            Mat::dense(&b, taps * ch, n),
            false,
        );
        SplitGemm {
            gemm: &mut two_inner,
            split: Some(&split),
        }
        .matmul(
            MatMut::dense(&mut c2, m, n),
            Im2col::new(&input, &offsets, m, taps, ch, img_rows, img_len).into(),
            Mat::dense(&b, taps * ch, n),
            false,
        );
        assert!(crate::cpu::same_bits(&c1, &c2));
        // Subnormal inputs: the forward pass flushes them (src/cpu/fpmode.rs), and the helper's rows must be
        // computed in the same mode as the caller's (1e-39 is subnormal: with DAZ each product is 0).
        {
            let _fp = crate::cpu::fpmode::FlushSubnormals::new();
            let (m, n, k) = (96usize, 128usize, 128usize);
            let a = vec![1e-39f32; m * k];
            let b = vec![1.0f32; k * n];
            let (mut c1, mut c2) = (vec![1.0f32; m * n], vec![1.0f32; m * n]);
            one.matmul(
                MatMut::dense(&mut c1, m, n),
                Mat::dense(&a, m, k).into(),
                Mat::dense(&b, k, n),
                false,
            );
            SplitGemm {
                gemm: &mut two_inner,
                split: Some(&split),
            }
            .matmul(
                MatMut::dense(&mut c2, m, n),
                Mat::dense(&a, m, k).into(),
                Mat::dense(&b, k, n),
                false,
            );
            assert!(crate::cpu::same_bits(&c1, &c2));
        }
        // The wrapper passes the kernel suite as well.
        let mut buf = vec![0.0f32; suite::BUFFER];
        let mut two = SplitGemm {
            gemm: &mut two_inner,
            split: Some(&split),
        };
        suite::check(&mut two, &mut buf);
        suite::check_row_independence(&mut two, &mut buf);
    }

    #[test]
    fn split_gat_aggregations_are_bit_identical_to_one_thread() {
        let kind = GemmKind::detect();
        let (h, heads, n_src) = (128usize, 4usize, 300usize);
        let mut next = suite::uniform(0x9e37_79b9);
        // 400 destinations, every third without edges, degrees 1..=40: about 5,000 edges.
        let n_dst = 400usize;
        let mut rowptr = vec![0u32];
        for i in 0..n_dst {
            let deg = if i % 3 == 2 { 0 } else { 1 + (i * 7) % 40 };
            rowptr.push(rowptr[i] + deg as u32);
        }
        let ne = rowptr[n_dst] as usize;
        let col: Vec<u32> = (0..ne).map(|e| ((e * 7919) % n_src) as u32).collect();
        let active: Vec<u32> = (0..n_dst as u32)
            .filter(|&i| rowptr[i as usize + 1] > rowptr[i as usize])
            .collect();
        let xl: Vec<f32> = (0..n_src * h).map(|_| next()).collect();
        let xr: Vec<f32> = (0..active.len() * h).map(|_| next()).collect();
        let ee: Vec<f32> = (0..ne * h).map(|_| next()).collect();
        let att: Vec<f32> = (0..h).map(|_| next()).collect();
        let ops = GatOperands {
            xl: &xl,
            xr: &xr,
            ee: &ee,
            rowptr: &rowptr,
            col: &col,
            active: &active,
            att: &att,
            heads,
            slope: 0.2,
        };
        assert!(ops.edges() * h >= GAT_SPLIT_MIN, "the test must split");
        let scratch_len = 40 * heads;
        let split = RowSplit::start(kind, 512, scratch_len).expect("helper thread");
        let mut one = CpuGemm::new(kind, 512);
        let mut two_inner = CpuGemm::new(kind, 512);
        let out0: Vec<f32> = (0..n_dst * h).map(|_| next()).collect();
        let (mut o1, mut o2) = (out0.clone(), out0.clone());
        let mut scratch = vec![0.0f32; scratch_len];
        one.gat_aggregate(&mut o1, &ops, &mut scratch);
        for _ in 0..3 {
            o2.copy_from_slice(&out0);
            let before = split.stats().jobs;
            SplitGemm {
                gemm: &mut two_inner,
                split: Some(&split),
            }
            .gat_aggregate(&mut o2, &ops, &mut scratch);
            assert_eq!(split.stats().jobs, before + 1, "the aggregation was split");
            assert_eq!(split.stats().aggregations, split.stats().jobs);
            assert!(crate::cpu::same_bits(&o1, &o2));
        }
        // The cut balances edges (within twice the largest degree) and the parts cover every destination once.
        let p = ops.balanced_cut();
        let (a, b) = (ops.part(0, p), ops.part(p, active.len()));
        assert_eq!(a.edges() + b.edges(), ne);
        assert!(
            a.edges().abs_diff(b.edges()) <= 2 * 40,
            "{} vs {}",
            a.edges(),
            b.edges()
        );
        // A helper scratch shorter than the caller's keeps the aggregation whole (same bits).
        let small = RowSplit::start(kind, 512, scratch_len - 1).expect("helper thread");
        o2.copy_from_slice(&out0);
        SplitGemm {
            gemm: &mut two_inner,
            split: Some(&small),
        }
        .gat_aggregate(&mut o2, &ops, &mut scratch);
        assert_eq!(small.stats().jobs, 0);
        assert!(crate::cpu::same_bits(&o1, &o2));
    }
}
