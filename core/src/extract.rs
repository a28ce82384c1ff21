//! Object extraction: per-class DBSCAN on a labelled scan, one centroid per
//! cluster (the paper, section III-A; SGPR's per-class parameters as the
//! starting point).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::class::{Class, ClassFilter};
use crate::dbscan::dbscan_voxel;
use crate::io::{Labels, Scan};
use crate::object::{Object, ObjectSet};

/// DBSCAN parameters of one class.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClassClustering {
    /// Neighbourhood radius ε, metres.
    pub eps_m: f32,
    /// Minimum neighbourhood size (the point included) of a core point; also
    /// the smallest cluster kept.
    pub min_points: usize,
    /// Voxel size of the downsampling before DBSCAN, metres (0: exact DBSCAN
    /// on every point). See [`crate::dbscan::dbscan_voxel`].
    #[serde(default)]
    pub voxel_m: f32,
    /// Clusters longer than this in the ground plane (along their principal
    /// axis) are cut into equal segments no longer than it; `None` keeps them whole.
    pub max_extent_m: Option<f32>,
}

/// Everything that decides which objects a scan yields. Maps record a
/// fingerprint of it so queries and maps agree on what an object is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExtractParams {
    /// Which classes become objects.
    pub classes: ClassFilter,
    /// Per class (by SemanticKITTI name) DBSCAN settings; classes absent here
    /// are not extracted.
    pub clustering: BTreeMap<String, ClassClustering>,
}

/// The text form of an extraction fingerprint, as a regular expression.
pub const FINGERPRINT_PATTERN: &str = "^[0-9a-f]{16}$";

impl Default for ExtractParams {
    /// SGPR's radii and sizes (trunk/pole/sign 0.2 m, fence and vehicles 0.5 m,
    /// ground classes, building and vegetation 2 m), with the minimum sizes of
    /// the issue; see `docs/extraction.md` for what was measured.
    fn default() -> Self {
        let c = |eps_m, min_points| ClassClustering { eps_m, min_points, voxel_m: eps_m / 3.0, max_extent_m: None };
        let mut clustering = BTreeMap::new();
        for (name, cfg) in [
            ("trunk", c(0.2, 50)),
            ("pole", c(0.2, 50)),
            ("traffic-sign", c(0.2, 50)),
            ("fence", c(0.5, 100)),
            ("car", c(0.5, 100)),
            ("truck", c(0.5, 100)),
            ("other-vehicle", c(0.5, 100)),
            ("vegetation", c(2.0, 200)),
            ("sidewalk", c(2.0, 300)),
            ("building", c(2.0, 300)),
            ("terrain", c(2.0, 300)),
        ] {
            clustering.insert(name.to_string(), cfg);
        }
        ExtractParams { classes: ClassFilter::Static, clustering }
    }
}

impl ExtractParams {
    /// Checks that every named class exists and every radius is positive.
    ///
    /// # Errors
    /// A message naming the offending class.
    pub fn validate(&self) -> Result<(), String> {
        for (name, cfg) in &self.clustering {
            if Class::from_name(name).is_none() {
                return Err(format!("extraction parameters name an unknown class '{name}'"));
            }
            if !(cfg.eps_m > 0.0 && cfg.eps_m.is_finite()) || cfg.min_points == 0 {
                return Err(format!("class '{name}': eps_m must be > 0 and min_points ≥ 1"));
            }
            if cfg.max_extent_m.is_some_and(|m| m.is_nan() || m <= 0.0) {
                return Err(format!("class '{name}': max_extent_m must be > 0"));
            }
        }
        Ok(())
    }

    /// A stable 64-bit fingerprint (FNV-1a of the canonical JSON form).
    pub fn fingerprint(&self) -> u64 {
        let json = serde_json_canonical(self);
        crate::hash::fnv1a64(json.as_bytes())
    }

    /// A fingerprint's text form (16 hex digits), as maps, JSON bodies and the CLI write it.
    pub fn fingerprint_text(fingerprint: u64) -> String {
        format!("{fingerprint:016x}")
    }

    /// Parses a fingerprint's text form.
    ///
    /// # Errors
    /// Text that is not hexadecimal, named in the message.
    /// Exactly the text [`ExtractParams::fingerprint_text`] writes
    /// ([`FINGERPRINT_PATTERN`]): one text per fingerprint.
    pub fn parse_fingerprint(text: &str) -> Result<u64, String> {
        let canonical = text.len() == 16 && text.bytes().all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b));
        canonical
            .then(|| u64::from_str_radix(text, 16).ok())
            .flatten()
            .ok_or_else(|| format!("extraction_fingerprint '{text}' is not 16 lower-case hexadecimal digits"))
    }

    fn settings_for(&self, class: Class) -> Option<&ClassClustering> {
        self.classes.keeps(class).then(|| self.clustering.get(class.name())).flatten()
    }
}

fn serde_json_canonical(p: &ExtractParams) -> String {
    // BTreeMap keeps the key order stable; Debug of f32 is round-trip exact.
    let mut s = format!("classes={};", p.classes.as_str());
    for (k, v) in &p.clustering {
        s.push_str(&format!("{k}:{:?}/{}/{:?}/{:?};", v.eps_m, v.min_points, v.voxel_m, v.max_extent_m));
    }
    s
}

/// Extracts the objects of a labelled scan.
///
/// # Panics
/// Never on valid `Labels` from [`crate::io::read_labels`], which checks that
/// there is one label per point.
pub fn extract_objects(scan: &Scan, labels: &Labels, params: &ExtractParams) -> ObjectSet {
    assert_eq!(scan.points_m.len(), labels.classes.len(), "one label per point");
    // Resolve each class's settings once: a per-point map lookup by name
    // would cost more than the clustering.
    let active: Vec<(Class, ClassClustering)> =
        Class::all().filter_map(|c| params.settings_for(c).map(|cfg| (c, *cfg))).collect();
    let mut slot_of_id = [u8::MAX; 256];
    for (slot, (c, _)) in active.iter().enumerate() {
        slot_of_id[usize::from(c.id())] = slot as u8;
    }
    let mut per_slot: Vec<Vec<[f32; 3]>> = vec![Vec::new(); active.len()];
    for (p, c) in scan.points_m.iter().zip(&labels.classes) {
        if let Some(c) = c {
            let slot = slot_of_id[usize::from(c.id())];
            if slot != u8::MAX {
                per_slot[usize::from(slot)].push(*p);
            }
        }
    }
    let per_class = active.iter().zip(per_slot).map(|((c, cfg), pts)| (*c, cfg, pts));
    let mut objects = Vec::new();
    for (class, cfg, points) in per_class {
        let labels = dbscan_voxel(&points, cfg.eps_m, cfg.min_points, cfg.voxel_m);
        let nclusters = labels.iter().flatten().max().map_or(0, |m| *m as usize + 1);
        let mut clusters: Vec<Vec<[f32; 3]>> = vec![Vec::new(); nclusters];
        for (p, l) in points.iter().zip(&labels) {
            if let Some(l) = l {
                clusters[*l as usize].push(*p);
            }
        }
        for cluster in clusters.iter().filter(|c| c.len() >= cfg.min_points) {
            match cfg.max_extent_m {
                Some(max_extent_m) => {
                    for segment in split_by_extent(cluster, max_extent_m) {
                        objects.push(Object { position_m: centroid(&segment), class });
                    }
                }
                None => objects.push(Object { position_m: centroid(cluster), class }),
            }
        }
    }
    ObjectSet::new(objects)
}

fn centroid(points: &[[f32; 3]]) -> [f32; 3] {
    let mut s = [0f64; 3];
    for p in points {
        for k in 0..3 {
            s[k] += f64::from(p[k]);
        }
    }
    let n = points.len().max(1) as f64;
    [(s[0] / n) as f32, (s[1] / n) as f32, (s[2] / n) as f32]
}

/// Cuts a cluster into equal slices along its principal ground-plane axis so
/// that no slice is longer than `max_extent_m`. The axis comes from the
/// cluster's own covariance, so the cut does not depend on the sensor's yaw.
fn split_by_extent(points: &[[f32; 3]], max_extent_m: f32) -> Vec<Vec<[f32; 3]>> {
    let c = centroid(points);
    let (mut sxx, mut sxy, mut syy) = (0f64, 0f64, 0f64);
    for p in points {
        let (dx, dy) = (f64::from(p[0] - c[0]), f64::from(p[1] - c[1]));
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
    }
    let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let (ax, ay) = (angle.cos() as f32, angle.sin() as f32);
    let proj: Vec<f32> = points.iter().map(|p| (p[0] - c[0]) * ax + (p[1] - c[1]) * ay).collect();
    let (lo, hi) = proj.iter().fold((f32::MAX, f32::MIN), |(lo, hi), &t| (lo.min(t), hi.max(t)));
    let k = (((hi - lo) / max_extent_m).ceil() as usize).max(1);
    if k == 1 {
        return vec![points.to_vec()];
    }
    let step = (hi - lo) / k as f32;
    let mut out = vec![Vec::new(); k];
    for (p, t) in points.iter().zip(&proj) {
        out[(((t - lo) / step) as usize).min(k - 1)].push(*p);
    }
    out.retain(|s| !s.is_empty());
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_fingerprint_is_stable() {
        let p = ExtractParams::default();
        p.validate().unwrap();
        assert_eq!(p.fingerprint(), ExtractParams::default().fingerprint());
        let mut q = p.clone();
        q.clustering.get_mut("pole").unwrap().eps_m = 0.3;
        assert_ne!(p.fingerprint(), q.fingerprint());
        q.clustering.insert("bogus".into(), p.clustering["pole"]);
        assert!(q.validate().unwrap_err().contains("bogus"));
    }

    #[test]
    fn split_cuts_a_long_wall_into_bounded_segments() {
        let wall: Vec<[f32; 3]> = (0..1000).map(|i| [i as f32 * 0.03, 0.5 * (i % 7) as f32 * 0.01, 1.0]).collect();
        let segs = split_by_extent(&wall, 10.0);
        assert_eq!(segs.len(), 3);
        assert_eq!(segs.iter().map(Vec::len).sum::<usize>(), 1000);
    }
}
