//! The ten binary raster layers of docs/model.md D15, sampled as heading-up patches around an agent.
//!
//! Two ways to make a patch, both from the pack's vector primitives (polygons, and polylines widened to
//! [`LINE_WIDTH_M`]):
//! - [`render_patch`]: rasterise on demand, straight into the rotated patch grid (primitives found through the
//!   pack's grid, polygons filled by scanline at pixel centres, even-odd rule);
//! - [`GlobalRaster`]: rasterise the whole map once into sparse bit-packed tiles, then sample the patch from them
//!   (nearest pixel).
//!
//! benches/maps.rs measures both; on-demand rendering is the one the graph builder uses (docs/maps.md has the
//! numbers and the reason).
//!
//! Patch convention: `px x px` pixels over `size_m x size_m` metres centred on the agent; row 0 is ahead of the
//! agent, column 0 is on its left; bit-packed `[layer][row][px / 8]`, most significant bit = leftmost pixel,
//! bit set = layer present.

use std::collections::HashMap;

use super::geometry::P2;
use super::grid::Grid;

/// Width of line primitives in the rasters (metres): about one patch pixel (50 m / 128 px), so that lines stay
/// visible after the heading-up resampling.
pub const LINE_WIDTH_M: f64 = 0.4;

/// The primitives of a map, borrowed (from a compiled map or a pack).
#[derive(Clone, Copy, Debug)]
pub struct Primitives<'a> {
    pub pool: &'a [P2],
    pub layers: &'a [i64],
    pub polygon: &'a [i64],
    pub width: &'a [f64],
    pub ptr: &'a [i64],
    pub grid: &'a Grid,
}

impl<'a> Primitives<'a> {
    pub fn len(&self) -> usize {
        self.layers.len()
    }

    pub fn is_empty(&self) -> bool {
        self.layers.is_empty()
    }

    pub fn points(&self, i: usize) -> &'a [P2] {
        &self.pool[self.ptr[i] as usize..self.ptr[i + 1] as usize]
    }
}

/// Geometry of a patch.
#[derive(Clone, Copy, Debug)]
pub struct PatchSpec {
    pub px: usize,
    pub size_m: f64,
    pub channels: usize,
}

/// Fills pixel centres of a polygon (vertices in pixel coordinates: x = column, y = row) into one bit plane.
/// Sets the bits of the pixels of `plane` (`cols` x `rows`, rows of `cols / 8` bytes, most significant bit first)
/// whose centres lie inside `poly` (pixel coordinates, even-odd rule).
pub fn fill_polygon(plane: &mut [u8], cols: usize, rows: usize, poly: &[P2], xs: &mut Vec<f64>) {
    let n = poly.len();
    if n < 3 {
        return;
    }
    let (mut ymin, mut ymax) = (f64::INFINITY, f64::NEG_INFINITY);
    for p in poly {
        ymin = ymin.min(p[1]);
        ymax = ymax.max(p[1]);
    }
    let r0 = (ymin - 0.5).ceil().max(0.0) as usize;
    let r1 = ((ymax - 0.5).floor().min(rows as f64 - 1.0)).max(-1.0);
    if r1 < 0.0 {
        return;
    }
    let r1 = r1 as usize;
    for r in r0..=r1.min(rows - 1) {
        let y = r as f64 + 0.5;
        xs.clear();
        for i in 0..n {
            let (a, b) = (poly[i], poly[(i + 1) % n]);
            if (a[1] <= y) != (b[1] <= y) {
                xs.push(a[0] + (y - a[1]) * (b[0] - a[0]) / (b[1] - a[1]));
            }
        }
        xs.sort_unstable_by(f64::total_cmp);
        for pair in xs.chunks_exact(2) {
            let c0 = (pair[0] - 0.5).ceil().max(0.0) as usize;
            let c1 = (pair[1] - 0.5).floor();
            if c1 < 0.0 {
                continue;
            }
            let c1 = (c1 as usize).min(cols - 1);
            for c in c0..=c1 {
                plane[r * cols / 8 + c / 8] |= 0x80 >> (c % 8);
            }
        }
    }
}

/// A segment widened to a rectangle of `half` half-width (pixel coordinates).
pub fn segment_quad(a: P2, b: P2, half: f64) -> [P2; 4] {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let l = (dx * dx + dy * dy).sqrt();
    let (nx, ny) = if l > 0.0 {
        (-dy / l * half, dx / l * half)
    } else {
        (half, 0.0)
    };
    // Extend along the segment by the half width so consecutive quads overlap at the joints.
    let (ex, ey) = if l > 0.0 {
        (dx / l * half, dy / l * half)
    } else {
        (0.0, half)
    };
    [
        [a[0] - ex + nx, a[1] - ey + ny],
        [b[0] + ex + nx, b[1] + ey + ny],
        [b[0] + ex - nx, b[1] + ey - ny],
        [a[0] - ex - nx, a[1] - ey - ny],
    ]
}

/// Pixel coordinates (column, row) of a world point in a patch.
#[inline]
fn to_pixel(p: P2, center: P2, c: f64, s: f64, scale: f64, half_px: f64) -> P2 {
    let (dx, dy) = (p[0] - center[0], p[1] - center[1]);
    let fwd = dx * c + dy * s;
    let right = dx * s - dy * c;
    [half_px + right * scale, half_px - fwd * scale]
}

/// Renders the patch around `center` (map frame) facing `heading_rad` into `out` (`channels * px * px / 8`
/// bytes, cleared first).
///
/// # Panics
/// If `out` has the wrong length (a programming error).
/// Reusable buffers of [`render_patch`]: after the first patches their capacity suffices and rendering allocates
/// nothing.
#[derive(Default)]
pub struct PatchScratch {
    pts: Vec<P2>,
    seen: Vec<usize>,
    xs: Vec<f64>,
}

impl PatchScratch {
    /// Buffers for primitives of up to `points` points (and as many primitives per patch).
    pub fn with_capacity(points: usize) -> PatchScratch {
        PatchScratch {
            pts: Vec::with_capacity(points),
            seen: Vec::with_capacity(points),
            xs: Vec::with_capacity(points),
        }
    }
}

pub fn render_patch(
    prims: &Primitives<'_>,
    spec: &PatchSpec,
    center: P2,
    heading_rad: f64,
    out: &mut [u8],
    scratch: &mut PatchScratch,
) {
    let plane_len = spec.px * spec.px / 8;
    assert_eq!(
        out.len(),
        spec.channels * plane_len,
        "render_patch: output length"
    );
    out.iter_mut().for_each(|b| *b = 0);
    let (c, s) = (libm::cos(heading_rad), libm::sin(heading_rad));
    let scale = spec.px as f64 / spec.size_m;
    let half_px = spec.px as f64 / 2.0;
    // The patch's world bounding box (its circumscribed square).
    let r = spec.size_m * std::f64::consts::FRAC_1_SQRT_2 + LINE_WIDTH_M;
    let g = prims.grid;
    let (cx0, cy0) = g.cell_of(center[0] - r, center[1] - r);
    let (cx1, cy1) = g.cell_of(center[0] + r, center[1] + r);
    scratch.seen.clear();
    for cy in cy0..=cy1 {
        for cx in cx0..=cx1 {
            let cell = cy * g.nx + cx;
            for &item in &g.items[g.ptr[cell] as usize..g.ptr[cell + 1] as usize] {
                let i = item as usize;
                // A primitive spanning several cells is drawn once.
                match scratch.seen.binary_search(&i) {
                    Ok(_) => continue,
                    Err(pos) => scratch.seen.insert(pos, i),
                }
                let pts = prims.points(i);
                let layers = prims.layers[i];
                scratch.pts.clear();
                scratch.pts.extend(
                    pts.iter()
                        .map(|&p| to_pixel(p, center, c, s, scale, half_px)),
                );
                for ch in 0..spec.channels.min(16) {
                    if layers & (1 << ch) == 0 {
                        continue;
                    }
                    let plane = &mut out[ch * plane_len..(ch + 1) * plane_len];
                    if prims.polygon[i] == 1 {
                        fill_polygon(plane, spec.px, spec.px, &scratch.pts, &mut scratch.xs);
                    } else {
                        let half = (prims.width[i] * 0.5 * scale).max(0.5);
                        for w in scratch.pts.windows(2) {
                            fill_polygon(
                                plane,
                                spec.px,
                                spec.px,
                                &segment_quad(w[0], w[1], half),
                                &mut scratch.xs,
                            );
                        }
                    }
                }
            }
        }
    }
}

/// Tile side in pixels of the global raster.
const TILE: usize = 64;

/// The whole map rasterised once into sparse bit-packed tiles (the alternative to on-demand rendering).
pub struct GlobalRaster {
    pub res_m: f64,
    pub x0: f64,
    pub y0: f64,
    pub channels: usize,
    tiles: HashMap<(i64, i64), Vec<u8>>,
}

impl GlobalRaster {
    /// Rasterises every primitive at `res_m` metres per pixel.
    pub fn build(prims: &Primitives<'_>, channels: usize, res_m: f64) -> GlobalRaster {
        let (x0, y0) = (prims.grid.x0 - 10.0, prims.grid.y0 - 10.0);
        let mut g = GlobalRaster {
            res_m,
            x0,
            y0,
            channels,
            tiles: HashMap::new(),
        };
        let tile_bytes = channels * TILE * TILE / 8;
        let mut xs = Vec::new();
        for i in 0..prims.len() {
            let pts = prims.points(i);
            let px: Vec<P2> = pts
                .iter()
                .map(|p| [(p[0] - x0) / res_m, (p[1] - y0) / res_m])
                .collect();
            let shapes: Vec<Vec<P2>> = if prims.polygon[i] == 1 {
                vec![px]
            } else {
                let half = (prims.width[i] * 0.5 / res_m).max(0.5);
                px.windows(2)
                    .map(|w| segment_quad(w[0], w[1], half).to_vec())
                    .collect()
            };
            for shape in shapes {
                let b = super::geometry::bbox(&shape);
                for ty in (b[1] / TILE as f64).floor() as i64..=(b[3] / TILE as f64).floor() as i64
                {
                    for tx in
                        (b[0] / TILE as f64).floor() as i64..=(b[2] / TILE as f64).floor() as i64
                    {
                        let local: Vec<P2> = shape
                            .iter()
                            .map(|p| {
                                [
                                    p[0] - (tx * TILE as i64) as f64,
                                    p[1] - (ty * TILE as i64) as f64,
                                ]
                            })
                            .collect();
                        let tile = g
                            .tiles
                            .entry((tx, ty))
                            .or_insert_with(|| vec![0u8; tile_bytes]);
                        for ch in 0..channels.min(16) {
                            if prims.layers[i] & (1 << ch) != 0 {
                                fill_polygon(
                                    &mut tile[ch * TILE * TILE / 8..(ch + 1) * TILE * TILE / 8],
                                    TILE,
                                    TILE,
                                    &local,
                                    &mut xs,
                                );
                            }
                        }
                    }
                }
            }
        }
        g
    }

    /// Bytes held by the tiles.
    pub fn bytes(&self) -> usize {
        self.tiles.len() * self.channels * TILE * TILE / 8
    }

    /// Whether layer `ch` covers the pixel containing the map point `(wx, wy)`.
    pub fn get(&self, ch: usize, wx: f64, wy: f64) -> bool {
        if ch >= self.channels {
            return false;
        }
        let gx = ((wx - self.x0) / self.res_m).floor() as i64;
        let gy = ((wy - self.y0) / self.res_m).floor() as i64;
        let Some(tile) = self
            .tiles
            .get(&(gx.div_euclid(TILE as i64), gy.div_euclid(TILE as i64)))
        else {
            return false;
        };
        let (lx, ly) = (
            gx.rem_euclid(TILE as i64) as usize,
            gy.rem_euclid(TILE as i64) as usize,
        );
        tile[ch * TILE * TILE / 8 + ly * TILE / 8 + lx / 8] & (0x80 >> (lx % 8)) != 0
    }

    /// Samples a patch (nearest pixel) into `out`, like [`render_patch`].
    pub fn sample_patch(&self, spec: &PatchSpec, center: P2, heading_rad: f64, out: &mut [u8]) {
        let plane_len = spec.px * spec.px / 8;
        out.iter_mut().for_each(|b| *b = 0);
        let (c, s) = (libm::cos(heading_rad), libm::sin(heading_rad));
        let res = spec.size_m / spec.px as f64;
        let half = spec.px as f64 / 2.0;
        for r in 0..spec.px {
            let fwd = (half - 0.5 - r as f64) * res;
            for col in 0..spec.px {
                let right = (col as f64 + 0.5 - half) * res;
                let wx = center[0] + fwd * c + right * s;
                let wy = center[1] + fwd * s - right * c;
                let gx = ((wx - self.x0) / self.res_m).floor() as i64;
                let gy = ((wy - self.y0) / self.res_m).floor() as i64;
                let (tx, ty) = (gx.div_euclid(TILE as i64), gy.div_euclid(TILE as i64));
                let Some(tile) = self.tiles.get(&(tx, ty)) else {
                    continue;
                };
                let (lx, ly) = (
                    gx.rem_euclid(TILE as i64) as usize,
                    gy.rem_euclid(TILE as i64) as usize,
                );
                for ch in 0..spec.channels {
                    let t = &tile[ch * TILE * TILE / 8..];
                    if t[ly * TILE / 8 + lx / 8] & (0x80 >> (lx % 8)) != 0 {
                        out[ch * plane_len + r * spec.px / 8 + col / 8] |= 0x80 >> (col % 8);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn prims_of(
        polys: Vec<(i64, bool, Vec<P2>)>,
    ) -> (Vec<P2>, Vec<i64>, Vec<i64>, Vec<f64>, Vec<i64>, Grid) {
        let mut pool = Vec::new();
        let (mut layers, mut polygon, mut width, mut ptr, mut boxes) =
            (Vec::new(), Vec::new(), Vec::new(), vec![0i64], Vec::new());
        for (l, poly, pts) in polys {
            boxes.push(super::super::geometry::bbox(&pts));
            pool.extend(pts);
            ptr.push(pool.len() as i64);
            layers.push(l);
            polygon.push(i64::from(poly));
            width.push(0.4);
        }
        let grid = Grid::build(&boxes, 25.0);
        (pool, layers, polygon, width, ptr, grid)
    }

    #[test]
    fn a_square_ahead_lands_in_the_top_half_and_rotates_with_the_heading() {
        // A 10 m square 10..20 m east of the agent, layer 0.
        let (pool, layers, polygon, width, ptr, grid) = prims_of(vec![(
            1,
            true,
            vec![[10.0, -5.0], [20.0, -5.0], [20.0, 5.0], [10.0, 5.0]],
        )]);
        let prims = Primitives {
            pool: &pool,
            layers: &layers,
            polygon: &polygon,
            width: &width,
            ptr: &ptr,
            grid: &grid,
        };
        let spec = PatchSpec {
            px: 128,
            size_m: 50.0,
            channels: 2,
        };
        let mut out = vec![0u8; 2 * 128 * 16];
        let mut scratch = PatchScratch::default();
        let bit = |out: &[u8], r: usize, c: usize| out[r * 16 + c / 8] & (0x80 >> (c % 8)) != 0;
        // Facing east: the square is ahead (rows above the centre), centred left-right.
        render_patch(&prims, &spec, [0.0, 0.0], 0.0, &mut out, &mut scratch);
        let ahead_row = (64.0 - 15.0 * 128.0 / 50.0) as usize;
        assert!(bit(&out, ahead_row, 64));
        assert!(!bit(&out, 96, 64));
        assert!(
            out[128 * 16..].iter().all(|&b| b == 0),
            "layer 1 must stay empty"
        );
        // Facing north: the square is on the right.
        render_patch(
            &prims,
            &spec,
            [0.0, 0.0],
            std::f64::consts::FRAC_PI_2,
            &mut out,
            &mut scratch,
        );
        assert!(bit(&out, 64, 64 + 38));
        assert!(!bit(&out, 64, 64 - 38));
        // The global raster agrees on the interior.
        let g = GlobalRaster::build(&prims, 2, 0.2);
        let mut out2 = vec![0u8; out.len()];
        g.sample_patch(&spec, [0.0, 0.0], std::f64::consts::FRAC_PI_2, &mut out2);
        assert!(bit(&out2, 64, 64 + 38));
        let differ = out
            .iter()
            .zip(&out2)
            .map(|(a, b)| (a ^ b).count_ones())
            .sum::<u32>();
        let set = out.iter().map(|a| a.count_ones()).sum::<u32>();
        assert!(differ * 10 < set, "{differ} of {set} pixels differ");
    }
}
