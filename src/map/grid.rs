//! A uniform grid of item indices over the map plane (CSR over cells): the segment and raster-primitive lookups
//! of a compiled map, stored in the pack.

/// Most cells of a [`Grid`]. Past it the cell doubles until it fits: the table of a map whose few lanelets lie
/// tens of kilometres apart stays small (a 1.3 KB OSM with two lanelets 42 km apart made a 167 MB pack of empty
/// 10 m cells). Every query gives the same candidates whatever the cell size.
pub const MAX_GRID_CELLS: usize = 1 << 20;

/// Most (cell, item) entries of a [`Grid`] (an item is listed in every cell its box touches); the cell doubles
/// past it, as for [`MAX_GRID_CELLS`].
pub const MAX_GRID_ENTRIES: usize = 1 << 22;

/// A uniform grid of item indices (CSR over cells).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Grid {
    pub x0: f64,
    pub y0: f64,
    pub cell: f64,
    pub nx: usize,
    pub ny: usize,
    pub ptr: Vec<i64>,
    pub items: Vec<i64>,
}

impl Grid {
    /// Builds a grid over `boxes` (each item is listed in every cell its box touches), with cells of `cell` metres,
    /// or of `cell` doubled as often as [`MAX_GRID_CELLS`] and [`MAX_GRID_ENTRIES`] need.
    pub fn build(boxes: &[[f64; 4]], mut cell: f64) -> Grid {
        let mut b = [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ];
        for x in boxes {
            b = [
                b[0].min(x[0]),
                b[1].min(x[1]),
                b[2].max(x[2]),
                b[3].max(x[3]),
            ];
        }
        if boxes.is_empty() {
            b = [0.0, 0.0, 0.0, 0.0];
        }
        let span = |lo: f64, hi: f64, cell: f64| ((hi - lo) / cell).floor() as usize + 1;
        let fits = |cell: f64| {
            let (nx, ny) = (span(b[0], b[2], cell), span(b[1], b[3], cell));
            let mut entries = 0usize;
            for x in boxes {
                let cx = span(b[0], x[2], cell) - ((x[0] - b[0]) / cell).floor() as usize;
                let cy = span(b[1], x[3], cell) - ((x[1] - b[1]) / cell).floor() as usize;
                entries = entries.saturating_add(cx.saturating_mul(cy));
            }
            nx.saturating_mul(ny) <= MAX_GRID_CELLS && entries <= MAX_GRID_ENTRIES
        };
        // One cell over the whole extent always fits (one entry per item, and item counts are bounded upstream).
        while !fits(cell) && span(b[0], b[2], cell).max(span(b[1], b[3], cell)) > 1 {
            cell *= 2.0;
        }
        let nx = span(b[0], b[2], cell).max(1);
        let ny = span(b[1], b[3], cell).max(1);
        let mut g = Grid {
            x0: b[0],
            y0: b[1],
            cell,
            nx,
            ny,
            ptr: vec![0; nx * ny + 1],
            items: Vec::new(),
        };
        let mut cells: Vec<Vec<i64>> = vec![Vec::new(); nx * ny];
        for (i, x) in boxes.iter().enumerate() {
            let (cx0, cy0) = g.cell_of(x[0], x[1]);
            let (cx1, cy1) = g.cell_of(x[2], x[3]);
            for cy in cy0..=cy1 {
                for cx in cx0..=cx1 {
                    cells[cy * nx + cx].push(i as i64);
                }
            }
        }
        for (c, items) in cells.iter().enumerate() {
            g.items.extend_from_slice(items);
            g.ptr[c + 1] = g.items.len() as i64;
        }
        g
    }

    /// Cell containing a point, clamped to the grid.
    pub fn cell_of(&self, x: f64, y: f64) -> (usize, usize) {
        let cx = ((x - self.x0) / self.cell)
            .floor()
            .clamp(0.0, (self.nx - 1) as f64) as usize;
        let cy = ((y - self.y0) / self.cell)
            .floor()
            .clamp(0.0, (self.ny - 1) as f64) as usize;
        (cx, cy)
    }
}

/// Cells at Chebyshev distance exactly `ring` from `(cx, cy)`, clipped to the grid.
pub(crate) fn ring_cells(
    cx: usize,
    cy: usize,
    ring: usize,
    nx: usize,
    ny: usize,
) -> impl Iterator<Item = (usize, usize)> {
    let (cx, cy, r) = (cx as isize, cy as isize, ring as isize);
    (cy - r..=cy + r)
        .flat_map(move |y| (cx - r..=cx + r).map(move |x| (x, y)))
        .filter(move |&(x, y)| {
            (x - cx).abs().max((y - cy).abs()) == r
                && x >= 0
                && y >= 0
                && (x as usize) < nx
                && (y as usize) < ny
        })
        .map(|(x, y)| (x as usize, y as usize))
}
