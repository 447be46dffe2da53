//! Pictures of maps (and, later, scenes): a small RGB canvas with polygon and thick-line drawing, written as PNG
//! (zlib via miniz_oxide, CRC-32 from the zip reader) or SVG.

use std::fmt::Write as _;

use trajgraph::map::compiled::{CompiledMap, AREA_KINDS, LINE_KINDS, SUBTYPES};

pub type Rgb = [u8; 3];

/// An RGB image.
pub struct Canvas {
    pub w: usize,
    pub h: usize,
    pub px: Vec<u8>,
}

impl Canvas {
    pub fn new(w: usize, h: usize, bg: Rgb) -> Canvas {
        let mut px = vec![0u8; w * h * 3];
        for p in px.chunks_exact_mut(3) {
            p.copy_from_slice(&bg);
        }
        Canvas { w, h, px }
    }

    fn blend(&mut self, x: usize, y: usize, c: Rgb, alpha: f64) {
        let i = (y * self.w + x) * 3;
        for k in 0..3 {
            self.px[i + k] =
                (f64::from(self.px[i + k]) * (1.0 - alpha) + f64::from(c[k]) * alpha).round() as u8;
        }
    }

    /// Fills a polygon given in pixel coordinates (even-odd, pixel centres).
    pub fn fill(&mut self, poly: &[[f64; 2]], c: Rgb, alpha: f64) {
        if poly.len() < 3 {
            return;
        }
        let ymin = poly
            .iter()
            .map(|p| p[1])
            .fold(f64::INFINITY, f64::min)
            .max(0.0);
        let ymax = poly
            .iter()
            .map(|p| p[1])
            .fold(f64::NEG_INFINITY, f64::max)
            .min(self.h as f64 - 1.0);
        if ymax < ymin {
            return;
        }
        let mut xs = Vec::new();
        for y in ymin.ceil() as usize..=ymax.floor() as usize {
            let yc = y as f64 + 0.5;
            xs.clear();
            for i in 0..poly.len() {
                let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
                if (a[1] <= yc) != (b[1] <= yc) {
                    xs.push(a[0] + (yc - a[1]) * (b[0] - a[0]) / (b[1] - a[1]));
                }
            }
            xs.sort_by(f64::total_cmp);
            for pair in xs.chunks_exact(2) {
                let x0 = pair[0].max(0.0).ceil() as usize;
                let x1 = pair[1].min(self.w as f64 - 1.0);
                if x1 < 0.0 {
                    continue;
                }
                for x in x0..=(x1.floor() as usize).min(self.w - 1) {
                    self.blend(x, y, c, alpha);
                }
            }
        }
    }

    /// A polyline of width `w` pixels; `dash` draws every other `dash`-pixel stretch.
    pub fn line(&mut self, pts: &[[f64; 2]], width: f64, c: Rgb, dash: Option<f64>) {
        let half = (width / 2.0).max(0.5);
        let mut along = 0.0;
        for s in pts.windows(2) {
            let (a, b) = (s[0], s[1]);
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let l = (dx * dx + dy * dy).sqrt();
            if l == 0.0 {
                continue;
            }
            let pieces: Vec<(f64, f64)> = match dash {
                None => vec![(0.0, l)],
                Some(d) => {
                    let mut v = Vec::new();
                    let mut t = 0.0;
                    while t < l {
                        let phase = ((along + t) / d).floor() as i64;
                        let end = ((phase + 1) as f64 * d - along).min(l);
                        if phase % 2 == 0 {
                            v.push((t, end));
                        }
                        t = end.max(t + 1e-9);
                    }
                    v
                }
            };
            for (t0, t1) in pieces {
                let (ux, uy) = (dx / l, dy / l);
                let p0 = [a[0] + ux * t0, a[1] + uy * t0];
                let p1 = [a[0] + ux * t1, a[1] + uy * t1];
                let (nx, ny) = (-uy * half, ux * half);
                self.fill(
                    &[
                        [p0[0] + nx, p0[1] + ny],
                        [p1[0] + nx, p1[1] + ny],
                        [p1[0] - nx, p1[1] - ny],
                        [p0[0] - nx, p0[1] - ny],
                    ],
                    c,
                    1.0,
                );
            }
            along += l;
        }
    }

    /// A filled disc.
    pub fn dot(&mut self, p: [f64; 2], r: f64, c: Rgb) {
        let n = 16;
        let poly: Vec<[f64; 2]> = (0..n)
            .map(|i| {
                let a = i as f64 * std::f64::consts::TAU / n as f64;
                [p[0] + r * a.cos(), p[1] + r * a.sin()]
            })
            .collect();
        self.fill(&poly, c, 1.0);
    }

    /// Text in a 5 x 7 pixel font (capitals, digits and `-_.,:()/+=%`; lower case is drawn as capitals, other
    /// characters as `?`), `scale` pixels per font pixel, top-left corner at (`x`, `y`), on a light box so it reads
    /// over any picture. Returns the width drawn, pixels.
    pub fn text(&mut self, x: usize, y: usize, s: &str, scale: usize, c: Rgb) -> usize {
        let scale = scale.max(1);
        let adv = 6 * scale;
        let width = s.chars().count() * adv + scale;
        for yy in y..(y + 9 * scale).min(self.h) {
            for xx in x..(x + width).min(self.w) {
                self.blend(xx, yy, [255, 255, 255], 0.75);
            }
        }
        for (i, ch) in s.chars().enumerate() {
            let rows = glyph(ch.to_ascii_uppercase());
            for (r, bits) in rows.iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) == 0 {
                        continue;
                    }
                    let (x0, y0) = (x + scale + i * adv + col * scale, y + scale + r * scale);
                    for yy in y0..(y0 + scale).min(self.h) {
                        for xx in x0..(x0 + scale).min(self.w) {
                            self.blend(xx, yy, c, 1.0);
                        }
                    }
                }
            }
        }
        width
    }

    /// A legend in the top-left corner: a swatch and a label per entry.
    pub fn legend(&mut self, entries: &[(Rgb, &str)], scale: usize) {
        let line = 10 * scale;
        for (i, (c, label)) in entries.iter().enumerate() {
            let y = 4 + i * line;
            for yy in y + scale..(y + 8 * scale).min(self.h) {
                for xx in 4..(4 + 7 * scale).min(self.w) {
                    self.blend(xx, yy, *c, 1.0);
                }
            }
            self.text(4 + 8 * scale, y, label, scale, [20, 20, 20]);
        }
    }

    /// PNG bytes (8-bit RGB, no interlace).
    pub fn png(&self) -> Vec<u8> {
        let mut raw = Vec::with_capacity(self.h * (self.w * 3 + 1));
        for row in self.px.chunks_exact(self.w * 3) {
            raw.push(0);
            raw.extend_from_slice(row);
        }
        let z = miniz_oxide::deflate::compress_to_vec_zlib(&raw, 6);
        let mut out = Vec::with_capacity(z.len() + 64);
        out.extend_from_slice(&[0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A]);
        let chunk = |out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]| {
            out.extend_from_slice(&(data.len() as u32).to_be_bytes());
            let mut c = kind.to_vec();
            c.extend_from_slice(data);
            out.extend_from_slice(&c);
            out.extend_from_slice(&crate::convert::zip::crc32(&c).to_be_bytes());
        };
        let mut ihdr = Vec::new();
        ihdr.extend_from_slice(&(self.w as u32).to_be_bytes());
        ihdr.extend_from_slice(&(self.h as u32).to_be_bytes());
        ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
        chunk(&mut out, b"IHDR", &ihdr);
        chunk(&mut out, b"IDAT", &z);
        chunk(&mut out, b"IEND", &[]);
        out
    }
}

/// World-to-pixel transform fitting a box into an image (y up in the world, down in the image).
#[derive(Clone, Copy)]
pub struct View {
    pub x0: f64,
    pub y1: f64,
    pub scale: f64,
    pub w: usize,
    pub h: usize,
}

impl View {
    pub fn fit(b: [f64; 4], max_px: usize, margin_m: f64) -> View {
        let (w_m, h_m) = (b[2] - b[0] + 2.0 * margin_m, b[3] - b[1] + 2.0 * margin_m);
        let scale = max_px as f64 / w_m.max(h_m).max(1.0);
        View {
            x0: b[0] - margin_m,
            y1: b[3] + margin_m,
            scale,
            w: (w_m * scale).ceil().max(1.0) as usize,
            h: (h_m * scale).ceil().max(1.0) as usize,
        }
    }

    pub fn px(&self, p: [f64; 2]) -> [f64; 2] {
        [(p[0] - self.x0) * self.scale, (self.y1 - p[1]) * self.scale]
    }
}

pub fn area_color(kind: &str) -> Rgb {
    match kind {
        "parking" => [205, 205, 220],
        "walkway" => [232, 214, 190],
        "exit" => [210, 210, 210],
        "traffic_island" => [190, 215, 180],
        "vegetation" => [170, 210, 150],
        "building" => [185, 170, 160],
        "keepout" => [235, 190, 190],
        _ => [225, 225, 225],
    }
}

pub fn lanelet_color(subtype: &str) -> Rgb {
    match subtype {
        "crosswalk" => [250, 250, 250],
        "walkway" => [232, 214, 190],
        "bicycle_lane" => [196, 160, 170],
        "rail" => [200, 190, 170],
        _ => [150, 150, 155],
    }
}

/// What [`draw_map`]'s colours mean, for a picture's legend.
pub fn map_legend() -> Vec<(Rgb, &'static str)> {
    vec![
        (lanelet_color("road"), "lanelet (road)"),
        (lanelet_color("crosswalk"), "crosswalk"),
        (lanelet_color("walkway"), "walkway"),
        (lanelet_color("bicycle_lane"), "bicycle lane"),
        (area_color("traffic_island"), "island, green area"),
        ([40, 40, 40], "road border, curb"),
    ]
}

/// Line style: (colour, width in metres, dashed).
pub fn line_style(kind: &str, dashed: bool) -> Option<(Rgb, f64, bool)> {
    Some(match kind {
        "line_thin" => ([255, 255, 255], 0.15, dashed),
        "line_thick" => ([255, 255, 255], 0.3, dashed),
        "curbstone" | "road_border" => ([40, 40, 40], 0.3, false),
        "wall" | "fence" | "guard_rail" => ([90, 60, 40], 0.3, false),
        "stop_line" => ([250, 250, 250], 0.5, false),
        "pedestrian_marking" | "zebra_marking" => ([255, 255, 255], 0.3, false),
        "traffic_light" => ([230, 60, 40], 0.6, false),
        "traffic_sign" => ([40, 90, 220], 0.6, false),
        _ => return None,
    })
}

/// Draws a compiled map into a canvas under `view`.
pub fn draw_map(cv: &mut Canvas, m: &CompiledMap, v: &View) {
    for (i, &k) in m.area_kind.iter().enumerate() {
        let pts: Vec<[f64; 2]> = m.pool[m.area_ptr[i] as usize..m.area_ptr[i + 1] as usize]
            .iter()
            .map(|&p| v.px(p))
            .collect();
        cv.fill(&pts, area_color(AREA_KINDS[k as usize]), 1.0);
    }
    for i in 0..m.num_lanelets() {
        let mut poly: Vec<[f64; 2]> = m.left(i).iter().map(|&p| v.px(p)).collect();
        poly.extend(m.right(i).iter().rev().map(|&p| v.px(p)));
        let st = SUBTYPES
            .get(m.lanelet_subtype[i] as usize)
            .copied()
            .unwrap_or("other");
        cv.fill(&poly, lanelet_color(st), 1.0);
        if st == "crosswalk" {
            cv.line(
                &m.center(i).iter().map(|&p| v.px(p)).collect::<Vec<_>>(),
                2.5 * v.scale,
                [200, 200, 200],
                Some(0.6 * v.scale),
            );
        }
    }
    for i in 0..m.ls_id.len() {
        let kind = LINE_KINDS[m.ls_kind[i] as usize];
        if let Some((c, w, dashed)) = line_style(kind, m.ls_dashed[i] == 1) {
            let pts: Vec<[f64; 2]> = m.pool[m.ls_ptr[i] as usize..m.ls_ptr[i + 1] as usize]
                .iter()
                .map(|&p| v.px(p))
                .collect();
            cv.line(
                &pts,
                (w * v.scale).max(1.0),
                c,
                dashed.then_some((3.0 * v.scale).max(3.0)),
            );
        }
    }
}

/// SVG of a compiled map (metres, y up via a flip transform).
pub fn map_svg(m: &CompiledMap, b: [f64; 4]) -> String {
    let mut s = String::new();
    let (w, h) = (b[2] - b[0] + 20.0, b[3] - b[1] + 20.0);
    let _ = writeln!(s, "<svg xmlns='http://www.w3.org/2000/svg' viewBox='0 0 {w:.1} {h:.1}' width='{:.0}' height='{:.0}'>", w * 2.0, h * 2.0);
    let _ = writeln!(
        s,
        "<rect width='100%' height='100%' fill='rgb(245,245,240)'/>"
    );
    let _ = writeln!(
        s,
        "<g transform='translate({:.3},{:.3}) scale(1,-1)'>",
        -b[0] + 10.0,
        b[3] + 10.0
    );
    let pts = |p: &[[f64; 2]]| {
        p.iter()
            .map(|q| format!("{:.2},{:.2}", q[0], q[1]))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let rgb = |c: Rgb| format!("rgb({},{},{})", c[0], c[1], c[2]);
    for (i, &k) in m.area_kind.iter().enumerate() {
        let p = &m.pool[m.area_ptr[i] as usize..m.area_ptr[i + 1] as usize];
        let _ = writeln!(
            s,
            "<polygon points='{}' fill='{}'><title>area {} {}</title></polygon>",
            pts(p),
            rgb(area_color(AREA_KINDS[k as usize])),
            m.area_id[i],
            AREA_KINDS[k as usize]
        );
    }
    for i in 0..m.num_lanelets() {
        let mut poly = m.left(i).to_vec();
        poly.extend(m.right(i).iter().rev());
        let st = SUBTYPES
            .get(m.lanelet_subtype[i] as usize)
            .copied()
            .unwrap_or("other");
        let _ = writeln!(
            s,
            "<polygon points='{}' fill='{}'><title>lanelet {} {}</title></polygon>",
            pts(&poly),
            rgb(lanelet_color(st)),
            m.lanelet_id[i],
            st
        );
    }
    for i in 0..m.ls_id.len() {
        let kind = LINE_KINDS[m.ls_kind[i] as usize];
        if let Some((c, w, dashed)) = line_style(kind, m.ls_dashed[i] == 1) {
            let p = &m.pool[m.ls_ptr[i] as usize..m.ls_ptr[i + 1] as usize];
            let dash = if dashed {
                " stroke-dasharray='3 3'"
            } else {
                ""
            };
            let _ = writeln!(
                s,
                "<polyline points='{}' fill='none' stroke='{}' stroke-width='{w}'{dash}/>",
                pts(p),
                rgb(c)
            );
        }
    }
    s.push_str("</g>\n</svg>\n");
    s
}

/// Bounding box of everything in a map.
pub fn map_bbox(m: &CompiledMap) -> [f64; 4] {
    let pts = if m.point_xy.is_empty() {
        &m.pool
    } else {
        &m.point_xy
    };
    trajgraph::map::geometry::bbox(pts)
}

/// The rows of a 5 x 7 glyph, most significant of the low five bits leftmost.
fn glyph(c: char) -> [u8; 7] {
    match c {
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        ' ' => [0; 7],
        '-' => [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00],
        '_' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C],
        ',' => [0x00, 0x00, 0x00, 0x00, 0x0C, 0x04, 0x08],
        ':' => [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '/' => [0x00, 0x01, 0x02, 0x04, 0x08, 0x10, 0x00],
        '+' => [0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00],
        '=' => [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        _ => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x00, 0x04],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_draws_inside_the_canvas_and_clips_at_its_edge() {
        let mut cv = Canvas::new(40, 12, [0, 0, 0]);
        let w = cv.text(0, 0, "Ab1", 1, [255, 0, 0]);
        assert_eq!(w, 19);
        let red = cv.px.chunks_exact(3).filter(|p| *p == [255, 0, 0]).count();
        // A: 18 pixels on, B: 20, 1: 10.
        assert_eq!(red, 18 + 20 + 10);
        // Past the right edge: clipped, no panic.
        cv.text(30, 8, "WWWW", 2, [0, 255, 0]);
    }
}
