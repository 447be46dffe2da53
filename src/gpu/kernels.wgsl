// The device kernels of trajgraph's wgpu executor: one entry point per `trajgraph_core::model::device::Kernel`.
//
// Buffers (element offsets): W the weights (bound tensors, then derived), F the float arena with the frame's
// inputs and outputs, U the integer arena with the frame's integer inputs, P one op's parameter words, in the
// field order of the op's struct in no_std_core/src/model/device.rs (`p(i)` is word i).
//
// Determinism: every invocation writes its own output elements, each one reduction in a fixed order (ascending
// k, ascending CSR edge); no atomics, no cross-invocation reductions. Launches run in program order.

@group(0) @binding(0) var<storage, read> W: array<f32>;
@group(0) @binding(1) var<storage, read_write> F: array<f32>;
@group(0) @binding(2) var<storage, read> U: array<u32>;
@group(0) @binding(3) var<uniform> P: array<vec4<u32>, 8>;

const NONE: u32 = 0xffffffffu;
const WG: u32 = 64u;

fn p(i: u32) -> u32 {
    return P[i / 4u][i % 4u];
}

fn pf(i: u32) -> f32 {
    return bitcast<f32>(p(i));
}

// The invocation's index: workgroups are laid out x-major over a 2-D grid (x at most 65535).
fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

fn relu(x: f32) -> f32 {
    return select(x, 0.0, x < 0.0);
}

fn leaky(x: f32, slope: f32) -> f32 {
    return select(x, x * slope, x < 0.0);
}

// GemmOp: rows n k a lda a_idx b c ldc bias act slope accumulate bias_rowptr taps ntaps ch img_rows img_stride
//
// Tiled: a 16 x 16 workgroup computes a 64 x 64 block of C, each invocation 4 x 4 outputs (rows lid.y + 16 i,
// columns lid.x + 16 j), over K in steps of 16 through workgroup memory. Every output is still one chain of
// fused multiply-adds in ascending k (terms past k, or in the padding of an im2col operand, are 0 * w).
const TS: u32 = 64u;
const TK: u32 = 16u;
var<workgroup> As: array<f32, 1024>;
var<workgroup> Bs: array<f32, 1024>;

// A[r, kk] of the op (r < rows, kk < k).
fn a_at(r: u32, kk: u32) -> f32 {
    let taps = p(14u);
    if (taps == NONE) {
        var row = r;
        if (p(5u) != NONE) {
            row = U[p(5u) + r];
        }
        return F[p(3u) + row * p(4u) + kk];
    }
    // Implicit im2col: column kk is channel kk % ch of tap kk / ch of output pixel r % img_rows.
    let ch = p(16u);
    let img_rows = p(17u);
    let o = U[taps + (r % img_rows) * p(15u) + kk / ch];
    if (o == NONE) {
        return 0.0;
    }
    return F[p(3u) + (r / img_rows) * p(18u) + o + kk % ch];
}

// C[r, j0 + lid.x + 16 jj] for jj < 4: accumulate's initial value.
fn c_init(r: u32, j: u32) -> vec4<f32> {
    var v = vec4<f32>(0.0);
    if (p(12u) != 0u && r < p(0u)) {
        let n = p(1u);
        let c = p(7u) + r * p(8u);
        for (var jj = 0u; jj < 4u; jj++) {
            if (j + 16u * jj < n) {
                v[jj] = F[c + j + 16u * jj];
            }
        }
    }
    return v;
}

// Bias, activation and store of C[r, j + 16 jj] for jj < 4.
fn c_store(r: u32, j: u32, v: vec4<f32>) {
    if (r >= p(0u)) {
        return;
    }
    let n = p(1u);
    let bias = p(9u);
    let rp = p(13u);
    let act = p(10u);
    let with_bias = bias != NONE && (rp == NONE || U[rp + r + 1u] > U[rp + r]);
    let c = p(7u) + r * p(8u);
    for (var jj = 0u; jj < 4u; jj++) {
        let col = j + 16u * jj;
        if (col < n) {
            var x = v[jj];
            if (with_bias) {
                x = x + W[bias + col];
            }
            if (act == 1u) {
                x = relu(x);
            } else if (act == 2u) {
                x = leaky(x, pf(11u));
            }
            F[c + col] = x;
        }
    }
}

@compute @workgroup_size(16, 16)
fn gemm(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let rows = p(0u);
    let n = p(1u);
    let k = p(2u);
    let b = p(6u);
    let r0 = wid.y * TS;
    let j0 = wid.x * TS;
    let tid = lid.y * 16u + lid.x;
    let r = r0 + lid.y;
    let j = j0 + lid.x;
    // Row r + 16 i of the invocation's block is c_i; component jj is column j + 16 jj.
    var c0 = c_init(r, j);
    var c1 = c_init(r + 16u, j);
    var c2 = c_init(r + 32u, j);
    var c3 = c_init(r + 48u, j);
    for (var k0 = 0u; k0 < k; k0 += TK) {
        for (var q = 0u; q < 4u; q++) {
            let e = tid + 256u * q;
            // A tile: 64 rows x 16 k, stored k-major.
            let rr = e / TK;
            let ka = e % TK;
            var av = 0.0;
            if (r0 + rr < rows && k0 + ka < k) {
                av = a_at(r0 + rr, k0 + ka);
            }
            As[ka * TS + rr] = av;
            // B tile: 16 k x 64 columns.
            let kb = e / TS;
            let jb = e % TS;
            var bv = 0.0;
            if (k0 + kb < k && j0 + jb < n) {
                bv = W[b + (k0 + kb) * n + j0 + jb];
            }
            Bs[kb * TS + jb] = bv;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < TK; kk++) {
            let ar = kk * TS + lid.y;
            let br = kk * TS + lid.x;
            let bb = vec4<f32>(Bs[br], Bs[br + 16u], Bs[br + 32u], Bs[br + 48u]);
            c0 = fma(vec4<f32>(As[ar]), bb, c0);
            c1 = fma(vec4<f32>(As[ar + 16u]), bb, c1);
            c2 = fma(vec4<f32>(As[ar + 32u]), bb, c2);
            c3 = fma(vec4<f32>(As[ar + 48u]), bb, c3);
        }
        workgroupBarrier();
    }
    c_store(r, j, c0);
    c_store(r + 16u, j, c1);
    c_store(r + 32u, j, c2);
    c_store(r + 48u, j, c3);
}

// n_dst h rowptr col src hid out: out[d] = [mean_e h_src[col[e]] | mean_e hid[e]] (2h wide), zero without edges.
@compute @workgroup_size(64)
fn mean_gather(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    let h = p(1u);
    let w = 2u * h;
    if (i >= p(0u) * w) {
        return;
    }
    let d = i / w;
    let c = i % w;
    let rp = p(2u);
    let e0 = U[rp + d];
    let e1 = U[rp + d + 1u];
    var s = 0.0;
    if (c < h) {
        let col = p(3u);
        let src = p(4u);
        for (var e = e0; e < e1; e++) {
            s = s + F[src + U[col + e] * h + c];
        }
    } else {
        let hid = p(5u) + c - h;
        for (var e = e0; e < e1; e++) {
            s = s + F[hid + e * h];
        }
    }
    if (e1 > e0) {
        s = s * (1.0 / f32(e1 - e0));
    }
    F[p(6u) + i] = s;
}

// n_active heads c rowptr ccol active xl xr ee att scores out slope: one invocation per (destination with
// edges, head): scores, max, exponentials and sum, then the weighted messages added to out's row.
@compute @workgroup_size(64)
fn gat(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    let heads = p(1u);
    if (i >= p(0u) * heads) {
        return;
    }
    let pa = i / heads;
    let hd = i % heads;
    let c = p(2u);
    let h = heads * c;
    let rp = p(3u);
    let ccol = p(4u);
    let row = U[p(5u) + pa];
    let xl = p(6u) + hd * c;
    let xr = p(7u) + pa * h + hd * c;
    let ee = p(8u) + hd * c;
    let att = p(9u) + hd * c;
    let sc = p(10u) + hd;
    let slope = pf(12u);
    let e0 = U[rp + row];
    let e1 = U[rp + row + 1u];
    var mx = 0.0;
    for (var e = e0; e < e1; e++) {
        let j = U[ccol + e];
        var s = 0.0;
        for (var ch = 0u; ch < c; ch++) {
            let x = F[xl + j * h + ch] + F[xr + ch] + F[ee + e * h + ch];
            s = fma(W[att + ch], leaky(x, slope), s);
        }
        F[sc + e * heads] = s;
        if (e == e0 || s > mx) {
            mx = s;
        }
    }
    var sum = 0.0;
    for (var e = e0; e < e1; e++) {
        let w = exp(F[sc + e * heads] - mx);
        F[sc + e * heads] = w;
        sum = sum + w;
    }
    let den = sum + 1e-16;
    let out = p(11u) + row * h + hd * c;
    for (var ch = 0u; ch < c; ch++) {
        var acc = F[out + ch];
        for (var e = e0; e < e1; e++) {
            let j = U[ccol + e];
            acc = acc + (F[sc + e * heads] / den) * F[xl + j * h + ch];
        }
        F[out + ch] = acc;
    }
}

// rows w h acc gamma beta eps: h = LayerNorm(h + relu(acc)), one invocation per row.
@compute @workgroup_size(64)
fn norm(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = index(gid, nwg);
    if (r >= p(0u)) {
        return;
    }
    let w = p(1u);
    let hb = p(2u) + r * w;
    let ab = p(3u) + r * w;
    var sum = 0.0;
    for (var c = 0u; c < w; c++) {
        let v = F[hb + c] + relu(F[ab + c]);
        F[hb + c] = v;
        sum = sum + v;
    }
    let mean = sum / f32(w);
    var sq = 0.0;
    for (var c = 0u; c < w; c++) {
        let d = F[hb + c] - mean;
        sq = sq + d * d;
    }
    let inv = 1.0 / sqrt(sq / f32(w) + pf(6u));
    let g = p(4u);
    let b = p(5u);
    for (var c = 0u; c < w; c++) {
        F[hb + c] = (F[hb + c] - mean) * inv * W[g + c] + W[b + c];
    }
}

// rows w dst ldd src lds idx bias mask mstride: dst[r] = mask[r] ? src[idx[r]] + bias : 0.
@compute @workgroup_size(64)
fn gather_rows(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    let w = p(1u);
    if (i >= p(0u) * w) {
        return;
    }
    let r = i / w;
    let c = i % w;
    var sr = r;
    if (p(6u) != NONE) {
        sr = U[p(6u) + r];
    }
    var v = F[p(4u) + sr * p(5u) + c];
    if (p(7u) != NONE) {
        v = v + W[p(7u) + c];
    }
    if (p(8u) != NONE && U[p(8u) + r * p(9u)] == 0u) {
        v = 0.0;
    }
    F[p(2u) + r * p(3u) + c] = v;
}

// rows w dst src idx: dst[r] += W[src + idx[r] * w] (idx NONE: row 0, a bias).
@compute @workgroup_size(64)
fn add_rows(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    let w = p(1u);
    if (i >= p(0u) * w) {
        return;
    }
    let r = i / w;
    let c = i % w;
    var sr = 0u;
    if (p(4u) != NONE) {
        sr = U[p(4u) + r];
    }
    let d = p(2u) + i;
    F[d] = F[d] + W[p(3u) + sr * w + c];
}

// rows w dst idx: dst[idx[r]] = 0.
@compute @workgroup_size(64)
fn zero_rows(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    let w = p(1u);
    if (i >= p(0u) * w) {
        return;
    }
    F[p(2u) + U[p(3u) + i / w] * w + i % w] = 0.0;
}

// count ch px bits out: bit-packed patches [patch][channel][row][px / 8] -> +-1 floats, HWC per patch.
@compute @workgroup_size(64)
fn unpack(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    let ch = p(1u);
    let px = p(2u);
    let per = px * px * ch;
    if (i >= p(0u) * per) {
        return;
    }
    let pt = i / per;
    let rem = i % per;
    let pix = rem / ch;
    let c = rem % ch;
    let y = pix / px;
    let x = pix % px;
    let bi = pt * (per / 8u) + (c * px + y) * (px / 8u) + x / 8u;
    let byte = (U[p(3u) + bi / 4u] >> ((bi % 4u) * 8u)) & 0xffu;
    let bit = (byte >> (7u - x % 8u)) & 1u;
    F[p(4u) + i] = select(-1.0, 1.0, bit == 1u);
}

// count op oc src dst: the last activation (HWC) of each patch flattened in PyTorch's CHW order.
@compute @workgroup_size(64)
fn flatten(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    let op = p(1u);
    let oc = p(2u);
    let per = op * oc;
    if (i >= p(0u) * per) {
        return;
    }
    let pt = i / per;
    let rem = i % per;
    let c = rem / op;
    let q = rem % op;
    F[p(4u) + i] = F[p(3u) + pt * per + q * oc + c];
}

// rows f K k x cur o out: out[a][k] = position of agent a's current node + the head's 2f offsets.
@compute @workgroup_size(64)
fn traj(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    let width = 2u * p(1u);
    if (i >= p(0u) * width) {
        return;
    }
    let a = i / width;
    let j = i % width;
    let pos = F[p(4u) + U[p(5u) + a] * 4u + j % 2u];
    F[p(7u) + (a * p(2u) + p(3u)) * width + j] = pos + F[p(6u) + i];
}

// rows K k o out: out[a][k] = o[a].
@compute @workgroup_size(64)
fn score(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let a = index(gid, nwg);
    if (a >= p(0u)) {
        return;
    }
    F[p(4u) + a * p(1u) + p(2u)] = F[p(3u) + a];
}

// rows K src dst: softmax of each row of K scores.
@compute @workgroup_size(64)
fn softmax(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = index(gid, nwg);
    if (r >= p(0u)) {
        return;
    }
    let k = p(1u);
    let s = p(2u) + r * k;
    let d = p(3u) + r * k;
    var mx = F[s];
    for (var j = 1u; j < k; j++) {
        mx = max(mx, F[s + j]);
    }
    var sum = 0.0;
    for (var j = 0u; j < k; j++) {
        let e = exp(F[s + j] - mx);
        F[d + j] = e;
        sum = sum + e;
    }
    for (var j = 0u; j < k; j++) {
        F[d + j] = F[d + j] / sum;
    }
}
