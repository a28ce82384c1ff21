//! An object set prepared for registration: f64 points, per-class index
//! lists for ICP's nearest-neighbour queries, pairwise distances, and a rotation-invariant
//! neighbourhood signature per object for candidate pruning. A map keyframe is
//! prepared once and reused by every query against it.

use nalgebra::Point3;

use std::time::Instant;

use super::noise::CentroidNoise;
use crate::class::Class;
use crate::object::ObjectSet;

/// Neighbours kept in an object's signature.
pub const SIGNATURE_NEIGHBOURS: usize = 12;
/// Radius of an object's signature neighbourhood, metres.
pub const SIGNATURE_RADIUS_M: f64 = 25.0;

/// One object's signature: its nearest neighbours as (distance m, class),
/// sorted by distance — unchanged by any rotation or translation.
pub type Signature = Vec<(f64, Class)>;

/// An object set ready to be matched.
pub struct PreparedSet {
    /// Object centroids.
    pub points: Vec<Point3<f64>>,
    /// Object classes.
    pub classes: Vec<Class>,
    /// Per-object neighbourhood signature.
    pub signatures: Vec<Signature>,
    /// Per-object centroid uncertainty, metres (its class's σ in [`CentroidNoise`]).
    pub sigma_m: Vec<f64>,
    /// Row-major n×n matrix of pairwise distances, metres.
    pub distances_m: Vec<f32>,
    /// Object indices per class. Sets are small (≤ a few thousand, a few
    /// dozen per class), so a scan of the class beats a tree — and kiddo's
    /// tree panics on construction when more than a bucket of objects share
    /// one coordinate value, which hostile or quantised input can do.
    by_class: Vec<(Class, Vec<u32>)>,
    /// Time preparing took, milliseconds (reported as `prepare_ms`).
    pub prepare_ms: f64,
}

impl PreparedSet {
    /// Prepares `set` with the standard centroid noise table.
    pub fn new(set: &ObjectSet) -> PreparedSet {
        PreparedSet::with_noise(set, CentroidNoise::standard())
    }

    /// Prepares `set`, each object's σ from `noise`.
    pub fn with_noise(set: &ObjectSet, noise: &CentroidNoise) -> PreparedSet {
        let start = Instant::now();
        let points: Vec<Point3<f64>> = set.objects.iter().map(|o| o.point()).collect();
        let classes: Vec<Class> = set.objects.iter().map(|o| o.class).collect();
        let mut by_class: Vec<(Class, Vec<u32>)> = Vec::new();
        for (i, c) in classes.iter().enumerate() {
            match by_class.iter_mut().find(|(k, _)| k == c) {
                Some((_, v)) => v.push(i as u32),
                None => by_class.push((*c, vec![i as u32])),
            }
        }
        let n = points.len();
        let mut distances_m = vec![0f32; n * n];
        for i in 0..n {
            for j in i + 1..n {
                let d = (points[i] - points[j]).norm() as f32;
                distances_m[i * n + j] = d;
                distances_m[j * n + i] = d;
            }
        }
        let signatures = (0..n)
            .map(|i| {
                let mut s: Signature = (0..n)
                    .filter(|&j| j != i)
                    .map(|j| (f64::from(distances_m[i * n + j]), classes[j]))
                    .filter(|(d, _)| *d <= SIGNATURE_RADIUS_M)
                    .collect();
                s.sort_by(|a, b| a.0.total_cmp(&b.0));
                s.truncate(SIGNATURE_NEIGHBOURS);
                s
            })
            .collect();
        let sigma_m = classes.iter().map(|c| noise.sigma_m(*c)).collect();
        let prepare_ms = start.elapsed().as_secs_f64() * 1e3;
        PreparedSet { points, classes, signatures, sigma_m, distances_m, by_class, prepare_ms }
    }

    /// Bytes it holds on the heap (what a cache of prepared sets is bounded
    /// by: the pairwise table makes it grow with the square of its size).
    pub fn heap_bytes(&self) -> usize {
        use std::mem::size_of;
        let signatures: usize =
            self.signatures.iter().map(|s| size_of::<Signature>() + s.capacity() * size_of::<(f64, Class)>()).sum();
        let by_class: usize =
            self.by_class.iter().map(|(_, v)| size_of::<(Class, Vec<u32>)>() + v.capacity() * size_of::<u32>()).sum();
        self.points.capacity() * size_of::<Point3<f64>>()
            + self.classes.capacity() * size_of::<Class>()
            + self.sigma_m.capacity() * size_of::<f64>()
            + self.distances_m.capacity() * size_of::<f32>()
            + signatures
            + by_class
    }

    /// Number of objects.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether there are no objects.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Distance between objects `i` and `j`, metres.
    pub fn distance_m(&self, i: usize, j: usize) -> f32 {
        self.distances_m[i * self.points.len() + j]
    }

    /// The nearest object of `class` to `p`: (index, distance m).
    pub fn nearest_of_class(&self, class: Class, p: &Point3<f64>) -> Option<(usize, f64)> {
        let (_, members) = self.by_class.iter().find(|(c, _)| *c == class)?;
        members
            .iter()
            .map(|&j| (j as usize, (self.points[j as usize] - p).norm_squared()))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(j, d2)| (j, d2.sqrt()))
    }

    /// Each class present, with the indices of its objects.
    pub fn classes_with_members(&self) -> impl Iterator<Item = (Class, &[u32])> {
        self.by_class.iter().map(|(c, v)| (*c, v.as_slice()))
    }

    /// Indices of the objects of `class`.
    pub fn of_class(&self, class: Class) -> &[u32] {
        self.by_class.iter().find(|(c, _)| *c == class).map_or(&[], |(_, v)| v)
    }
}

/// How many of `a`'s signature neighbours find a same-class neighbour in `b`
/// at a distance within `tol_m`: a rotation-invariant similarity of two objects'
/// surroundings.
pub fn signature_similarity(a: &Signature, b: &Signature, tol_m: f64) -> u32 {
    // Both are sorted by distance: only a window of `b` can match each entry
    // of `a`, and the window only moves forward.
    let mut used = [false; SIGNATURE_NEIGHBOURS];
    let mut start = 0;
    let mut score = 0;
    for (da, ca) in a {
        while start < b.len() && b[start].0 < da - tol_m {
            start += 1;
        }
        let mut k = start;
        while k < b.len() && b[k].0 <= da + tol_m {
            if !used[k] && b[k].1 == *ca {
                used[k] = true;
                score += 1;
                break;
            }
            k += 1;
        }
    }
    score
}
