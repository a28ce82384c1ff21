//! DBSCAN (Ester et al. 1996) on 3-D points, two ways:
//!
//! - [`dbscan_grid`]: exact grid DBSCAN (Gunawan 2013; Gan & Tao 2015). Points
//!   are binned into cubes of side ε/√3, so any two points of one cube are
//!   within ε: a cube holding ≥ `min_points` points is all core without a
//!   single distance test, which is what makes a 2 m radius on 40k building
//!   points cheap. Core points of neighbouring cubes are joined when any pair
//!   lies within ε; border points join a core neighbour's cluster.
//! - [`dbscan_plain`]: the textbook algorithm on a kd-tree (kiddo), kept as
//!   the reference the grid version is tested against.
//!
//! Both count a point among its own neighbours (`|N_ε(p)| ≥ min_points`).
//! Core points get identical clusters from both; a border point within ε of
//! two clusters may go to either (DBSCAN itself leaves that open).

use std::collections::HashMap;

use rustc_hash::FxHashMap;

use kiddo::{KdTree, SquaredEuclidean};

/// Cluster label per point: `Some(cluster)` or `None` for noise.
pub type ClusterLabels = Vec<Option<u32>>;

type CellKey = (i32, i32, i32);

fn dist2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

/// Offsets of the cells that may hold a point within ε of a point of cell 0.
fn neighbour_offsets() -> Vec<CellKey> {
    // With side s = ε/√3, the gap between cells k apart on an axis is (k−1)s;
    // a cell can hold a neighbour iff Σ max(|d|−1, 0)² · s² < ε² = 3s².
    let mut out = Vec::new();
    for dx in -2i32..=2 {
        for dy in -2i32..=2 {
            for dz in -2i32..=2 {
                let gap: i32 = [dx, dy, dz].iter().map(|d| (d.abs() - 1).max(0).pow(2)).sum();
                if gap < 3 {
                    out.push((dx, dy, dz));
                }
            }
        }
    }
    out
}

/// Cell keys are small integers and not attacker-chosen: FxHash (rustc's
/// hasher) instead of SipHash, which costs more than the rest of a lookup here.
type CellMap = FxHashMap<CellKey, u32>;

struct Grid {
    side: f32,
    /// Point indices sorted by cell.
    order: Vec<u32>,
    /// Per cell: range in `order`.
    cells: Vec<(u32, u32)>,
    keys: Vec<CellKey>,
    /// Per cell: the cells that may hold a point within ε (itself included).
    neighbours: Vec<Vec<u32>>,
}

impl Grid {
    fn new(points: &[[f32; 3]], side: f32) -> Grid {
        let key =
            |p: &[f32; 3]| ((p[0] / side).floor() as i32, (p[1] / side).floor() as i32, (p[2] / side).floor() as i32);
        let mut keyed: Vec<(CellKey, u32)> = points.iter().enumerate().map(|(i, p)| (key(p), i as u32)).collect();
        keyed.sort_unstable();
        let mut grid = Grid {
            side,
            order: Vec::with_capacity(points.len()),
            cells: Vec::new(),
            keys: Vec::new(),
            neighbours: Vec::new(),
        };
        for (i, (k, p)) in keyed.iter().enumerate() {
            if grid.keys.last() != Some(k) {
                grid.keys.push(*k);
                grid.cells.push((i as u32, i as u32));
            }
            grid.cells.last_mut().expect("pushed above").1 = i as u32 + 1;
            grid.order.push(*p);
        }
        // Cells are sorted by (x, y, z): each (x, y) column is a contiguous run,
        // so a neighbourhood is 25 column lookups and short z scans.
        let mut columns: FxHashMap<(i32, i32), (u32, u32)> = FxHashMap::default();
        for (c, k) in grid.keys.iter().enumerate() {
            columns.entry((k.0, k.1)).and_modify(|r| r.1 = c as u32 + 1).or_insert((c as u32, c as u32 + 1));
        }
        let mut reachable = [false; 125];
        for (dx, dy, dz) in neighbour_offsets() {
            reachable[((dx + 2) * 25 + (dy + 2) * 5 + (dz + 2)) as usize] = true;
        }
        grid.neighbours = grid
            .keys
            .iter()
            .map(|&(x, y, z)| {
                let mut out = Vec::new();
                for dx in -2i32..=2 {
                    for dy in -2i32..=2 {
                        let Some(&(lo, hi)) = columns.get(&(x + dx, y + dy)) else { continue };
                        let run = &grid.keys[lo as usize..hi as usize];
                        let start = run.partition_point(|k| k.2 < z - 2);
                        for (i, k) in run.iter().enumerate().skip(start) {
                            if k.2 > z + 2 {
                                break;
                            }
                            if reachable[((dx + 2) * 25 + (dy + 2) * 5 + (k.2 - z + 2)) as usize] {
                                out.push(lo + i as u32);
                            }
                        }
                    }
                }
                out
            })
            .collect();
        grid
    }

    fn members(&self, cell: u32) -> &[u32] {
        let (a, b) = self.cells[cell as usize];
        &self.order[a as usize..b as usize]
    }

    /// Squared distances from `p` to the nearest and farthest points of `cell`'s cube.
    fn box_dist2(&self, cell: u32, p: &[f32; 3]) -> (f32, f32) {
        let k = self.keys[cell as usize];
        let lo = [k.0 as f32 * self.side, k.1 as f32 * self.side, k.2 as f32 * self.side];
        let (mut near, mut far) = (0f32, 0f32);
        for a in 0..3 {
            let (l, h) = (lo[a], lo[a] + self.side);
            let d_near = (l - p[a]).max(0.0).max(p[a] - h);
            let d_far = (p[a] - l).abs().max((h - p[a]).abs());
            near += d_near * d_near;
            far += d_far * d_far;
        }
        (near, far)
    }
}

fn find(parent: &mut [u32], mut x: u32) -> u32 {
    while parent[x as usize] != x {
        parent[x as usize] = parent[parent[x as usize] as usize];
        x = parent[x as usize];
    }
    x
}

/// Axis-aligned bounds of a point subset.
fn bounds(points: &[[f32; 3]], idx: &[u32]) -> ([f32; 3], [f32; 3]) {
    let mut lo = [f32::MAX; 3];
    let mut hi = [f32::MIN; 3];
    for &i in idx {
        for a in 0..3 {
            lo[a] = lo[a].min(points[i as usize][a]);
            hi[a] = hi[a].max(points[i as usize][a]);
        }
    }
    (lo, hi)
}

fn bounds_gap2(a: &([f32; 3], [f32; 3]), b: &([f32; 3], [f32; 3])) -> f32 {
    (0..3).map(|k| (b.0[k] - a.1[k]).max(a.0[k] - b.1[k]).max(0.0).powi(2)).sum()
}

/// Exact grid DBSCAN; cluster ids are dense from 0 in order of first point.
pub fn dbscan_grid(points: &[[f32; 3]], eps_m: f32, min_points: usize) -> ClusterLabels {
    dbscan_grid_weighted(points, None, eps_m, min_points)
}

/// DBSCAN after voxel downsampling: points are merged into cubes of side
/// `voxel_m`, each cube's centroid carries its point count as a weight, and
/// weighted grid DBSCAN (a centroid is core when the weights within ε sum to
/// `min_points`) clusters the centroids; every point takes its cube's label.
/// A point's position moves by at most `voxel_m·√3/2`, so neighbourhoods are
/// exact up to that margin — `tests/` bound the effect on real scans.
pub fn dbscan_voxel(points: &[[f32; 3]], eps_m: f32, min_points: usize, voxel_m: f32) -> ClusterLabels {
    if voxel_m <= 0.0 {
        return dbscan_grid(points, eps_m, min_points);
    }
    let mut index = CellMap::default();
    let mut sums: Vec<([f64; 3], usize)> = Vec::new();
    let mut voxel_of = Vec::with_capacity(points.len());
    for p in points {
        let k = ((p[0] / voxel_m).floor() as i32, (p[1] / voxel_m).floor() as i32, (p[2] / voxel_m).floor() as i32);
        let v = *index.entry(k).or_insert_with(|| {
            sums.push(([0.0; 3], 0));
            sums.len() as u32 - 1
        });
        let s = &mut sums[v as usize];
        for a in 0..3 {
            s.0[a] += f64::from(p[a]);
        }
        s.1 += 1;
        voxel_of.push(v);
    }
    let centroids: Vec<[f32; 3]> =
        sums.iter().map(|(s, n)| std::array::from_fn(|a| (s[a] / *n as f64) as f32)).collect();
    let weights: Vec<usize> = sums.iter().map(|s| s.1).collect();
    let labels = dbscan_grid_weighted(&centroids, Some(&weights), eps_m, min_points);
    voxel_of.iter().map(|&v| labels[v as usize]).collect()
}

/// Grid DBSCAN where point `i` stands for `weights[i]` points (1 each when `None`).
fn dbscan_grid_weighted(
    points: &[[f32; 3]],
    weights: Option<&[usize]>,
    eps_m: f32,
    min_points: usize,
) -> ClusterLabels {
    let w = |i: u32| weights.map_or(1, |w| w[i as usize]);
    let n = points.len();
    if n == 0 || min_points == 0 || eps_m <= 0.0 {
        return vec![None; n];
    }
    let eps2 = eps_m * eps_m;
    let grid = Grid::new(points, eps_m / 3f32.sqrt());
    let ncells = grid.cells.len();
    let cell_weight: Vec<usize> = (0..ncells as u32).map(|c| grid.members(c).iter().map(|&p| w(p)).sum()).collect();

    // 1. Core points. A cube of ≥ min_points points is all core (its diameter
    //    is ε). Elsewhere a point counts its neighbours, taking whole cubes
    //    that lie inside its ε-ball without testing their points.
    let mut core = vec![false; n];
    for cell in 0..ncells as u32 {
        let members = grid.members(cell);
        if cell_weight[cell as usize] >= min_points {
            members.iter().for_each(|&p| core[p as usize] = true);
            continue;
        }
        let reachable: usize = grid.neighbours[cell as usize].iter().map(|&c| cell_weight[c as usize]).sum();
        if reachable < min_points {
            continue;
        }
        let mut partial: Vec<u32> = Vec::new();
        for &p in members {
            let pp = &points[p as usize];
            // Cubes wholly inside the ball count without tests (`sure`); cubes
            // that touch it might (`possible`); only the undecided test points.
            let (mut sure, mut possible) = (0usize, 0usize);
            partial.clear();
            for &nc in &grid.neighbours[cell as usize] {
                let (near, far) = grid.box_dist2(nc, pp);
                let len = cell_weight[nc as usize];
                if far <= eps2 {
                    sure += len;
                    possible += len;
                } else if near <= eps2 {
                    possible += len;
                    partial.push(nc);
                }
            }
            if sure >= min_points || possible < min_points {
                core[p as usize] = sure >= min_points;
                continue;
            }
            let mut count = sure;
            'cells: for &nc in &partial {
                for &q in grid.members(nc) {
                    if dist2(pp, &points[q as usize]) <= eps2 {
                        count += w(q);
                        if count >= min_points {
                            break 'cells;
                        }
                    } else {
                        possible -= w(q);
                        if possible < min_points {
                            break 'cells;
                        }
                    }
                }
            }
            core[p as usize] = count >= min_points;
        }
    }

    // 2. Join neighbouring cubes whose core points touch.
    let mut parent: Vec<u32> = (0..ncells as u32).collect();
    let core_members: Vec<Vec<u32>> =
        (0..ncells as u32).map(|c| grid.members(c).iter().copied().filter(|&p| core[p as usize]).collect()).collect();
    let core_bounds: Vec<([f32; 3], [f32; 3])> = core_members.iter().map(|m| bounds(points, m)).collect();
    for cell in 0..ncells as u32 {
        if core_members[cell as usize].is_empty() {
            continue;
        }
        for &nc in &grid.neighbours[cell as usize] {
            if nc <= cell || core_members[nc as usize].is_empty() || find(&mut parent, cell) == find(&mut parent, nc) {
                continue;
            }
            if bounds_gap2(&core_bounds[cell as usize], &core_bounds[nc as usize]) > eps2 {
                continue;
            }
            let touch = core_members[cell as usize].iter().any(|&a| {
                core_members[nc as usize].iter().any(|&b| dist2(&points[a as usize], &points[b as usize]) <= eps2)
            });
            if touch {
                let (ra, rb) = (find(&mut parent, cell), find(&mut parent, nc));
                parent[ra.max(rb) as usize] = ra.min(rb);
            }
        }
    }

    // 3. Labels: core points by their cube's component, border points by the
    //    nearest core point within ε.
    let mut root_of_point: Vec<Option<u32>> = vec![None; n];
    for cell in 0..ncells as u32 {
        let root = find(&mut parent, cell);
        for &p in &core_members[cell as usize] {
            root_of_point[p as usize] = Some(root);
        }
        for &p in grid.members(cell).iter().filter(|&&p| !core[p as usize]) {
            let pp = &points[p as usize];
            let mut best: Option<(f32, u32)> = None;
            for &nc in &grid.neighbours[cell as usize] {
                if core_members[nc as usize].is_empty() || grid.box_dist2(nc, pp).0 > eps2 {
                    continue;
                }
                for &q in &core_members[nc as usize] {
                    let d = dist2(pp, &points[q as usize]);
                    if d <= eps2 && best.is_none_or(|(bd, _)| d < bd) {
                        best = Some((d, nc));
                    }
                }
            }
            root_of_point[p as usize] = best.map(|(_, c)| find(&mut parent, c));
        }
    }
    densify(&root_of_point)
}

/// Textbook DBSCAN with kd-tree range queries: the reference for tests.
pub fn dbscan_plain(points: &[[f32; 3]], eps_m: f32, min_points: usize) -> ClusterLabels {
    let n = points.len();
    let mut tree: KdTree<f32, 3> = KdTree::with_capacity(n.max(1));
    for (i, p) in points.iter().enumerate() {
        tree.add(p, i as u64);
    }
    let eps2 = eps_m * eps_m;
    let neighbours = |i: usize| -> Vec<u32> {
        tree.within_unsorted::<SquaredEuclidean>(&points[i], eps2).into_iter().map(|nn| nn.item as u32).collect()
    };
    let mut labels: Vec<Option<u32>> = vec![None; n];
    let mut visited = vec![false; n];
    let mut next = 0u32;
    for i in 0..n {
        if visited[i] {
            continue;
        }
        visited[i] = true;
        let nb = neighbours(i);
        if nb.len() < min_points {
            continue;
        }
        labels[i] = Some(next);
        let mut stack = nb;
        while let Some(j) = stack.pop() {
            let j = j as usize;
            if labels[j].is_none() {
                labels[j] = Some(next);
            }
            if visited[j] {
                continue;
            }
            visited[j] = true;
            let nbj = neighbours(j);
            if nbj.len() >= min_points {
                stack.extend(nbj);
            }
        }
        next += 1;
    }
    labels
}

fn densify(labels: &[Option<u32>]) -> ClusterLabels {
    let mut map: HashMap<u32, u32> = HashMap::new();
    labels
        .iter()
        .map(|l| {
            l.map(|r| {
                let next = map.len() as u32;
                *map.entry(r).or_insert(next)
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn blobs(seed: u64) -> Vec<[f32; 3]> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut pts = Vec::new();
        for c in 0..6 {
            let centre = [c as f32 * 3.0, (c % 2) as f32 * 2.0, 0.0];
            for _ in 0..200 {
                pts.push([
                    centre[0] + rng.random_range(-0.6..0.6),
                    centre[1] + rng.random_range(-0.6..0.6),
                    centre[2] + rng.random_range(-0.3..0.3),
                ]);
            }
        }
        for _ in 0..50 {
            pts.push([rng.random_range(-5.0..25.0), rng.random_range(-5.0..5.0), rng.random_range(-2.0..2.0)]);
        }
        pts
    }

    /// Same partition of core points up to renaming.
    fn same_core_partition(a: &ClusterLabels, b: &ClusterLabels, core: &[bool]) -> bool {
        let mut ab: HashMap<u32, u32> = HashMap::new();
        let mut ba: HashMap<u32, u32> = HashMap::new();
        for i in (0..a.len()).filter(|&i| core[i]) {
            let (Some(x), Some(y)) = (a[i], b[i]) else {
                return false;
            };
            if *ab.entry(x).or_insert(y) != y || *ba.entry(y).or_insert(x) != x {
                return false;
            }
        }
        true
    }

    #[test]
    fn grid_agrees_with_plain_on_blobs() {
        for seed in 0..5 {
            let pts = blobs(seed);
            for (eps, min) in [(0.3, 5), (0.5, 10), (1.0, 30)] {
                let g = dbscan_grid(&pts, eps, min);
                let p = dbscan_plain(&pts, eps, min);
                let eps2 = eps * eps;
                let core: Vec<bool> =
                    (0..pts.len()).map(|i| pts.iter().filter(|q| dist2(&pts[i], q) <= eps2).count() >= min).collect();
                assert!(same_core_partition(&g, &p, &core), "seed {seed} eps {eps}");
                // Noise is noise in both.
                for i in 0..pts.len() {
                    assert_eq!(g[i].is_none(), p[i].is_none(), "point {i}");
                }
            }
        }
    }

    #[test]
    fn empty_and_degenerate_inputs() {
        assert!(dbscan_grid(&[], 1.0, 3).is_empty());
        assert_eq!(dbscan_grid(&[[0.0; 3]; 4], 0.5, 3), vec![Some(0); 4]);
        assert_eq!(dbscan_grid(&[[0.0; 3]; 2], 0.5, 3), vec![None; 2]);
    }
}
