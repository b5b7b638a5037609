//! A small least-recently-used cache bounded by a cost (entries, bytes),
//! shared by the shard reader (decoded Parquet footers) and the readers
//! above it (decoded row groups): readers of datasets far larger than
//! memory keep what they decoded last, and never more than the bound.

use std::collections::HashMap;
use std::hash::Hash;
use std::sync::Mutex;

/// Values by key, the sum of their costs at most `budget` (one entry is
/// always kept, whatever its cost); thread-safe, loads outside the lock.
pub struct Lru<K, V> {
    budget: usize,
    inner: Mutex<Inner<K, V>>,
}

struct Inner<K, V> {
    tick: u64,
    used: usize,
    kept: HashMap<K, (V, usize, u64)>,
}

impl<K: Hash + Eq + Ord + Copy, V: Clone> Lru<K, V> {
    pub fn new(budget: usize) -> Self {
        Lru {
            budget,
            inner: Mutex::new(Inner {
                tick: 0,
                used: 0,
                kept: HashMap::new(),
            }),
        }
    }

    /// The value of `key`: kept, or `load`ed and kept at `cost` of it, the
    /// least recently used ones out first until it fits.
    pub fn get_or_load<E>(
        &self,
        key: K,
        cost: impl Fn(&V) -> usize,
        load: impl FnOnce() -> Result<V, E>,
    ) -> Result<V, E> {
        if let Some(v) = self.get(key) {
            return Ok(v);
        }
        let v = load()?;
        self.insert(key, v.clone(), cost(&v));
        Ok(v)
    }

    fn get(&self, key: K) -> Option<V> {
        let mut g = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        g.tick += 1;
        let tick = g.tick;
        g.kept.get_mut(&key).map(|(v, _, used)| {
            *used = tick;
            v.clone()
        })
    }

    /// Keeps `value` under `key` at `cost`, evicting as needed.
    pub fn insert(&self, key: K, value: V, cost: usize) {
        let mut g = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        g.tick += 1;
        let tick = g.tick;
        if let Some((_, old, _)) = g.kept.remove(&key) {
            g.used -= old;
        }
        while g.used + cost > self.budget && !g.kept.is_empty() {
            let oldest = *g
                .kept
                .iter()
                .min_by_key(|(k, (_, _, t))| (*t, **k))
                .map(|(k, _)| k)
                .expect("not empty");
            if let Some((_, c, _)) = g.kept.remove(&oldest) {
                g.used -= c;
            }
        }
        g.kept.insert(key, (value, cost, tick));
        g.used += cost;
    }

    /// Lookups and insertions so far.
    pub fn lookups(&self) -> u64 {
        self.inner.lock().unwrap_or_else(|p| p.into_inner()).tick
    }

    /// Entries kept now.
    pub fn len(&self) -> usize {
        self.inner
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .kept
            .len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::Lru;

    #[test]
    fn the_least_recently_used_go_first_and_the_bound_holds() {
        let c: Lru<u32, u32> = Lru::new(3);
        let load = |v: u32| move || Ok::<u32, ()>(v);
        for k in 0..3 {
            c.get_or_load(k, |_| 1, load(k * 10)).unwrap();
        }
        // Touch 0, then add 3: 1 is the least recently used and goes.
        assert_eq!(c.get_or_load(0, |_| 1, load(99)).unwrap(), 0);
        c.get_or_load(3, |_| 1, load(30)).unwrap();
        assert_eq!(c.len(), 3);
        assert_eq!(c.get_or_load(1, |_| 1, load(11)).unwrap(), 11);
        // A value costing the whole budget evicts everything else.
        c.get_or_load(9, |_| 3, load(90)).unwrap();
        assert_eq!(c.len(), 1);
    }
}
