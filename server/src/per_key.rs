//! Counts held per key (a client's connections, a client's admitted jobs):
//! one entry per key that holds something, so a flood of keys that come and
//! go leaves nothing behind.

use std::borrow::Borrow;
use std::collections::HashMap;
use std::hash::Hash;

/// How many of something each key holds.
#[derive(Debug)]
pub struct PerKey<K> {
    counts: HashMap<K, usize>,
}

impl<K> Default for PerKey<K> {
    fn default() -> Self {
        PerKey { counts: HashMap::new() }
    }
}

impl<K: Hash + Eq> PerKey<K> {
    /// What `key` holds now.
    pub fn get<Q: Hash + Eq + ?Sized>(&self, key: &Q) -> usize
    where
        K: Borrow<Q>,
    {
        self.counts.get(key).copied().unwrap_or(0)
    }

    /// `key` holds one more.
    pub fn add(&mut self, key: K) {
        *self.counts.entry(key).or_insert(0) += 1;
    }

    /// `key` holds one fewer (its entry goes when it holds none).
    pub fn remove<Q: Hash + Eq + ?Sized>(&mut self, key: &Q)
    where
        K: Borrow<Q>,
    {
        if let Some(n) = self.counts.get_mut(key) {
            *n -= 1;
            if *n == 0 {
                self.counts.remove(key);
            }
        }
    }

    /// Keys holding something.
    pub fn len(&self) -> usize {
        self.counts.len()
    }

    /// Whether no key holds anything.
    pub fn is_empty(&self) -> bool {
        self.counts.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_key_that_holds_nothing_leaves_no_entry() {
        let mut held: PerKey<&str> = PerKey::default();
        held.add("a");
        held.add("a");
        held.add("b");
        held.remove(&"a");
        assert_eq!((held.get(&"a"), held.get(&"b"), held.len()), (1, 1, 2));
        held.remove(&"a");
        held.remove(&"b");
        held.remove(&"never");
        assert!(held.is_empty());
    }
}
