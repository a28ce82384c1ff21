//! The query-degradation model of `objloc eval --degrade` (fixed in
//! `docs/design.md`), applied in this order: drop a fraction of the objects;
//! relabel a fraction of the rest to another class present in the set; add
//! Gaussian noise σ = `jitter_m` to every coordinate; add spurious objects
//! (a fraction of the original count) uniformly inside the set's bounding
//! box, with classes drawn from the set's classes.
//! `train/objloc_train/data.py::degrade` mirrors this for training the
//! learned matcher: change both together.

use rand::seq::SliceRandom;
use rand::Rng;
use serde::Serialize;

use crate::class::Class;
use crate::object::{Object, ObjectSet};

/// How to corrupt a query set.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Degrade {
    /// Fraction of objects dropped.
    pub dropout: f64,
    /// σ of the Gaussian noise per coordinate, metres.
    pub jitter_m: f64,
    /// Spurious objects as a fraction of the original count.
    pub spurious: f64,
    /// Fraction of the remaining objects relabelled.
    pub class_flip: f64,
}

impl Degrade {
    /// Parses `dropout=0.3,jitter_m=0.1,spurious=0.2,class_flip=0.05` (any subset).
    ///
    /// # Errors
    /// An unknown key, a malformed number or a value out of range, named.
    pub fn parse(spec: &str) -> Result<Degrade, String> {
        let mut d = Degrade::default();
        for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let (key, value) = part.split_once('=').ok_or_else(|| format!("'{part}' is not key=value"))?;
            let v: f64 = value.trim().parse().map_err(|_| format!("{key}: '{value}' is not a number"))?;
            let (slot, max) = match key.trim() {
                "dropout" => (&mut d.dropout, 1.0),
                "jitter_m" => (&mut d.jitter_m, 10.0),
                "spurious" => (&mut d.spurious, 10.0),
                "class_flip" => (&mut d.class_flip, 1.0),
                other => {
                    return Err(format!("unknown degrade key '{other}' (dropout, jitter_m, spurious, class_flip)"))
                }
            };
            if !(0.0..=max).contains(&v) {
                return Err(format!("{key} = {v} outside 0–{max}"));
            }
            *slot = v;
        }
        Ok(d)
    }

    /// Corrupts `set` with randomness from `rng`.
    pub fn apply(&self, set: &ObjectSet, rng: &mut impl Rng) -> ObjectSet {
        let original = set.len();
        let mut objects = set.objects.clone();
        // 1. Dropout.
        objects.shuffle(rng);
        objects.truncate(original - (self.dropout * original as f64).round() as usize);
        // 2. Class flips, to another class present in the set.
        let mut classes: Vec<Class> = objects.iter().map(|o| o.class).collect();
        classes.sort();
        classes.dedup();
        if classes.len() > 1 {
            let flips = (self.class_flip * objects.len() as f64).round() as usize;
            let mut idx: Vec<usize> = (0..objects.len()).collect();
            idx.shuffle(rng);
            for &i in idx.iter().take(flips) {
                let others: Vec<Class> = classes.iter().copied().filter(|c| *c != objects[i].class).collect();
                objects[i].class = others[rng.random_range(0..others.len())];
            }
        }
        // 3. Jitter.
        if self.jitter_m > 0.0 {
            for o in &mut objects {
                for c in &mut o.position_m {
                    *c += (self.jitter_m * gaussian(rng)) as f32;
                }
            }
        }
        // 4. Spurious objects inside the bounding box.
        let spurious = (self.spurious * original as f64).round() as usize;
        if spurious > 0 && !objects.is_empty() {
            let mut lo = [f32::MAX; 3];
            let mut hi = [f32::MIN; 3];
            for o in &objects {
                for k in 0..3 {
                    lo[k] = lo[k].min(o.position_m[k]);
                    hi[k] = hi[k].max(o.position_m[k]);
                }
            }
            for _ in 0..spurious {
                let position_m =
                    std::array::from_fn(|k| if hi[k] > lo[k] { rng.random_range(lo[k]..hi[k]) } else { lo[k] });
                let class = classes[rng.random_range(0..classes.len())];
                objects.push(Object { position_m, class });
            }
        }
        ObjectSet { label_set_version: set.label_set_version, objects }
    }
}

/// A standard normal draw (Box–Muller).
pub fn gaussian(rng: &mut impl Rng) -> f64 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn parse_accepts_subsets_and_names_errors() {
        let d = Degrade::parse("dropout=0.3,jitter_m=0.1,spurious=0.2,class_flip=0.05").unwrap();
        assert_eq!(d, Degrade { dropout: 0.3, jitter_m: 0.1, spurious: 0.2, class_flip: 0.05 });
        assert_eq!(Degrade::parse("jitter_m=0.2").unwrap().jitter_m, 0.2);
        assert!(Degrade::parse("dropuot=0.3").unwrap_err().contains("unknown degrade key"));
        assert!(Degrade::parse("dropout=2").unwrap_err().contains("outside"));
    }

    #[test]
    fn apply_changes_counts_as_specified() {
        let pole = Class::from_name("pole").unwrap();
        let car = Class::from_name("car").unwrap();
        let set = ObjectSet::new(
            (0..100)
                .map(|i| Object { position_m: [i as f32, 0.0, 0.0], class: if i % 2 == 0 { pole } else { car } })
                .collect(),
        );
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let d = Degrade { dropout: 0.3, spurious: 0.2, class_flip: 0.0, jitter_m: 0.0 };
        let out = d.apply(&set, &mut rng);
        assert_eq!(out.len(), 70 + 20);
    }
}
