//! The `Matcher` trait: correspondences between a query and a map object set.
//! The learning-free [`super::GeometricMatcher`] implements it here; the
//! ONNX-backed learned matcher implements it in its own crate.

use super::gate::FixGate;
use super::prepared::PreparedSet;

/// One putative correspondence: query object `query` is map object `map`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correspondence {
    /// Index into the query set.
    pub query: u32,
    /// Index into the map set.
    pub map: u32,
    /// Match score, higher is better (a weight for weighted SVD).
    pub score: f32,
}

/// One pose hypothesis: a core of mutually consistent correspondences that
/// weighted SVD fits, and a wider pool (the core and what agrees with most of
/// it) that RANSAC samples from.
#[derive(Debug, Clone, Default)]
pub struct Hypothesis {
    /// Mutually consistent correspondences.
    pub core: Vec<Correspondence>,
    /// The core plus correspondences that mostly agree with it.
    pub pool: Vec<Correspondence>,
}

/// What a matcher found.
#[derive(Debug, Clone, Default)]
pub struct Matches {
    /// Pose hypotheses, best first, each standing for a different pose.
    pub hypotheses: Vec<Hypothesis>,
    /// Candidate correspondences considered.
    pub candidates: usize,
    /// Work done, for diagnostics (e.g. clique search steps).
    pub search_steps: usize,
    /// Whether the search hit a bound (graph or step cap) before finishing.
    pub truncated: bool,
}

/// Finds correspondences between a query and a map object set.
pub trait Matcher: Send + Sync {
    /// Short name, as on the command line.
    fn name(&self) -> &'static str;

    /// Correspondences of `query` objects to `map` objects. Finding none is
    /// an empty [`Matches`], not an error.
    ///
    /// # Errors
    /// The matcher itself failed (e.g. a network's inference): the caller
    /// must see that as a failure, never as "no consistent matches".
    fn match_objects(&self, query: &PreparedSet, map: &PreparedSet) -> Result<Matches, MatchError>;

    /// [`Matcher::match_objects`] restricted to correspondences `gate`
    /// admits. This default filters the unrestricted answer (right, but it
    /// does the full work); a matcher that can prune its candidates first
    /// should.
    ///
    /// # Errors
    /// As [`Matcher::match_objects`].
    fn match_gated(&self, query: &PreparedSet, map: &PreparedSet, gate: &FixGate) -> Result<Matches, MatchError> {
        let mut m = self.match_objects(query, map)?;
        let admitted = |c: &Correspondence| gate_admits(gate, query, map, c);
        for h in &mut m.hypotheses {
            h.core.retain(admitted);
            h.pool.retain(admitted);
        }
        m.hypotheses.retain(|h| h.core.len() >= 3);
        Ok(m)
    }
}

/// Whether `gate` admits correspondence `c` (its objects' σ as slack).
pub fn gate_admits(gate: &FixGate, query: &PreparedSet, map: &PreparedSet, c: &Correspondence) -> bool {
    let (q, m) = (c.query as usize, c.map as usize);
    gate.admits(&query.points[q], &map.points[m], query.sigma_m[q] + map.sigma_m[m])
}

/// A matcher that failed to run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("matcher {matcher} failed: {detail}")]
pub struct MatchError {
    /// [`Matcher::name`] of the one that failed.
    pub matcher: &'static str,
    /// What went wrong.
    pub detail: String,
}
