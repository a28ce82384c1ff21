//! An object set prepared for registration: f64 points, per-class kd-trees
//! (kiddo) for ICP's nearest-neighbour queries, and a rotation-invariant
//! neighbourhood signature per object for candidate pruning. A map keyframe is
//! prepared once and reused by every query against it.

use kiddo::{KdTree, SquaredEuclidean};
use nalgebra::Point3;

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
    trees: Vec<(Class, KdTree<f64, 3>)>,
}

impl PreparedSet {
    /// Prepares `set`.
    pub fn new(set: &ObjectSet) -> PreparedSet {
        let points: Vec<Point3<f64>> = set.objects.iter().map(|o| o.point()).collect();
        let classes: Vec<Class> = set.objects.iter().map(|o| o.class).collect();
        let mut trees: Vec<(Class, KdTree<f64, 3>)> = Vec::new();
        for (i, (p, c)) in points.iter().zip(&classes).enumerate() {
            let slot = match trees.iter().position(|(tc, _)| tc == c) {
                Some(s) => s,
                None => {
                    trees.push((*c, KdTree::new()));
                    trees.len() - 1
                }
            };
            trees[slot].1.add(&[p.x, p.y, p.z], i as u64);
        }
        let signatures = points
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let mut s: Signature = points
                    .iter()
                    .enumerate()
                    .filter(|(j, _)| *j != i)
                    .map(|(j, q)| ((p - q).norm(), classes[j]))
                    .filter(|(d, _)| *d <= SIGNATURE_RADIUS_M)
                    .collect();
                s.sort_by(|a, b| a.0.total_cmp(&b.0));
                s.truncate(SIGNATURE_NEIGHBOURS);
                s
            })
            .collect();
        PreparedSet {
            points,
            classes,
            signatures,
            trees,
        }
    }

    /// Number of objects.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether there are no objects.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The nearest object of `class` to `p`: (index, distance m).
    pub fn nearest_of_class(&self, class: Class, p: &Point3<f64>) -> Option<(usize, f64)> {
        let (_, tree) = self.trees.iter().find(|(c, _)| *c == class)?;
        let nn = tree.nearest_one::<SquaredEuclidean>(&[p.x, p.y, p.z]);
        Some((nn.item as usize, nn.distance.sqrt()))
    }
}

/// How many of `a`'s signature neighbours find a same-class neighbour in `b`
/// at a distance within `tol_m`: a rotation-invariant similarity of two objects'
/// surroundings.
pub fn signature_similarity(a: &Signature, b: &Signature, tol_m: f64) -> u32 {
    let mut used = [false; SIGNATURE_NEIGHBOURS];
    let mut score = 0;
    for (da, ca) in a {
        if let Some(k) = b
            .iter()
            .enumerate()
            .position(|(k, (db, cb))| !used[k] && cb == ca && (da - db).abs() <= tol_m)
        {
            used[k] = true;
            score += 1;
        }
    }
    score
}
