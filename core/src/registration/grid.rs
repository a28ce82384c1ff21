//! A uniform grid over a prepared set's x, y: the objects near a point
//! without a scan of the whole set. A landmark region holds hundreds of
//! objects, and what registration asks of it is local — an object's
//! neighbours within the signature radius, ICP's nearest same-class partner
//! within a gate of ≤ 2 m — so a scan per question made preparation and ICP
//! grow with the square of the region (measured: 4.2 ms per query at
//! 333-landmark regions, 1.2 ms of it preparation, before this grid).
//!
//! A grid, not a k-d tree: kiddo's tree panics on construction when more
//! than a bucket of objects share one coordinate value, which hostile or
//! quantised input can do; a grid has no such case, and its cost is bounded
//! by capping its cells (a set spread over kilometres gets coarser cells).

use nalgebra::Point3;

/// Most cells along an axis.
const MAX_CELLS_PER_AXIS: usize = 256;

/// Object indices bucketed by cell (compressed rows: `starts[c]..starts[c + 1]`
/// in `items`), each cell's indices ascending.
#[derive(Debug, Clone)]
pub struct Grid {
    lo: [f64; 2],
    /// 1 / the cell's side: a cell's index by a product, not a quotient (ICP asks
    /// for every query object at every iteration; the division was a third
    /// of a look-up). Any monotone map of a coordinate to its cell keeps
    /// the grid exact: a point's cell lies between its square's end cells.
    inv_cell: f64,
    nx: usize,
    ny: usize,
    starts: Vec<u32>,
    items: Vec<u32>,
}

impl Grid {
    /// Buckets `points` into cells of at least `cell_m`.
    pub fn new(points: &[Point3<f64>], cell_m: f64) -> Grid {
        let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
        for p in points {
            lo = [lo[0].min(p.x), lo[1].min(p.y)];
            hi = [hi[0].max(p.x), hi[1].max(p.y)];
        }
        if points.is_empty() {
            (lo, hi) = ([0.0; 2], [0.0; 2]);
        }
        let span = (hi[0] - lo[0]).max(hi[1] - lo[1]);
        let cell_m = cell_m.max(span / MAX_CELLS_PER_AXIS as f64).max(f64::MIN_POSITIVE);
        let nx = ((hi[0] - lo[0]) / cell_m) as usize + 1;
        let ny = ((hi[1] - lo[1]) / cell_m) as usize + 1;
        let mut grid =
            Grid { lo, inv_cell: 1.0 / cell_m, nx, ny, starts: vec![0; nx * ny + 1], items: vec![0; points.len()] };
        let cells: Vec<usize> = points.iter().map(|p| grid.cell_of(p.x, p.y)).collect();
        for &c in &cells {
            grid.starts[c + 1] += 1;
        }
        for c in 0..nx * ny {
            grid.starts[c + 1] += grid.starts[c];
        }
        let mut next = grid.starts.clone();
        for (i, &c) in cells.iter().enumerate() {
            grid.items[next[c] as usize] = i as u32;
            next[c] += 1;
        }
        grid
    }

    fn axis(&self, v: f64, lo: f64, n: usize) -> usize {
        (((v - lo) * self.inv_cell).max(0.0) as usize).min(n - 1)
    }

    fn cell_of(&self, x: f64, y: f64) -> usize {
        self.axis(y, self.lo[1], self.ny) * self.nx + self.axis(x, self.lo[0], self.nx)
    }

    /// Calls `f` with every object index whose cell overlaps the square of
    /// half-side `radius_m` around `p` (a superset of those within the
    /// radius: the caller checks the distance), in no particular order.
    pub fn for_each_near(&self, p: &Point3<f64>, radius_m: f64, mut f: impl FnMut(usize)) {
        if self.items.is_empty() {
            return;
        }
        let (x0, x1) = (self.axis(p.x - radius_m, self.lo[0], self.nx), self.axis(p.x + radius_m, self.lo[0], self.nx));
        let (y0, y1) = (self.axis(p.y - radius_m, self.lo[1], self.ny), self.axis(p.y + radius_m, self.lo[1], self.ny));
        for iy in y0..=y1 {
            let row = iy * self.nx;
            let (a, b) = (self.starts[row + x0] as usize, self.starts[row + x1 + 1] as usize);
            for &i in &self.items[a..b] {
                f(i as usize);
            }
        }
    }

    /// Bytes it holds on the heap.
    pub fn heap_bytes(&self) -> usize {
        (self.starts.capacity() + self.items.capacity()) * std::mem::size_of::<u32>()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn near_by_scan(points: &[Point3<f64>], p: &Point3<f64>, r: f64) -> Vec<usize> {
        (0..points.len()).filter(|&i| (points[i] - p).xy().norm() <= r).collect()
    }

    #[test]
    fn it_finds_every_object_a_scan_finds() {
        // A street-like spread with repeated coordinates (what broke kiddo).
        let mut points: Vec<Point3<f64>> =
            (0..400).map(|i| Point3::new((i as f64 * 7.3) % 311.0 - 40.0, (i as f64 * 3.1) % 23.0, 0.5)).collect();
        points.extend((0..40).map(|_| Point3::new(5.0, 5.0, 1.0)));
        let grid = Grid::new(&points, 8.0);
        for probe in [Point3::new(5.0, 5.0, 0.0), Point3::new(-60.0, 0.0, 0.0), Point3::new(200.0, 11.0, 0.0)] {
            for r in [0.5, 2.0, 25.0, 400.0] {
                let mut found = Vec::new();
                grid.for_each_near(&probe, r, |i| found.push(i));
                let mut within: Vec<usize> =
                    found.into_iter().filter(|&i| (points[i] - probe).xy().norm() <= r).collect();
                within.sort_unstable();
                assert_eq!(within, near_by_scan(&points, &probe, r), "probe {probe:?} r {r}");
            }
        }
    }

    #[test]
    fn a_set_spread_over_kilometres_gets_coarser_cells_not_more_of_them() {
        let points = vec![Point3::new(0.0, 0.0, 0.0), Point3::new(1e7, -1e7, 0.0)];
        let grid = Grid::new(&points, 8.0);
        assert!(grid.nx <= MAX_CELLS_PER_AXIS + 1 && grid.ny <= MAX_CELLS_PER_AXIS + 1);
        let mut found = Vec::new();
        grid.for_each_near(&Point3::new(1e7, -1e7, 0.0), 1.0, |i| found.push(i));
        assert!(found.contains(&1));
        assert!(Grid::new(&[], 8.0).heap_bytes() > 0);
    }
}
