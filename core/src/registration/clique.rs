//! Maximum clique on a small dense graph (bitsets), bounded: branch and bound
//! with greedy-colouring bounds (Tomita & Seki's MCQ, 2003). The search stops
//! after `max_steps` expansions and returns the best clique found so far, so
//! its worst case is a fixed cost, never an explosion.

/// An undirected graph as adjacency bitsets.
pub struct BitGraph {
    n: usize,
    words: usize,
    adj: Vec<u64>,
}

impl BitGraph {
    /// A graph of `n` vertices and no edges.
    pub fn new(n: usize) -> BitGraph {
        let words = n.div_ceil(64).max(1);
        BitGraph { n, words, adj: vec![0; n * words] }
    }

    /// Number of vertices.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether there are no vertices.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Adds the edge a–b.
    pub fn add_edge(&mut self, a: usize, b: usize) {
        self.adj[a * self.words + b / 64] |= 1 << (b % 64);
        self.adj[b * self.words + a / 64] |= 1 << (a % 64);
    }

    /// Whether a–b is an edge.
    pub fn has_edge(&self, a: usize, b: usize) -> bool {
        self.adj[a * self.words + b / 64] >> (b % 64) & 1 == 1
    }

    fn row(&self, v: usize) -> &[u64] {
        &self.adj[v * self.words..(v + 1) * self.words]
    }

    /// Degree of `v`.
    pub fn degree(&self, v: usize) -> usize {
        self.row(v).iter().map(|w| w.count_ones() as usize).sum()
    }
}

/// The outcome of a bounded search.
#[derive(Debug, Clone)]
pub struct CliqueSearch {
    /// The largest clique found (vertex ids, ascending).
    pub clique: Vec<usize>,
    /// Expansions used.
    pub steps: usize,
    /// Whether the search finished (the clique is then maximum).
    pub exhaustive: bool,
}

fn ones(set: &[u64]) -> impl Iterator<Item = usize> + '_ {
    set.iter().enumerate().flat_map(|(w, &bits)| {
        let mut b = bits;
        std::iter::from_fn(move || {
            (b != 0).then(|| {
                let i = b.trailing_zeros() as usize;
                b &= b - 1;
                w * 64 + i
            })
        })
    })
}

fn first_one(set: &[u64]) -> Option<usize> {
    set.iter().enumerate().find(|(_, &w)| w != 0).map(|(i, w)| i * 64 + w.trailing_zeros() as usize)
}

struct Search<'g> {
    g: &'g BitGraph,
    best: Vec<usize>,
    current: Vec<usize>,
    steps: usize,
    max_steps: usize,
}

impl Search<'_> {
    /// Greedy colouring of `cand`: vertices in order with their colour number;
    /// a clique within `cand` has at most as many vertices as colours.
    fn colour(&self, cand: &[u64]) -> Vec<(usize, usize)> {
        let mut uncoloured = cand.to_vec();
        let mut out = Vec::new();
        let mut colour = 0;
        while uncoloured.iter().any(|&w| w != 0) {
            colour += 1;
            let mut q = uncoloured.clone();
            while let Some(v) = first_one(&q) {
                q[v / 64] &= !(1 << (v % 64));
                uncoloured[v / 64] &= !(1 << (v % 64));
                for (qw, aw) in q.iter_mut().zip(self.g.row(v)) {
                    *qw &= !aw;
                }
                out.push((v, colour));
            }
        }
        out
    }

    fn expand(&mut self, mut cand: Vec<u64>) {
        let order = self.colour(&cand);
        for &(v, colour) in order.iter().rev() {
            if self.steps >= self.max_steps || self.current.len() + colour <= self.best.len() {
                return;
            }
            self.steps += 1;
            self.current.push(v);
            let next: Vec<u64> = cand.iter().zip(self.g.row(v)).map(|(c, a)| c & a).collect();
            if next.iter().all(|&w| w == 0) {
                if self.current.len() > self.best.len() {
                    self.best = self.current.clone();
                }
            } else {
                self.expand(next);
            }
            self.current.pop();
            cand[v / 64] &= !(1 << (v % 64));
        }
    }
}

/// The largest clique among the vertices of `allowed` (all when `None`),
/// within `max_steps` expansions.
pub fn max_clique(g: &BitGraph, allowed: Option<&[bool]>, max_steps: usize) -> CliqueSearch {
    let mut cand = vec![0u64; g.words];
    for v in 0..g.n {
        if allowed.is_none_or(|a| a[v]) {
            cand[v / 64] |= 1 << (v % 64);
        }
    }
    // A greedy clique from the highest-degree vertex is a good first bound.
    let mut greedy: Vec<usize> = Vec::new();
    let mut pool = cand.clone();
    while let Some(v) =
        ones(&pool).max_by_key(|&v| g.row(v).iter().zip(&pool).map(|(a, p)| (a & p).count_ones()).sum::<u32>())
    {
        greedy.push(v);
        for (p, a) in pool.iter_mut().zip(g.row(v)) {
            *p &= a;
        }
    }
    let mut s = Search { g, best: greedy, current: Vec::new(), steps: 0, max_steps };
    s.expand(cand);
    let exhaustive = s.steps < max_steps;
    let mut clique = s.best;
    clique.sort_unstable();
    CliqueSearch { clique, steps: s.steps, exhaustive }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn is_clique(g: &BitGraph, c: &[usize]) -> bool {
        c.iter().enumerate().all(|(i, &a)| c[i + 1..].iter().all(|&b| g.has_edge(a, b)))
    }

    #[test]
    fn finds_a_planted_clique_in_noise() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let n = 200;
        let mut g = BitGraph::new(n);
        for a in 0..n {
            for b in a + 1..n {
                if rng.random_bool(0.1) {
                    g.add_edge(a, b);
                }
            }
        }
        let planted: Vec<usize> = (0..n).step_by(17).collect();
        for (i, &a) in planted.iter().enumerate() {
            for &b in &planted[i + 1..] {
                g.add_edge(a, b);
            }
        }
        let r = max_clique(&g, None, 100_000);
        assert!(r.exhaustive);
        assert_eq!(r.clique, planted);
    }

    #[test]
    fn budget_bounds_a_dense_graph() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let n = 300;
        let mut g = BitGraph::new(n);
        for a in 0..n {
            for b in a + 1..n {
                if rng.random_bool(0.9) {
                    g.add_edge(a, b);
                }
            }
        }
        let r = max_clique(&g, None, 500);
        assert!(!r.exhaustive);
        assert!(r.steps <= 500);
        assert!(is_clique(&g, &r.clique) && r.clique.len() > 10);
    }

    #[test]
    fn respects_allowed_and_empty() {
        let mut g = BitGraph::new(4);
        g.add_edge(0, 1);
        g.add_edge(2, 3);
        g.add_edge(1, 2);
        let r = max_clique(&g, Some(&[false, true, true, true]), 100);
        assert_eq!(r.clique.len(), 2);
        assert!(r.clique.iter().all(|&v| v != 0));
        assert!(max_clique(&BitGraph::new(0), None, 10).clique.is_empty());
    }
}
