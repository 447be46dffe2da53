//! The wgpu executor (feature `wgpu`): the forward pass's device program (`trajgraph_core::model::device`) run
//! with the WGSL kernels of `kernels.wgsl` on a Vulkan adapter.
//!
//! At init ([`Wgpu::new`]): one adapter and device, the shader module and one pipeline per kernel, the weights
//! uploaded once, and every buffer sized for the engine's capacity: `W` (weights), `F` (float arena, inputs,
//! outputs), `U` (integer arena and inputs), the parameter block (one 256-byte slot per op of the longest
//! program, bound with a dynamic offset) and the read-back buffer; one bind group over them.
//!
//! A frame ([`Wgpu::forward`]): the host checks the graph and builds its CSR (the CPU backend's code), lowers
//! the schedule to ops into a preallocated list, writes the inputs and the ops' parameters with queue writes,
//! records one compute pass (one dispatch per op, in program order) and the copy of the outputs, submits once,
//! waits, and reads the outputs back. This module allocates nothing per frame; wgpu itself does (command
//! encoder, pass and submission bookkeeping: docs/gpu.md gives the count).
//!
//! Determinism: every kernel computes each output element in one invocation, in a fixed order, without atomics;
//! the same device and driver give the same bits every run (tests/gpu.rs).

use std::fmt;
use std::sync::{Arc, Mutex};

use crate::backend::{BackendError, KernelTimes};
use trajgraph_core::model::device::{self, DeviceLayout, Kernel, Op, ProgramFull, Sink, PARAMS};
use trajgraph_core::model::{ForwardError, GraphInput, Model, OutputBuffers, OutputCounts, Plan};

/// Why the wgpu executor could not start.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum GpuError {
    /// The adapter refused a device, or creating a pipeline or buffer failed.
    Device(String),
    /// The capacity needs more of `what` than the device allows.
    TooLarge {
        what: &'static str,
        needs: u64,
        limit: u64,
    },
}

impl fmt::Display for GpuError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            GpuError::Device(e) => write!(f, "device: {e}"),
            GpuError::TooLarge { what, needs, limit } => write!(
                f,
                "the capacity needs {needs} {what}, the device allows {limit}; declare a smaller capacity"
            ),
        }
    }
}

impl std::error::Error for GpuError {}

/// Runs a future that wgpu's native backends resolve without an executor (adapter and device requests).
fn block_on<F: std::future::Future>(f: F) -> F::Output {
    let mut f = std::pin::pin!(f);
    let mut cx = std::task::Context::from_waker(std::task::Waker::noop());
    loop {
        if let std::task::Poll::Ready(v) = f.as_mut().poll(&mut cx) {
            return v;
        }
        std::thread::yield_now();
    }
}

/// The ops of one frame, in a list sized at init.
struct OpList(Vec<Op>);

impl Sink for OpList {
    fn push(&mut self, op: Op) -> Result<(), ProgramFull> {
        if self.0.len() == self.0.capacity() {
            return Err(ProgramFull);
        }
        self.0.push(op);
        Ok(())
    }
}

/// The first error wgpu reported outside an error scope (validation, out of memory, device loss).
type ErrorSlot = Arc<Mutex<Option<String>>>;

/// A GPU executor for one model and capacity.
pub struct Wgpu {
    device: wgpu::Device,
    queue: wgpu::Queue,
    pipelines: Vec<wgpu::ComputePipeline>,
    bind: wgpu::BindGroup,
    f: wgpu::Buffer,
    u: wgpu::Buffer,
    params: wgpu::Buffer,
    readback: wgpu::Buffer,
    /// Read-back of [`Wgpu::encode_patches`]' latents (one chunk of the rb node capacity).
    zback: wgpu::Buffer,
    max_groups: u32,
    lay: DeviceLayout,
    ops: OpList,
    /// The parameter slots of the frame's ops, written with one queue write.
    slots: Vec<u8>,
    stride: usize,
    /// The anchor mask widened to one word per entry.
    mask: Vec<u32>,
    errors: ErrorSlot,
    adapter: String,
    bytes: u64,
}

const PARAM_BYTES: usize = PARAMS * 4;

const MAP_FAILED: ForwardError = ForwardError::Device("mapping the read-back buffer failed");

const OVERFLOW: ForwardError = ForwardError::Device("the device program exceeds its bound");

/// Workgroups of one launch: the matrix product in 64 x 64 tiles of C (`kernels.wgsl`: `TS`), every other
/// kernel one invocation per index, 64 per workgroup, on a 2-D grid at most `max_x` wide.
fn grid(op: &Op, max_x: u32) -> (u32, u32) {
    if op.kernel == Kernel::Gemm {
        let (rows, n) = (op.params[0], op.params[1]);
        return (n.div_ceil(64), rows.div_ceil(64));
    }
    let groups = op.threads.div_ceil(64);
    let x = groups.min(max_x);
    (x, groups.div_ceil(x))
}

/// Which read-back buffer a submission copies into.
#[derive(Clone, Copy)]
enum Back {
    Outputs,
    Latents,
}

impl Wgpu {
    /// Opens the first Vulkan adapter, compiles the kernels and allocates every buffer for `plan`, uploading
    /// the weights of `m` (`flat` and `derived` are the buffers `m` was built over).
    pub fn new(
        m: &Model<'_>,
        plan: &Plan,
        flat: &[f32],
        derived: &[f32],
    ) -> Result<Wgpu, BackendError> {
        let cfg = &m.cfg;
        // Offsets are u32 element indices: a capacity whose buffers pass 2^32 elements cannot be addressed.
        let lay = DeviceLayout::new(cfg, plan, flat.len(), derived.len()).ok_or(
            BackendError::Gpu(GpuError::TooLarge {
                what: "elements in one buffer (or more)",
                needs: u64::from(u32::MAX) + 1,
                limit: u64::from(u32::MAX),
            }),
        )?;
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
            backends: wgpu::Backends::VULKAN,
            ..wgpu::InstanceDescriptor::new_without_display_handle()
        });
        let adapter = block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            ..Default::default()
        }))
        .map_err(|e| BackendError::NoAdapter(e.to_string()))?;
        let info = adapter.get_info();
        let limits = adapter.limits();
        let (device, queue) = block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("trajgraph"),
            required_features: wgpu::Features::empty(),
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .map_err(|e| BackendError::Gpu(GpuError::Device(e.to_string())))?;
        let errors: ErrorSlot = Arc::new(Mutex::new(None));
        let slot = Arc::clone(&errors);
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            let mut s = slot.lock().unwrap_or_else(|p| p.into_inner());
            if s.is_none() {
                *s = Some(e.to_string());
            }
        }));
        let max_ops = device::max_ops(m, plan, &lay);
        // Every launch of the longest program must fit the device's grid (the largest product's rows above all).
        let max_x = limits.max_compute_workgroups_per_dimension.max(1);
        let mut longest = OpList(Vec::with_capacity(max_ops));
        device::program(
            m,
            plan,
            &lay,
            &device::Frame::capacity(cfg, plan),
            &mut longest,
        )
        .map_err(|ProgramFull| {
            BackendError::Gpu(GpuError::Device(
                "the capacity's program exceeds its own bound".into(),
            ))
        })?;
        for op in &longest.0 {
            let (x, y) = grid(op, max_x);
            if x > max_x || y > max_x {
                return Err(BackendError::Gpu(GpuError::TooLarge {
                    what: "workgroups along one grid dimension",
                    needs: u64::from(x.max(y)),
                    limit: u64::from(max_x),
                }));
            }
        }
        let stride = PARAM_BYTES.max(limits.min_uniform_buffer_offset_alignment as usize);
        let sizes = [
            ("bytes of weights buffer", lay.w_len as u64 * 4),
            ("bytes of float arena", lay.f_len as u64 * 4),
            ("bytes of integer arena", lay.u_len.max(1) as u64 * 4),
            (
                "bytes of launch parameters",
                (max_ops.max(1) * stride) as u64,
            ),
        ];
        for (what, bytes) in sizes {
            let limit = limits
                .max_storage_buffer_binding_size
                .min(limits.max_buffer_size);
            if bytes > limit {
                return Err(BackendError::Gpu(GpuError::TooLarge {
                    what,
                    needs: bytes,
                    limit,
                }));
            }
        }
        use wgpu::BufferUsages as B;
        let buffer = |label, size: u64, usage| {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: size.div_ceil(4).max(1) * 4,
                usage,
                mapped_at_creation: false,
            })
        };
        let w = buffer("W", sizes[0].1, B::STORAGE | B::COPY_DST);
        let f = buffer("F", sizes[1].1, B::STORAGE | B::COPY_DST | B::COPY_SRC);
        let u = buffer("U", sizes[2].1, B::STORAGE | B::COPY_DST);
        let params = buffer("P", sizes[3].1, B::UNIFORM | B::COPY_DST);
        let out_bytes = ((lay.f_len - lay.out_start) as u64 * 4).max(4);
        let readback = buffer("readback", out_bytes, B::MAP_READ | B::COPY_DST);
        let z_bytes = if cfg.map_ae {
            (plan.nodes[0] * cfg.latent_dim()) as u64 * 4
        } else {
            4
        };
        let zback = buffer("latents", z_bytes, B::MAP_READ | B::COPY_DST);
        // The encoder's tap offsets depend on the model alone: written once (frames rewrite them with the rest
        // of the integer arena).
        if cfg.map_ae {
            let mut taps = vec![0u32; plan.u32_len];
            device::encoder_taps(cfg, plan, &mut taps);
            queue.write_buffer(&u, 0, bytemuck::cast_slice(&taps));
        }
        queue.write_buffer(&w, 0, bytemuck::cast_slice(flat));
        if !derived.is_empty() {
            queue.write_buffer(&w, lay.derived as u64 * 4, bytemuck::cast_slice(derived));
        }
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("trajgraph kernels"),
            source: wgpu::ShaderSource::Wgsl(include_str!("kernels.wgsl").into()),
        });
        let storage = |binding, read_only| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Storage { read_only },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("trajgraph"),
            entries: &[
                storage(0, true),
                storage(1, false),
                storage(2, true),
                wgpu::BindGroupLayoutEntry {
                    binding: 3,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: true,
                        min_binding_size: wgpu::BufferSize::new(PARAM_BYTES as u64),
                    },
                    count: None,
                },
            ],
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("trajgraph"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipelines = Kernel::ALL
            .iter()
            .map(|k| {
                device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(k.entry()),
                    layout: Some(&pipeline_layout),
                    module: &module,
                    entry_point: Some(k.entry()),
                    compilation_options: Default::default(),
                    cache: None,
                })
            })
            .collect();
        let bind = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("trajgraph"),
            layout: &layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: w.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: f.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: u.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 3,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &params,
                        offset: 0,
                        size: wgpu::BufferSize::new(PARAM_BYTES as u64),
                    }),
                },
            ],
        });
        let _ = device.poll(wgpu::PollType::wait_indefinitely());
        if let Some(e) = errors.lock().unwrap_or_else(|p| p.into_inner()).take() {
            return Err(BackendError::Gpu(GpuError::Device(e)));
        }
        let bytes = sizes.iter().map(|s| s.1).sum::<u64>() + out_bytes + z_bytes;
        Ok(Wgpu {
            device,
            queue,
            pipelines,
            bind,
            f,
            u,
            params,
            readback,
            zback,
            max_groups: max_x,
            lay,
            ops: OpList(Vec::with_capacity(max_ops)),
            slots: vec![0u8; max_ops * stride],
            stride,
            mask: vec![0u32; plan.cap.agents[0] as usize * cfg.num_modes as usize],
            errors,
            adapter: format!("{} ({:?}, {})", info.name, info.device_type, info.driver),
            bytes,
        })
    }

    /// The adapter: name, kind and driver.
    pub fn adapter(&self) -> &str {
        &self.adapter
    }

    /// Bytes of device memory the executor allocated.
    pub fn device_bytes(&self) -> u64 {
        self.bytes
    }

    fn write_f32(&self, at: u32, data: &[f32]) {
        if !data.is_empty() {
            self.queue
                .write_buffer(&self.f, u64::from(at) * 4, bytemuck::cast_slice(data));
        }
    }

    fn write_u32(&self, at: u32, data: &[u32]) {
        if !data.is_empty() {
            self.queue
                .write_buffer(&self.u, u64::from(at) * 4, bytemuck::cast_slice(data));
        }
    }

    /// Runs the network on `g` on the device: the same checks and errors as the CPU backend's forward pass,
    /// the integer work in `iarena` (the engine's), the predictions into `out`.
    pub fn forward(
        &mut self,
        m: &Model<'_>,
        plan: &Plan,
        g: &GraphInput<'_>,
        iarena: &mut [u32],
        out: &mut OutputBuffers<'_>,
    ) -> Result<OutputCounts, ForwardError> {
        let cfg = &m.cfg;
        if !out.fits(plan.output_lens(cfg)) {
            return Err(ForwardError::Arena);
        }
        let frame = device::prepare(m, plan, g, iarena)?;
        let lay = self.lay;
        // Inputs.
        for t in 0..2 {
            let a = g.agents(t);
            self.write_f32(lay.x[t], a.x);
            self.write_u32(lay.tau[t], a.tau);
            self.write_u32(lay.cur[t], a.cur);
            if cfg.map_ae {
                if a.z_map.is_empty() {
                    if !a.patches.is_empty() {
                        self.queue
                            .write_buffer(&self.u, u64::from(lay.patches[t]) * 4, a.patches);
                    }
                } else {
                    self.write_f32(lay.z_map[t], a.z_map);
                }
            }
        }
        self.write_f32(lay.x[2], g.m);
        for i in 0..cfg.num_relations() {
            self.write_f32(lay.attr[i], g.edges[i].attr);
        }
        if cfg.anchors {
            let n = g.anchor_mask.len();
            for (w, &b) in self.mask[..n].iter_mut().zip(g.anchor_mask) {
                *w = u32::from(b);
            }
            self.write_u32(lay.mask, &self.mask[..n]);
        }
        self.write_u32(0, &iarena[..plan.u32_len]);
        self.ops.0.clear();
        device::program(m, plan, &lay, &frame, &mut self.ops).map_err(|ProgramFull| OVERFLOW)?;
        let na = frame.agents();
        let out_words = lay.f_len - lay.out_start;
        self.submit(lay.out_start, out_words, Back::Outputs)?;
        if out_words > 0 {
            {
                let view = self
                    .readback
                    .slice(..)
                    .get_mapped_range()
                    .map_err(|_| MAP_FAILED)?;
                let words: &[f32] = bytemuck::cast_slice(&view);
                let at = |o: u32| o as usize - lay.out_start;
                let (k, fs) = (cfg.num_modes as usize, cfg.future_steps as usize);
                for t in 0..2 {
                    let (nt, ns) = (na[t] * k * fs * 2, na[t] * k);
                    let (tr, sc, pr) = (at(lay.traj[t]), at(lay.score[t]), at(lay.prob[t]));
                    out.traj[t][..nt].copy_from_slice(&words[tr..tr + nt]);
                    out.score[t][..ns].copy_from_slice(&words[sc..sc + ns]);
                    out.prob[t][..ns].copy_from_slice(&words[pr..pr + ns]);
                }
            }
            self.readback.unmap();
        }
        trajgraph_core::model::forward::check_outputs(cfg, out, na)?;
        Ok(OutputCounts { agents: na })
    }

    /// Writes the parameters of the listed ops, records one compute pass over them and the copy of `words`
    /// floats of `F` from `from` into a read-back buffer, submits, waits, and leaves that buffer mapped (when
    /// `words > 0`; the caller reads and unmaps it).
    fn submit(&mut self, from: usize, words: usize, back: Back) -> Result<(), ForwardError> {
        for (op, slot) in self
            .ops
            .0
            .iter()
            .zip(self.slots.chunks_exact_mut(self.stride))
        {
            for (w, b) in op.params.iter().zip(slot.chunks_exact_mut(4)) {
                b.copy_from_slice(&w.to_le_bytes());
            }
        }
        let used = self.ops.0.len() * self.stride;
        if used > 0 {
            self.queue
                .write_buffer(&self.params, 0, &self.slots[..used]);
        }
        let max_x = self.max_groups;
        let mut enc = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor::default());
            for (i, op) in self.ops.0.iter().enumerate() {
                pass.set_pipeline(&self.pipelines[op.kernel.index()]);
                pass.set_bind_group(0, &self.bind, &[(i * self.stride) as u32]);
                let (x, y) = grid(op, max_x);
                pass.dispatch_workgroups(x, y, 1);
            }
        }
        let buffer = match back {
            Back::Outputs => &self.readback,
            Back::Latents => &self.zback,
        };
        if words > 0 {
            enc.copy_buffer_to_buffer(&self.f, from as u64 * 4, buffer, 0, words as u64 * 4);
        }
        self.queue.submit([enc.finish()]);
        if words > 0 {
            buffer
                .slice(..words as u64 * 4)
                .map_async(wgpu::MapMode::Read, |_| {});
        }
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|_| ForwardError::Device("waiting for the device failed"))?;
        if self
            .errors
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .is_some()
        {
            if words > 0 {
                buffer.unmap();
            }
            return Err(ForwardError::Device(
                "the device reported an error (Wgpu::last_error says which)",
            ));
        }
        Ok(())
    }

    /// Map latents (`[patch][latent]`, into `z`) of bit-packed patches, encoded on the device in chunks of the
    /// rb node capacity: the latents [`Wgpu::forward`] computes for those patches.
    pub fn encode_patches(
        &mut self,
        m: &Model<'_>,
        plan: &Plan,
        patches: &[u8],
        z: &mut [f32],
    ) -> Result<(), ForwardError> {
        let cfg = &m.cfg;
        let n = trajgraph_core::model::forward::check_patches(cfg, patches, z)?;
        let (bytes, latent) = (device::patch_bytes(cfg), cfg.latent_dim());
        let chunk = plan.nodes[0];
        if n > 0 && chunk == 0 {
            return Err(ForwardError::Capacity {
                what: "patches (no rb node capacity to encode them in)",
                relation: None,
                count: n,
                capacity: 0,
            });
        }
        let lay = self.lay;
        let mut start = 0;
        while start < n {
            let count = chunk.min(n - start);
            self.queue.write_buffer(
                &self.u,
                u64::from(lay.patches[0]) * 4,
                &patches[start * bytes..(start + count) * bytes],
            );
            self.ops.0.clear();
            device::encoder_program(m, plan, &lay, count, &mut self.ops)
                .map_err(|ProgramFull| OVERFLOW)?;
            self.submit(lay.z_map[0] as usize, count * latent, Back::Latents)?;
            {
                let view = self
                    .zback
                    .slice(..(count * latent) as u64 * 4)
                    .get_mapped_range()
                    .map_err(|_| MAP_FAILED)?;
                z[start * latent..(start + count) * latent]
                    .copy_from_slice(bytemuck::cast_slice(&view));
            }
            self.zback.unmap();
            start += count;
        }
        Ok(())
    }

    /// Diagnostics, not the frame path: runs `g`'s program one op per submission, waiting for each, and returns
    /// per kernel its launches and seconds (wall clock around each submission, so it includes the submission's
    /// overhead). The sum is slower than [`Wgpu::forward`]; the shares say which kernels dominate.
    pub fn kernel_times(
        &mut self,
        m: &Model<'_>,
        plan: &Plan,
        g: &GraphInput<'_>,
        iarena: &mut [u32],
        out: &mut OutputBuffers<'_>,
    ) -> Result<KernelTimes, ForwardError> {
        // One full pass first: uploads the inputs and fills every region the ops read.
        self.forward(m, plan, g, iarena, out)?;
        let all: Vec<Op> = self.ops.0.clone();
        let mut times: KernelTimes = Kernel::ALL.iter().map(|&k| (k.entry(), 0, 0.0)).collect();
        for op in all {
            self.ops.0.clear();
            self.ops.0.push(op);
            let t = std::time::Instant::now();
            self.submit(0, 0, Back::Outputs)?;
            let e = &mut times[op.kernel.index()];
            e.1 += 1;
            e.2 += t.elapsed().as_secs_f64();
        }
        Ok(times)
    }

    /// The first error the device reported (it makes every later frame fail), if any.
    pub fn last_error(&self) -> Option<String> {
        self.errors
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }
}
