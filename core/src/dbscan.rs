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
                let gap: i32 = [dx, dy, dz]
                    .iter()
                    .map(|d| (d.abs() - 1).max(0).pow(2))
                    .sum();
                if gap < 3 {
                    out.push((dx, dy, dz));
                }
            }
        }
    }
    out
}

struct Grid {
    /// Point indices sorted by cell.
    order: Vec<u32>,
    /// Per cell: range in `order`.
    cells: Vec<(u32, u32)>,
    index: HashMap<CellKey, u32>,
    keys: Vec<CellKey>,
}

impl Grid {
    fn new(points: &[[f32; 3]], side: f32) -> Grid {
        let key = |p: &[f32; 3]| {
            (
                (p[0] / side).floor() as i32,
                (p[1] / side).floor() as i32,
                (p[2] / side).floor() as i32,
            )
        };
        let mut keyed: Vec<(CellKey, u32)> = points
            .iter()
            .enumerate()
            .map(|(i, p)| (key(p), i as u32))
            .collect();
        keyed.sort_unstable();
        let mut grid = Grid {
            order: Vec::with_capacity(points.len()),
            cells: Vec::new(),
            index: HashMap::new(),
            keys: Vec::new(),
        };
        for (i, (k, p)) in keyed.iter().enumerate() {
            if grid.keys.last() != Some(k) {
                grid.index.insert(*k, grid.cells.len() as u32);
                grid.keys.push(*k);
                grid.cells.push((i as u32, i as u32));
            }
            grid.cells.last_mut().expect("pushed above").1 = i as u32 + 1;
            grid.order.push(*p);
        }
        grid
    }

    fn members(&self, cell: u32) -> &[u32] {
        let (a, b) = self.cells[cell as usize];
        &self.order[a as usize..b as usize]
    }
}

fn find(parent: &mut [u32], mut x: u32) -> u32 {
    while parent[x as usize] != x {
        parent[x as usize] = parent[parent[x as usize] as usize];
        x = parent[x as usize];
    }
    x
}

/// Exact grid DBSCAN; cluster ids are dense from 0 in order of first point.
pub fn dbscan_grid(points: &[[f32; 3]], eps_m: f32, min_points: usize) -> ClusterLabels {
    let n = points.len();
    if n == 0 || min_points == 0 || eps_m <= 0.0 {
        return vec![None; n];
    }
    let eps2 = eps_m * eps_m;
    let grid = Grid::new(points, eps_m / 3f32.sqrt());
    let offsets = neighbour_offsets();
    let (grid_ref, offsets_ref) = (&grid, &offsets);
    let neighbours_of = move |cell: u32| {
        let (x, y, z) = grid_ref.keys[cell as usize];
        offsets_ref
            .iter()
            .filter_map(move |(dx, dy, dz)| grid_ref.index.get(&(x + dx, y + dy, z + dz)).copied())
    };

    // 1. Core points.
    let mut core = vec![false; n];
    for cell in 0..grid.cells.len() as u32 {
        let members = grid.members(cell);
        if members.len() >= min_points {
            members.iter().for_each(|&p| core[p as usize] = true);
            continue;
        }
        for &p in members {
            let mut count = 0usize;
            'count: for nc in neighbours_of(cell) {
                for &q in grid.members(nc) {
                    if dist2(&points[p as usize], &points[q as usize]) <= eps2 {
                        count += 1;
                        if count >= min_points {
                            break 'count;
                        }
                    }
                }
            }
            core[p as usize] = count >= min_points;
        }
    }

    // 2. Join neighbouring cells whose core points touch.
    let ncells = grid.cells.len();
    let mut parent: Vec<u32> = (0..ncells as u32).collect();
    let core_members: Vec<Vec<u32>> = (0..ncells as u32)
        .map(|c| {
            grid.members(c)
                .iter()
                .copied()
                .filter(|&p| core[p as usize])
                .collect()
        })
        .collect();
    for cell in 0..ncells as u32 {
        if core_members[cell as usize].is_empty() {
            continue;
        }
        for nc in neighbours_of(cell) {
            if nc <= cell
                || core_members[nc as usize].is_empty()
                || find(&mut parent, cell) == find(&mut parent, nc)
            {
                continue;
            }
            let touch = core_members[cell as usize].iter().any(|&a| {
                core_members[nc as usize]
                    .iter()
                    .any(|&b| dist2(&points[a as usize], &points[b as usize]) <= eps2)
            });
            if touch {
                let (ra, rb) = (find(&mut parent, cell), find(&mut parent, nc));
                parent[ra.max(rb) as usize] = ra.min(rb);
            }
        }
    }

    // 3. Labels: core points by their cell's component, border points by the
    //    nearest core point within ε.
    let mut root_of_point: Vec<Option<u32>> = vec![None; n];
    for cell in 0..ncells as u32 {
        let members = grid.members(cell);
        let root = find(&mut parent, cell);
        for &p in &core_members[cell as usize] {
            root_of_point[p as usize] = Some(root);
        }
        for &p in members.iter().filter(|&&p| !core[p as usize]) {
            let mut best: Option<(f32, u32)> = None;
            for nc in neighbours_of(cell) {
                for &q in &core_members[nc as usize] {
                    let d = dist2(&points[p as usize], &points[q as usize]);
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
        tree.within_unsorted::<SquaredEuclidean>(&points[i], eps2)
            .into_iter()
            .map(|nn| nn.item as u32)
            .collect()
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
            pts.push([
                rng.random_range(-5.0..25.0),
                rng.random_range(-5.0..5.0),
                rng.random_range(-2.0..2.0),
            ]);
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
                let core: Vec<bool> = (0..pts.len())
                    .map(|i| pts.iter().filter(|q| dist2(&pts[i], q) <= eps2).count() >= min)
                    .collect();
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
