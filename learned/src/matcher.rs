//! [`LearnedMatcher`]: the network's scores → semantic mask → top-k
//! correspondences (the paper's section III-C), optionally verified by the
//! geometric matcher's consistency graph (`hybrid`).

use std::sync::Arc;

use objloc_core::registration::{
    Correspondence, GeometricMatcher, Hypothesis, MatchError, Matcher, Matches, PreparedSet,
};
use serde::{Deserialize, Serialize};

use crate::model::{LearnedModel, NetInput, Scores};

/// Parameters of [`LearnedMatcher`].
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnedParams {
    /// Correspondences weighted SVD fits (the paper: 15).
    pub top_k_svd: usize,
    /// Correspondences RANSAC samples from (the paper: 60).
    pub top_k_ransac: usize,
    /// Best-scored correspondences the hybrid passes to the consistency graph.
    pub hybrid_candidates: usize,
    /// Rank mutual best matches (each the other's highest same-class score)
    /// before the rest, instead of by score alone. On by default: chosen on
    /// the validation pairs (training side), +3 points at 0.5 m/5° on the
    /// 2–10 m and 10–20 m ones with RANSAC, never worse.
    pub mutual_first: bool,
}

impl Default for LearnedParams {
    fn default() -> Self {
        LearnedParams { top_k_svd: 15, top_k_ransac: 60, hybrid_candidates: 48, mutual_first: true }
    }
}

/// How correspondences become hypotheses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// The paper: one hypothesis, the top-k scores.
    Learned,
    /// Top scores checked by pairwise consistency, cliques as hypotheses.
    Hybrid,
}

/// The learned matcher.
pub struct LearnedMatcher {
    model: Arc<LearnedModel>,
    mode: Mode,
    /// Its parameters.
    pub params: LearnedParams,
    geometric: GeometricMatcher,
}

impl LearnedMatcher {
    /// A matcher over `model`; `geometric` is used by [`Mode::Hybrid`] only.
    pub fn new(model: Arc<LearnedModel>, mode: Mode, params: LearnedParams, geometric: GeometricMatcher) -> Self {
        LearnedMatcher { model, mode, params, geometric }
    }

    /// Same-class correspondences, best score first (ties by index).
    pub fn ranked(&self, query: &PreparedSet, map: &PreparedSet, scores: &Scores) -> Vec<Correspondence> {
        let all: Vec<Correspondence> = (0..query.len())
            .flat_map(|i| (0..map.len()).map(move |j| (i, j)))
            .filter(|&(i, j)| query.classes[i] == map.classes[j])
            .map(|(i, j)| Correspondence { query: i as u32, map: j as u32, score: scores.get(i, j) })
            .collect();
        // Each query object's and each map object's best same-class score.
        let (mut row_best, mut col_best) = (vec![f32::MIN; query.len()], vec![f32::MIN; map.len()]);
        for c in &all {
            row_best[c.query as usize] = row_best[c.query as usize].max(c.score);
            col_best[c.map as usize] = col_best[c.map as usize].max(c.score);
        }
        let flags: Vec<bool> = all
            .iter()
            .map(|c| {
                self.params.mutual_first && c.score >= row_best[c.query as usize] && c.score >= col_best[c.map as usize]
            })
            .collect();
        let mut order: Vec<usize> = (0..all.len()).collect();
        order.sort_by(|&a, &b| {
            let (x, y) = (&all[a], &all[b]);
            flags[b].cmp(&flags[a]).then(y.score.total_cmp(&x.score)).then((x.query, x.map).cmp(&(y.query, y.map)))
        });
        order.into_iter().map(|i| all[i]).collect()
    }
}

/// A prepared set as the network reads it.
pub fn net_input(set: &PreparedSet) -> NetInput {
    NetInput {
        xyz: set.points.iter().flat_map(|p| [p.x as f32, p.y as f32, p.z as f32]).collect(),
        classes: set.classes.iter().map(|c| i64::from(c.info().train_id)).collect(),
    }
}

impl Matcher for LearnedMatcher {
    fn name(&self) -> &'static str {
        match self.mode {
            Mode::Learned => "learned",
            Mode::Hybrid => "hybrid",
        }
    }

    fn match_objects(&self, query: &PreparedSet, map: &PreparedSet) -> Result<Matches, MatchError> {
        if query.len() < 3 || map.len() < 3 {
            return Ok(Matches::default());
        }
        // A failed inference is the caller's error, never "no matches".
        let scores = self
            .model
            .scores(&net_input(query), &net_input(map))
            .map_err(|e| MatchError { matcher: self.name(), detail: e.to_string() })?;
        let mut ranked = self.ranked(query, map, &scores);
        match self.mode {
            Mode::Learned => {
                let candidates = ranked.len();
                ranked.truncate(self.params.top_k_svd.max(self.params.top_k_ransac));
                let core = ranked.iter().take(self.params.top_k_svd).copied().collect();
                let pool = ranked.into_iter().take(self.params.top_k_ransac).collect();
                Ok(Matches { hypotheses: vec![Hypothesis { core, pool }], candidates, ..Matches::default() })
            }
            Mode::Hybrid => {
                // The geometric matcher's own candidates plus the network's
                // best scores: the union, so the hybrid never sees less than
                // the geometric matcher alone.
                let mut candidates = self.geometric.candidates(query, map);
                let extra: Vec<Correspondence> = ranked
                    .into_iter()
                    .filter(|c| !candidates.iter().any(|g| g.query == c.query && g.map == c.map))
                    .take(self.params.hybrid_candidates)
                    .collect();
                candidates.extend(extra);
                Ok(self.geometric.hypotheses_from(query, map, &candidates))
            }
        }
    }
}
