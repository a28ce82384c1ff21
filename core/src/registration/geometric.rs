//! The learning-free matcher: same-class candidates, pruned by neighbourhood
//! signatures, joined in a pairwise-consistency graph, and the largest
//! consistent groups found by a bounded maximum-clique search (the idea of
//! TEASER++/3DMAC-style consistency graphs, on objects instead of points).

use std::borrow::Cow;

use serde::{Deserialize, Serialize};

use super::clique::{max_clique, BitGraph};
use super::gate::{range_m, FixGate};
use super::matcher::{Correspondence, Hypothesis, MatchError, Matcher, Matches};
use super::prepared::{signature_similarity_over, PreparedSet, Windows};

/// Parameters of [`GeometricMatcher`].
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GeometricParams {
    /// Pairwise distance consistency: |d_query − d_map| ≤ this + σ_a + σ_b.
    pub distance_tol_m: f64,
    /// Vertical consistency (gravity-aligned sensors): |Δz_query − Δz_map| ≤ this + σ_a + σ_b.
    /// `None` drops the check (for sensors that are not kept level).
    pub vertical_tol_m: Option<f64>,
    /// Largest tilt between the query's sensor frame and the map's frame the
    /// vertical check allows, degrees: a tilt θ moves the vertical offset of
    /// two objects h metres apart horizontally by up to h·sin θ. A keyframe
    /// was recorded where the query is, on the same slope (0); a landmark
    /// region is in the tile's level frame, and the query's sensor leans
    /// with the road (kitti00: up to 3.5° against its world frame, where a
    /// fixed 0.3 m refused the true pairs 30 m apart).
    pub max_tilt_deg: f64,
    /// Candidates kept per query object, ranked by signature similarity.
    pub candidates_per_object: usize,
    /// Cap on consistency-graph vertices (bounds memory and time).
    pub max_candidates: usize,
    /// Cap on clique-search expansions per hypothesis.
    pub max_clique_steps: usize,
    /// Pose hypotheses returned (best first, each disjoint from the earlier ones).
    pub hypotheses: usize,
    /// Signature distance tolerance, metres.
    pub signature_tol_m: f64,
}

impl GeometricParams {
    /// For a landmark region: hundreds of objects of which a query sees a
    /// part, so the right partner ranks lower by signature than against a
    /// keyframe; more candidates per object and in all keep it in the graph.
    pub fn region() -> GeometricParams {
        GeometricParams {
            candidates_per_object: 12,
            max_candidates: 384,
            // A 10 % grade is 5.7°: steep for a street.
            max_tilt_deg: 6.0,
            ..GeometricParams::default()
        }
    }
}

impl Default for GeometricParams {
    fn default() -> Self {
        GeometricParams {
            distance_tol_m: 0.3,
            vertical_tol_m: Some(0.3),
            max_tilt_deg: 0.0,
            candidates_per_object: 8,
            max_candidates: 192,
            max_clique_steps: 20_000,
            hypotheses: 3,
            signature_tol_m: 0.6,
        }
    }
}

/// Learning-free object matcher.
#[derive(Debug, Clone, Default)]
pub struct GeometricMatcher {
    /// Its parameters.
    pub params: GeometricParams,
}

impl GeometricMatcher {
    /// A matcher with `params`.
    pub fn new(params: GeometricParams) -> Self {
        GeometricMatcher { params }
    }

    /// Same-class candidates, best signature matches first per query object.
    pub fn candidates(&self, q: &PreparedSet, m: &PreparedSet) -> Vec<Correspondence> {
        self.candidates_gated(q, m, None)
    }

    /// [`GeometricMatcher::candidates`] among the pairs `gate` admits: the
    /// fix prunes before the per-object and total caps, so a large region
    /// keeps the right partners in the running.
    pub fn candidates_gated(&self, q: &PreparedSet, m: &PreparedSet, gate: Option<&FixGate>) -> Vec<Correspondence> {
        let p = &self.params;
        // Ranges and rings once per set, not once per pair (a region of
        // hundreds of landmarks meets every query object of its class).
        let rings: Vec<f64> = gate.map_or_else(Vec::new, |g| m.points.iter().map(|p| g.ring_m(p)).collect());
        let keep = p.candidates_per_object;
        let mut all = Vec::new();
        if keep == 0 {
            return all;
        }
        let mut mine: Vec<Correspondence> = Vec::with_capacity(keep + 1);
        for i in 0..q.len() {
            let range = gate.map_or(0.0, |_| range_m(&q.points[i]));
            // The `keep` best by (score desc, map index asc), kept sorted as
            // the class's objects come in index order: once `keep` are held,
            // a newcomer must beat the worst strictly (a tie loses on index),
            // so its comparison stops as soon as it cannot.
            mine.clear();
            let windows = Windows::new(&q.signatures[i], p.signature_tol_m);
            for &j in m.of_class(q.classes[i]) {
                let j = j as usize;
                if gate.is_some_and(|g| !g.admits_ranges(range, rings[j], q.sigma_m[i] + m.sigma_m[j])) {
                    continue;
                }
                let floor = (mine.len() == keep).then(|| mine[keep - 1].score as u32);
                let Some(score) = signature_similarity_over(&windows, &m.signatures[j], floor) else {
                    continue;
                };
                let score = score as f32;
                let at = mine.partition_point(|c| c.score >= score);
                mine.insert(at, Correspondence { query: i as u32, map: j as u32, score });
                mine.truncate(keep);
            }
            all.extend_from_slice(&mine);
        }
        if all.len() > p.max_candidates {
            all.sort_by(|a, b| b.score.total_cmp(&a.score).then((a.query, a.map).cmp(&(b.query, b.map))));
            all.truncate(p.max_candidates);
        }
        all
    }

    /// Whether two correspondences' vertical offsets agree (the vertical
    /// half of the consistency graph's edge rule, `hypotheses_from`): within
    /// the tolerance, the two objects' centroid noise (`slack`) and what a
    /// tilt of `lean` = sin θ adds per metre apart.
    fn vertical_consistent(
        &self,
        q: &PreparedSet,
        m: &PreparedSet,
        (ia, ib): (usize, usize),
        (ja, jb): (usize, usize),
        slack: f64,
        lean: f64,
    ) -> bool {
        match self.params.vertical_tol_m {
            Some(tol) => {
                let dz_q = q.points[ia].z - q.points[ib].z;
                let dz_m = m.points[ja].z - m.points[jb].z;
                let lean = if lean > 0.0 { (q.points[ia].xy() - q.points[ib].xy()).norm() * lean } else { 0.0 };
                (dz_q - dz_m).abs() <= tol + slack + lean
            }
            None => true,
        }
    }
}

impl Matcher for GeometricMatcher {
    fn name(&self) -> &'static str {
        "geometric"
    }

    fn match_objects(&self, query: &PreparedSet, map: &PreparedSet) -> Result<Matches, MatchError> {
        let candidates = self.candidates(query, map);
        Ok(self.hypotheses_from(query, map, &candidates))
    }

    fn match_gated(&self, query: &PreparedSet, map: &PreparedSet, gate: &FixGate) -> Result<Matches, MatchError> {
        let candidates = self.candidates_gated(query, map, Some(gate));
        Ok(self.hypotheses_from(query, map, &candidates))
    }
}

impl GeometricMatcher {
    /// Pose hypotheses from given candidate correspondences: the consistency
    /// graph and clique search of this matcher over candidates proposed by
    /// anyone (the hybrid matcher passes the learned network's best scores).
    pub fn hypotheses_from(&self, query: &PreparedSet, map: &PreparedSet, candidates: &[Correspondence]) -> Matches {
        let n = candidates.len();
        let g = self.consistency_graph(query, map, candidates);
        let mut allowed = vec![true; n];
        let mut out = Matches { truncated: n >= self.params.max_candidates, ..Matches::default() };
        for _ in 0..self.params.hypotheses {
            let search = max_clique(&g, Some(&allowed), self.params.max_clique_steps);
            out.search_steps += search.steps;
            out.truncated |= !search.exhaustive;
            if search.clique.len() < 3 {
                break;
            }
            // Retire the clique and whatever agrees with most of it, so the next
            // hypothesis stands for a different pose.
            let weighted = |v: usize| Correspondence { score: 1.0 + candidates[v].score, ..candidates[v] };
            let mut pool = Vec::new();
            for v in 0..n {
                if allowed[v]
                    && 2 * search.clique.iter().filter(|&&c| c == v || g.has_edge(v, c)).count() > search.clique.len()
                {
                    allowed[v] = false;
                    pool.push(weighted(v));
                }
            }
            out.hypotheses.push(Hypothesis { core: search.clique.iter().map(|&v| weighted(v)).collect(), pool });
        }
        out.candidates = n;
        out
    }

    /// The consistency graph over `candidates` (vertex v is candidate v):
    /// an edge where two correspondences may both hold.
    fn consistency_graph(&self, query: &PreparedSet, map: &PreparedSet, candidates: &[Correspondence]) -> BitGraph {
        let n = candidates.len();
        let mut g = BitGraph::new(n);
        // Vertical slack per metre of horizontal separation.
        let lean = self.params.max_tilt_deg.to_radians().sin();
        // The edge rule: two correspondences may both hold when they pair
        // distinct objects on both sides, their pairwise distances agree
        // within the tolerance and the two query objects' centroid noise,
        // and so do their vertical offsets. Up to 384² / 2 pairs (a sixth of
        // a keyframe query's CPU).
        let (qi, mj): (Vec<usize>, Vec<usize>) = candidates.iter().map(|c| (c.query as usize, c.map as usize)).unzip();
        // The map side's distances: its own table (a keyframe's, kept with
        // it), else a table of the map objects the candidates name, numbered
        // locally (a region of hundreds of landmarks has none of its own).
        let local_table;
        let (map_distances, ml, k): (&[f32], Cow<'_, [usize]>, usize) = match map.distance_table() {
            Some(table) => (table, Cow::Borrowed(&mj), map.len()),
            None => {
                let mut local = vec![u32::MAX; map.len()];
                let mut named: Vec<u32> = Vec::new();
                let ml = mj
                    .iter()
                    .map(|&j| {
                        if local[j] == u32::MAX {
                            local[j] = named.len() as u32;
                            named.push(j as u32);
                        }
                        local[j] as usize
                    })
                    .collect();
                local_table = map.distances_among(&named);
                (&local_table, Cow::Owned(ml), named.len())
            }
        };
        let tol = self.params.distance_tol_m;
        let (query_table, qn) = (query.distance_table(), query.len());
        // Candidates grouped by query object: a pair of groups shares one
        // query distance and one slack, so what is left per pair of
        // candidates is one map distance read and one comparison (the edge
        // set is the same whatever order the pairs are visited in: every
        // check is symmetric in its two candidates, to the bit).
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by_key(|&a| qi[a]);
        let (ord_mj, ord_ml): (Vec<usize>, Vec<usize>) = order.iter().map(|&a| (mj[a], ml[a])).unzip();
        let mut groups: Vec<(usize, usize)> = Vec::new();
        for x in 0..n {
            match groups.last_mut() {
                Some((_, end)) if qi[order[*end - 1]] == qi[order[x]] => *end += 1,
                _ => groups.push((x, x + 1)),
            }
        }
        for (g1, &(s1, e1)) in groups.iter().enumerate() {
            let ia = qi[order[s1]];
            let sa = query.sigma_m[ia];
            let query_row = query_table.map(|t| &t[ia * qn..(ia + 1) * qn]);
            for &(s2, e2) in &groups[g1 + 1..] {
                let ib = qi[order[s2]];
                let slack = sa + query.sigma_m[ib];
                let limit = tol + slack;
                let d_query = query_row.map_or_else(|| query.distance_m(ia, ib), |r| r[ib]);
                let (later_mj, later_ml) = (&ord_mj[s2..e2], &ord_ml[s2..e2]);
                for x in s1..e1 {
                    let ja = ord_mj[x];
                    let row = &map_distances[ord_ml[x] * k..(ord_ml[x] + 1) * k];
                    for (y, (&jb, &lb)) in (s2..).zip(later_mj.iter().zip(later_ml)) {
                        if ja == jb || f64::from((d_query - row[lb]).abs()) > limit {
                            continue;
                        }
                        if self.vertical_consistent(query, map, (ia, ib), (ja, jb), slack, lean) {
                            g.add_edge(order[x], order[y]);
                        }
                    }
                }
            }
        }
        g
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::*;
    use crate::class::Class;
    use crate::object::{Object, ObjectSet, Pose};

    /// Poles along a 60 m street, level in the map frame; the query sees
    /// them from a sensor pitched 3.5° on a slope (the map frame stays level).
    fn street() -> (ObjectSet, ObjectSet) {
        let pole = Class::from_name("pole").unwrap();
        let map: Vec<Object> = (0..10)
            .map(|i| {
                let x = -30.0 + 6.5 * i as f32;
                let y = if i % 2 == 0 { 5.0 + 0.3 * i as f32 } else { -6.0 - 0.2 * i as f32 };
                Object { position_m: [x, y, 1.0 + 0.15 * (i % 3) as f32], class: pole }
            })
            .collect();
        let t_map_from_query = Pose::new(Vector3::new(1.0, -2.0, 0.0), Vector3::new(0.0, 3.5f64.to_radians(), 0.4));
        let map = ObjectSet::new(map);
        let query = map.transformed(&t_map_from_query.inverse());
        (map, query)
    }

    #[test]
    fn the_graph_holds_exactly_the_pairs_the_edge_rule_admits_in_any_candidate_order() {
        let (map, query) = street();
        // Some query objects moved off their truth, so the rule refuses some pairs.
        let mut moved = query.clone();
        for (i, o) in moved.objects.iter_mut().enumerate() {
            o.position_m[0] += [0.0, 0.45, -0.2, 0.0, 1.1][i % 5];
            o.position_m[2] += [0.0, 0.0, 0.5, -0.25, 0.0][i % 5];
        }
        let (m, q) = (PreparedSet::new(&map), PreparedSet::new(&moved));
        let matcher = GeometricMatcher::new(GeometricParams { max_tilt_deg: 3.0, ..GeometricParams::region() });
        let mut candidates = matcher.candidates(&q, &m);
        // Not grouped by query object, as a total cap's sort by score leaves them.
        candidates.reverse();
        candidates.rotate_left(7);
        let g = matcher.consistency_graph(&q, &m, &candidates);
        let lean = 3f64.to_radians().sin();
        let (mut edges, mut refused) = (0, 0);
        for (a, ca) in candidates.iter().enumerate() {
            for (b, cb) in candidates.iter().enumerate().filter(|(b, _)| *b != a) {
                let (ia, ib, ja, jb) = (ca.query as usize, cb.query as usize, ca.map as usize, cb.map as usize);
                let slack = q.sigma_m[ia] + q.sigma_m[ib];
                let rule = ia != ib
                    && ja != jb
                    && f64::from((q.distance_m(ia, ib) - m.distance_m(ja, jb)).abs()) <= 0.3 + slack
                    && matcher.vertical_consistent(&q, &m, (ia, ib), (ja, jb), slack, lean);
                assert_eq!(g.has_edge(a, b), rule, "candidates {a} and {b}");
                if rule {
                    edges += 1;
                } else if ia != ib && ja != jb {
                    refused += 1;
                }
            }
        }
        assert!(edges > 0 && refused > 0, "{edges} edges, {refused} refused");
    }

    #[test]
    fn a_tilted_sensor_keeps_its_far_pairs_when_the_tilt_is_allowed() {
        let (map, query) = street();
        let (m, q) = (PreparedSet::new(&map), PreparedSet::new(&query));
        let best = |max_tilt_deg: f64| {
            let matcher = GeometricMatcher::new(GeometricParams { max_tilt_deg, ..GeometricParams::region() });
            let found = matcher.match_objects(&q, &m).unwrap();
            found.hypotheses.first().map_or(0, |h| h.core.len())
        };
        // Level check: pairs tens of metres apart differ by metres in Δz.
        assert!(best(0.0) < 6, "{}", best(0.0));
        assert_eq!(best(6.0), 10);
    }
}
