//! In-memory caches of the correspondence path: loaded models, loaded shapes, and each shape's learned
//! network features under each model ([`crate::correspond::SpectralFeatures`]).
//!
//! FM-Net is Siamese: a shape's features depend on (shape, model) only, so a pair whose two shapes were
//! seen before needs no network pass. Entries are bounded (least recently used out) and dropped when
//! their mesh or model is deleted. An entry computed while a deletion happened is not stored (the
//! cache's epoch changed), so a deleted and re-created id never sees a stale value.

use crate::correspond::SpectralFeatures;
use crate::fmnet::FmNetModel;
use crate::shape::Shape;
use std::collections::HashMap;
use std::hash::Hash;
use std::sync::{Arc, Mutex};

/// A bounded map with least-recently-used eviction (a linear scan on eviction: the bounds are small).
pub struct Lru<K, V> {
    capacity: usize,
    tick: u64,
    entries: HashMap<K, (Arc<V>, u64)>,
}

impl<K: Eq + Hash + Clone, V> Lru<K, V> {
    pub fn new(capacity: usize) -> Self {
        Lru {
            capacity,
            tick: 0,
            entries: HashMap::new(),
        }
    }

    pub fn get(&mut self, k: &K) -> Option<Arc<V>> {
        self.tick += 1;
        let t = self.tick;
        self.entries.get_mut(k).map(|e| {
            e.1 = t;
            e.0.clone()
        })
    }

    pub fn insert(&mut self, k: K, v: Arc<V>) {
        if self.capacity == 0 {
            return;
        }
        self.tick += 1;
        self.entries.insert(k, (v, self.tick));
        while self.entries.len() > self.capacity {
            let oldest = self
                .entries
                .iter()
                .min_by_key(|(_, (_, t))| *t)
                .map(|(k, _)| k.clone());
            match oldest {
                Some(o) => {
                    self.entries.remove(&o);
                }
                None => break,
            }
        }
    }

    pub fn retain(&mut self, mut keep: impl FnMut(&K) -> bool) {
        self.entries.retain(|k, _| keep(k));
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}

struct Inner {
    /// Bumped by every invalidation; a value computed across a bump is not stored.
    epoch: u64,
    features: Lru<(String, String), SpectralFeatures>,
    shapes: Lru<String, Shape>,
    models: Lru<String, FmNetModel>,
}

/// The caches of one server.
pub struct MatchCache {
    inner: Mutex<Inner>,
}

/// Entry counts of the caches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CacheSizes {
    pub features: usize,
    pub shapes: usize,
    pub models: usize,
}

/// Most loaded models kept.
const MODELS_KEPT: usize = 4;

impl MatchCache {
    /// `features`: most (mesh, model) feature entries; `shapes`: most loaded shapes.
    pub fn new(features: usize, shapes: usize) -> Self {
        MatchCache {
            inner: Mutex::new(Inner {
                epoch: 0,
                features: Lru::new(features),
                shapes: Lru::new(shapes),
                models: Lru::new(MODELS_KEPT),
            }),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The current epoch, to pass back to the `put_*` of a value computed from now on.
    pub fn epoch(&self) -> u64 {
        self.lock().epoch
    }

    pub fn features(&self, mesh: &str, model: &str) -> Option<Arc<SpectralFeatures>> {
        self.lock()
            .features
            .get(&(mesh.to_string(), model.to_string()))
    }

    pub fn put_features(&self, epoch: u64, mesh: &str, model: &str, f: Arc<SpectralFeatures>) {
        let mut g = self.lock();
        if g.epoch == epoch {
            g.features.insert((mesh.to_string(), model.to_string()), f);
        }
    }

    pub fn shape(&self, mesh: &str) -> Option<Arc<Shape>> {
        self.lock().shapes.get(&mesh.to_string())
    }

    pub fn put_shape(&self, epoch: u64, mesh: &str, s: Arc<Shape>) {
        let mut g = self.lock();
        if g.epoch == epoch {
            g.shapes.insert(mesh.to_string(), s);
        }
    }

    pub fn model(&self, model: &str) -> Option<Arc<FmNetModel>> {
        self.lock().models.get(&model.to_string())
    }

    pub fn put_model(&self, epoch: u64, model: &str, m: Arc<FmNetModel>) {
        let mut g = self.lock();
        if g.epoch == epoch {
            g.models.insert(model.to_string(), m);
        }
    }

    /// Forget everything cached about a mesh (it was deleted).
    pub fn invalidate_mesh(&self, mesh: &str) {
        let mut g = self.lock();
        g.epoch += 1;
        g.features.retain(|(m, _)| m != mesh);
        g.shapes.retain(|m| m != mesh);
    }

    /// Forget everything cached about a model (it was deleted).
    pub fn invalidate_model(&self, model: &str) {
        let mut g = self.lock();
        g.epoch += 1;
        g.features.retain(|(_, m)| m != model);
        g.models.retain(|m| m != model);
    }

    pub fn sizes(&self) -> CacheSizes {
        let g = self.lock();
        CacheSizes {
            features: g.features.len(),
            shapes: g.shapes.len(),
            models: g.models.len(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lru_evicts_the_least_recently_used() {
        let mut l: Lru<u32, u32> = Lru::new(2);
        l.insert(1, Arc::new(10));
        l.insert(2, Arc::new(20));
        assert_eq!(l.get(&1).as_deref(), Some(&10)); // 1 is now more recent than 2
        l.insert(3, Arc::new(30));
        assert_eq!(l.len(), 2);
        assert!(l.get(&2).is_none(), "2 was the least recently used");
        assert_eq!(l.get(&1).as_deref(), Some(&10));
        assert_eq!(l.get(&3).as_deref(), Some(&30));
        let mut none: Lru<u32, u32> = Lru::new(0);
        none.insert(1, Arc::new(1));
        assert!(none.is_empty(), "capacity 0 disables the cache");
    }

    #[test]
    fn invalidation_drops_entries_and_refuses_values_computed_across_it() {
        let c = MatchCache::new(8, 8);
        let f = || {
            Arc::new(SpectralFeatures {
                coefficients: faer::Mat::zeros(2, 3),
                evals: vec![0.0, 1.0],
            })
        };
        let e = c.epoch();
        c.put_features(e, "a", "m1", f());
        c.put_features(e, "a", "m2", f());
        c.put_features(e, "b", "m1", f());
        assert!(c.features("a", "m1").is_some());
        c.invalidate_mesh("a");
        assert!(c.features("a", "m1").is_none() && c.features("a", "m2").is_none());
        assert!(c.features("b", "m1").is_some());
        // computed before the invalidation, stored after: refused
        c.put_features(e, "a", "m1", f());
        assert!(c.features("a", "m1").is_none());
        let e = c.epoch();
        c.put_features(e, "a", "m1", f());
        c.invalidate_model("m1");
        assert_eq!(c.sizes().features, 0);
    }
}
