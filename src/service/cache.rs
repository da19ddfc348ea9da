//! In-memory caches of the correspondence path: loaded models, loaded shapes, each shape's learned
//! network features under each model ([`crate::correspond::SpectralFeatures`]), and each pair's
//! functional map under each model ([`crate::correspond::SolvedFmap`]).
//!
//! FM-Net is Siamese: a shape's features depend on (shape, model) only, so a pair whose two shapes were
//! seen before needs no network pass; and the functional map of a pair depends on the two shapes'
//! features, the model and the solve's orientation weight only, so a pair asked for again (with
//! another refinement, say) needs no solve. Entries are bounded (least recently used out) and dropped when
//! their mesh or model is deleted. An entry computed while a deletion happened is not stored (the
//! cache's epoch changed), so a deleted and re-created id never sees a stale value.

use crate::correspond::{SolvedFmap, SpectralFeatures};
use crate::fmnet::FmNetModel;
use crate::shape::Shape;
use std::collections::HashMap;
use std::hash::Hash;
use std::sync::{Arc, Condvar, Mutex};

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

/// How a value was obtained by [`MatchCache::get_or_compute_features`] (and the shape and model
/// counterparts).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Obtained {
    /// It was in the cache.
    Hit,
    /// This caller computed it.
    Computed,
    /// A concurrent caller was computing it; this one waited for that result.
    Shared,
}

/// The state of one computation in flight.
enum FlightState<V> {
    Running,
    Done(Arc<V>),
    /// The computation failed (or panicked): nothing is shared or cached; waiters try again.
    Failed,
}

/// One computation in flight, which concurrent callers of the same key wait for instead of
/// repeating it.
struct Flight<V> {
    state: Mutex<FlightState<V>>,
    done: Condvar,
}

impl<V> Flight<V> {
    fn new() -> Self {
        Flight {
            state: Mutex::new(FlightState::Running),
            done: Condvar::new(),
        }
    }

    fn finish(&self, result: Option<Arc<V>>) {
        let mut g = self.state.lock().unwrap_or_else(|p| p.into_inner());
        *g = match result {
            Some(v) => FlightState::Done(v),
            None => FlightState::Failed,
        };
        self.done.notify_all();
    }

    /// Block until the computation ends: its value, or `None` when it failed.
    fn wait(&self) -> Option<Arc<V>> {
        let mut g = self.state.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            match &*g {
                FlightState::Running => {
                    g = self.done.wait(g).unwrap_or_else(|p| p.into_inner());
                }
                FlightState::Done(v) => return Some(v.clone()),
                FlightState::Failed => return None,
            }
        }
    }
}

/// Cached values of one kind and the computations of that kind in flight.
struct Table<K, V> {
    ready: Lru<K, V>,
    flights: HashMap<K, Arc<Flight<V>>>,
    /// Computations run (successful or not) through [`MatchCache`]'s single-flight path.
    computations: u64,
}

impl<K: Eq + Hash + Clone, V> Table<K, V> {
    fn new(capacity: usize) -> Self {
        Table {
            ready: Lru::new(capacity),
            flights: HashMap::new(),
            computations: 0,
        }
    }

    /// Drop cached values and forget flights of the keys `keep` rejects. A computation in flight
    /// for such a key goes on for the callers already waiting for it, but a new caller starts a fresh
    /// one, and its result is not cached (the epoch changed).
    fn retain(&mut self, mut keep: impl FnMut(&K) -> bool) {
        self.ready.retain(&mut keep);
        self.flights.retain(|k, _| keep(k));
    }
}

struct Inner {
    /// Bumped by every invalidation; a value computed across a bump is not stored.
    epoch: u64,
    features: Table<(String, String), SpectralFeatures>,
    solves: Table<SolveKey, SolvedFmap>,
    shapes: Table<String, Shape>,
    models: Table<String, FmNetModel>,
    /// The generation (creation time) of each model whose values are cached.
    generations: HashMap<String, String>,
}

/// The caches of one server.
///
/// Single flight: the `get_or_compute_*` methods run a missing value's computation once however many
/// callers ask for it at the same time; the others block (they run on blocking threads: request
/// handlers' `spawn_blocking` and job workers) until it ends and share its value. The cache's lock is
/// never held while computing or waiting, and a computing caller waits for nothing else, so no cycle
/// of waits can form. A failed (or panicking) computation is neither cached nor shared: its waiters
/// try again, one of them computing.
pub struct MatchCache {
    inner: Mutex<Inner>,
    /// The server's inference precision for every model it loads (`None`: each model card's).
    precision: Option<crate::fmnet::host_net::Precision>,
}

/// Entry counts of the caches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CacheSizes {
    pub features: usize,
    pub shapes: usize,
    pub models: usize,
}

/// The cache key of mesh `part` preprocessed as a part of mesh `whole` (at the whole's area; see
/// [`crate::pipeline::preprocess_at_area`]): its shape and features are cached under this key beside
/// the meshes' own. Mesh ids are hex, so the separator cannot occur in one.
pub fn partial_key(part: &str, whole: &str) -> String {
    format!("{part}@{whole}")
}

/// Whether a shape key is `mesh` or a partial shape with `mesh` as its part or whole.
fn key_mentions(key: &str, mesh: &str) -> bool {
    key == mesh || key.split('@').any(|k| k == mesh)
}

/// The key of a pair's functional map: the source's and the target's shape keys (a mesh id, or a
/// [`partial_key`]), the model, and the orientation weight of the solve (its bits).
pub type SolveKey = (String, String, String, u64);

/// Most loaded models kept.
const MODELS_KEPT: usize = 4;

/// What a caller found under the lock.
enum Step<V> {
    Hit(Arc<V>),
    Join(Arc<Flight<V>>),
    Lead(Arc<Flight<V>>),
    /// An invalidation happened since the caller's epoch: its inputs may be stale, so its result is
    /// neither shared nor cached.
    Alone,
}

/// Ends a leader's flight on every path out, panics included: removes it from the table (only if it
/// is still this flight there) and wakes the waiters, with the value to share or `None`.
struct Leader<'a, K: Eq + Hash + Clone, V> {
    cache: &'a MatchCache,
    table: fn(&mut Inner) -> &mut Table<K, V>,
    key: K,
    flight: Arc<Flight<V>>,
    epoch: u64,
    value: Option<Arc<V>>,
}

impl<K: Eq + Hash + Clone, V> Drop for Leader<'_, K, V> {
    fn drop(&mut self) {
        {
            let mut g = self.cache.lock();
            let current = g.epoch;
            let t = (self.table)(&mut g);
            if t.flights
                .get(&self.key)
                .is_some_and(|f| Arc::ptr_eq(f, &self.flight))
            {
                t.flights.remove(&self.key);
            }
            // cached and unlisted under the same lock: a new caller finds the one or the other
            if let Some(v) = &self.value {
                if current == self.epoch {
                    t.ready.insert(self.key.clone(), v.clone());
                }
            }
        }
        self.flight.finish(self.value.take());
    }
}

impl MatchCache {
    /// `features`: most (mesh, model) feature entries; `shapes`: most loaded shapes.
    pub fn new(features: usize, shapes: usize) -> Self {
        MatchCache {
            inner: Mutex::new(Inner {
                epoch: 0,
                features: Table::new(features),
                solves: Table::new(features),
                shapes: Table::new(shapes),
                models: Table::new(MODELS_KEPT),
                generations: HashMap::new(),
            }),
            precision: None,
        }
    }

    /// The same cache, loading every model at `precision` (when given) instead of its card's.
    pub fn with_inference_precision(
        mut self,
        precision: Option<crate::fmnet::host_net::Precision>,
    ) -> Self {
        self.precision = precision;
        self
    }

    /// The precision models are loaded at, when the server overrides their cards'.
    pub fn inference_precision(&self) -> Option<crate::fmnet::host_net::Precision> {
        self.precision
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Note the generation of `model` about to be used: where it differs from the one whose values
    /// are cached (the model was deleted and registered again under its name, possibly through
    /// another server), those are forgotten first.
    pub fn see_model_generation(&self, model: &str, generation: &str) {
        let mut g = self.lock();
        match g.generations.get(model) {
            Some(seen) if seen == generation => {}
            Some(_) => {
                drop(g);
                self.invalidate_model(model);
                self.lock()
                    .generations
                    .insert(model.to_string(), generation.to_string());
            }
            None => {
                g.generations
                    .insert(model.to_string(), generation.to_string());
            }
        }
    }

    /// The current epoch, to pass back to the `put_*` of a value computed from now on.
    pub fn epoch(&self) -> u64 {
        self.lock().epoch
    }

    /// The cached value of `key`, else the value of a computation of it in flight, else `compute()`'s
    /// (run here, once, and cached unless an invalidation happened since `epoch`). `epoch` is the
    /// caller's [`MatchCache::epoch`] from before it read the inputs of `compute`.
    fn get_or_compute<K, V, E>(
        &self,
        table: fn(&mut Inner) -> &mut Table<K, V>,
        epoch: u64,
        key: K,
        compute: impl FnOnce() -> Result<V, E>,
    ) -> Result<(Arc<V>, Obtained), E>
    where
        K: Eq + Hash + Clone,
    {
        let mut compute = Some(compute);
        loop {
            let step = {
                let mut g = self.lock();
                let current = g.epoch;
                let t = table(&mut g);
                if let Some(v) = t.ready.get(&key) {
                    Step::Hit(v)
                } else if let Some(f) = t.flights.get(&key) {
                    Step::Join(f.clone())
                } else {
                    t.computations += 1;
                    if current == epoch {
                        let f = Arc::new(Flight::new());
                        t.flights.insert(key.clone(), f.clone());
                        Step::Lead(f)
                    } else {
                        Step::Alone
                    }
                }
            };
            match step {
                Step::Hit(v) => return Ok((v, Obtained::Hit)),
                Step::Join(f) => match f.wait() {
                    Some(v) => return Ok((v, Obtained::Shared)),
                    // the leader failed: look again (someone may be computing it anew, or we will)
                    None => continue,
                },
                Step::Lead(flight) => {
                    let mut leader = Leader {
                        cache: self,
                        table,
                        key,
                        flight,
                        epoch,
                        value: None,
                    };
                    let v = Arc::new(compute.take().expect("computed at most once")()?);
                    leader.value = Some(v.clone());
                    return Ok((v, Obtained::Computed));
                }
                Step::Alone => {
                    return Ok((
                        Arc::new(compute.take().expect("computed at most once")()?),
                        Obtained::Computed,
                    ))
                }
            }
        }
    }

    /// The features of `mesh` under `model`: cached, shared with a concurrent computation, or
    /// computed by `compute` (see [`MatchCache`]: single flight).
    pub fn get_or_compute_features<E>(
        &self,
        epoch: u64,
        mesh: &str,
        model: &str,
        compute: impl FnOnce() -> Result<SpectralFeatures, E>,
    ) -> Result<(Arc<SpectralFeatures>, Obtained), E> {
        self.get_or_compute(
            |i| &mut i.features,
            epoch,
            (mesh.to_string(), model.to_string()),
            compute,
        )
    }

    /// The functional map of the pair `key` (single flight).
    pub fn get_or_compute_solve<E>(
        &self,
        epoch: u64,
        key: SolveKey,
        compute: impl FnOnce() -> Result<SolvedFmap, E>,
    ) -> Result<(Arc<SolvedFmap>, Obtained), E> {
        self.get_or_compute(|i| &mut i.solves, epoch, key, compute)
    }

    /// How many functional maps were solved through [`MatchCache::get_or_compute_solve`].
    pub fn solve_computations(&self) -> u64 {
        self.lock().solves.computations
    }

    /// The loaded shape of `mesh` (single flight).
    pub fn get_or_load_shape<E>(
        &self,
        epoch: u64,
        mesh: &str,
        load: impl FnOnce() -> Result<Shape, E>,
    ) -> Result<(Arc<Shape>, Obtained), E> {
        self.get_or_compute(|i| &mut i.shapes, epoch, mesh.to_string(), load)
    }

    /// The loaded `model` (single flight).
    pub fn get_or_load_model<E>(
        &self,
        epoch: u64,
        model: &str,
        load: impl FnOnce() -> Result<FmNetModel, E>,
    ) -> Result<(Arc<FmNetModel>, Obtained), E> {
        self.get_or_compute(|i| &mut i.models, epoch, model.to_string(), load)
    }

    /// How many times the features of some (mesh, model) were computed through
    /// [`MatchCache::get_or_compute_features`] (failed computations included).
    pub fn feature_computations(&self) -> u64 {
        self.lock().features.computations
    }

    pub fn features(&self, mesh: &str, model: &str) -> Option<Arc<SpectralFeatures>> {
        self.lock()
            .features
            .ready
            .get(&(mesh.to_string(), model.to_string()))
    }

    pub fn put_features(&self, epoch: u64, mesh: &str, model: &str, f: Arc<SpectralFeatures>) {
        let mut g = self.lock();
        if g.epoch == epoch {
            g.features
                .ready
                .insert((mesh.to_string(), model.to_string()), f);
        }
    }

    pub fn shape(&self, mesh: &str) -> Option<Arc<Shape>> {
        self.lock().shapes.ready.get(&mesh.to_string())
    }

    pub fn put_shape(&self, epoch: u64, mesh: &str, s: Arc<Shape>) {
        let mut g = self.lock();
        if g.epoch == epoch {
            g.shapes.ready.insert(mesh.to_string(), s);
        }
    }

    pub fn model(&self, model: &str) -> Option<Arc<FmNetModel>> {
        self.lock().models.ready.get(&model.to_string())
    }

    pub fn put_model(&self, epoch: u64, model: &str, m: Arc<FmNetModel>) {
        let mut g = self.lock();
        if g.epoch == epoch {
            g.models.ready.insert(model.to_string(), m);
        }
    }

    /// Forget everything cached about a mesh (it was deleted), its partial shapes
    /// ([`partial_key`]) as a part and as a whole included.
    pub fn invalidate_mesh(&self, mesh: &str) {
        let mut g = self.lock();
        g.epoch += 1;
        g.features.retain(|(m, _)| !key_mentions(m, mesh));
        g.solves
            .retain(|(x, y, _, _)| !key_mentions(x, mesh) && !key_mentions(y, mesh));
        g.shapes.retain(|m| !key_mentions(m, mesh));
    }

    /// Forget everything cached about a model (it was deleted).
    pub fn invalidate_model(&self, model: &str) {
        let mut g = self.lock();
        g.epoch += 1;
        g.features.retain(|(_, m)| m != model);
        g.solves.retain(|(_, _, m, _)| m != model);
        g.models.retain(|m| m != model);
    }

    pub fn sizes(&self) -> CacheSizes {
        let g = self.lock();
        CacheSizes {
            features: g.features.ready.len(),
            shapes: g.shapes.ready.len(),
            models: g.models.ready.len(),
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
                orientation_ops: None,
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

    #[test]
    fn deleting_a_mesh_drops_the_partial_shapes_it_is_the_part_or_whole_of() {
        let c = MatchCache::new(8, 8);
        let e = c.epoch();
        let (ab, ba, cd) = (
            partial_key("a", "b"),
            partial_key("b", "a"),
            partial_key("c", "d"),
        );
        for k in [&ab, &ba, &cd] {
            c.put_features(e, k, "m", Arc::new(marked(1.0)));
        }
        c.invalidate_mesh("a");
        assert!(c.features(&ab, "m").is_none() && c.features(&ba, "m").is_none());
        assert!(c.features(&cd, "m").is_some(), "other pairs kept");
        // a mesh id that is a prefix of another's is not the other
        let e = c.epoch();
        c.put_features(e, &partial_key("cc", "x"), "m", Arc::new(marked(2.0)));
        c.invalidate_mesh("c");
        assert!(c.features(&cd, "m").is_none());
        assert!(c.features(&partial_key("cc", "x"), "m").is_some());
    }

    fn marked(v: f64) -> SpectralFeatures {
        let mut coefficients = faer::Mat::zeros(1, 1);
        coefficients[(0, 0)] = v;
        SpectralFeatures {
            coefficients,
            evals: vec![0.0],
            orientation_ops: None,
        }
    }

    fn mark(f: &SpectralFeatures) -> f64 {
        f.coefficients[(0, 0)]
    }

    /// A computation that waits for `go` before answering `v` (or failing, or panicking).
    fn gated(
        go: std::sync::mpsc::Receiver<()>,
        v: Result<f64, &'static str>,
    ) -> impl FnOnce() -> Result<SpectralFeatures, String> {
        move || {
            go.recv().ok();
            match v {
                Ok(v) => Ok(marked(v)),
                Err("panic") => panic!("the computation panics"),
                Err(e) => Err(e.to_string()),
            }
        }
    }

    /// Long enough for spawned callers to find the flight in progress.
    const SETTLE: std::time::Duration = std::time::Duration::from_millis(150);

    #[test]
    fn concurrent_misses_compute_once_and_share_the_value() {
        let c = Arc::new(MatchCache::new(8, 8));
        let (go, gate) = std::sync::mpsc::channel();
        let e = c.epoch();
        let leader = {
            let c = c.clone();
            std::thread::spawn(move || c.get_or_compute_features(e, "a", "m", gated(gate, Ok(7.0))))
        };
        std::thread::sleep(SETTLE);
        let others: Vec<_> = (0..4)
            .map(|_| {
                let c = c.clone();
                std::thread::spawn(move || {
                    c.get_or_compute_features(e, "a", "m", || -> Result<_, String> {
                        Ok(marked(-1.0))
                    })
                })
            })
            .collect();
        std::thread::sleep(SETTLE);
        go.send(()).unwrap();
        let (lv, how) = leader.join().unwrap().unwrap();
        assert_eq!((mark(&lv), how), (7.0, Obtained::Computed));
        for o in others {
            let (v, how) = o.join().unwrap().unwrap();
            assert_eq!(
                how,
                Obtained::Shared,
                "waited for the computation in flight"
            );
            assert!(Arc::ptr_eq(&v, &lv), "the very same value");
        }
        assert_eq!(c.feature_computations(), 1);
        let (v, how) = c
            .get_or_compute_features(e, "a", "m", || -> Result<_, String> { Ok(marked(-1.0)) })
            .unwrap();
        assert_eq!((mark(&v), how), (7.0, Obtained::Hit));
        assert_eq!(c.feature_computations(), 1);
    }

    #[test]
    fn failures_are_neither_cached_nor_shared_and_waiters_recover() {
        for failure in ["error", "panic"] {
            let c = Arc::new(MatchCache::new(8, 8));
            let e = c.epoch();
            // a failure alone: not cached, the next caller computes again
            let r = c
                .get_or_compute_features(e, "a", "m", || -> Result<_, String> { Err("no".into()) });
            assert!(r.is_err());
            assert!(c.features("a", "m").is_none());
            // a failing computation with callers waiting for it: they try again, one computing
            let (go, gate) = std::sync::mpsc::channel();
            let leader = {
                let c = c.clone();
                std::thread::spawn(move || {
                    c.get_or_compute_features(e, "a", "m", gated(gate, Err(failure)))
                })
            };
            std::thread::sleep(SETTLE);
            let waiters: Vec<_> = (0..2)
                .map(|i| {
                    let c = c.clone();
                    std::thread::spawn(move || {
                        c.get_or_compute_features(e, "a", "m", move || -> Result<_, String> {
                            Ok(marked(i as f64 + 1.0))
                        })
                    })
                })
                .collect();
            std::thread::sleep(SETTLE);
            go.send(()).unwrap();
            match leader.join() {
                Ok(r) => assert!(r.is_err() && failure == "error"),
                Err(_) => assert_eq!(failure, "panic"),
            }
            let got: Vec<_> = waiters
                .into_iter()
                .map(|w| w.join().unwrap().unwrap())
                .collect();
            // one computes; the other waits for that (or, waking later, finds it cached)
            let computed = got.iter().filter(|(_, h)| *h == Obtained::Computed).count();
            assert_eq!(computed, 1, "{failure}: {got:?}");
            assert!(Arc::ptr_eq(&got[0].0, &got[1].0));
            assert_eq!(c.feature_computations(), 3, "{failure}");
            assert_eq!(
                c.features("a", "m").map(|f| mark(&f)),
                Some(mark(&got[0].0))
            );
        }
    }

    #[test]
    fn a_deletion_during_a_computation_keeps_its_result_out() {
        let c = Arc::new(MatchCache::new(8, 8));
        let (go, gate) = std::sync::mpsc::channel();
        let e = c.epoch();
        let before = {
            let c = c.clone();
            std::thread::spawn(move || c.get_or_compute_features(e, "a", "m", gated(gate, Ok(1.0))))
        };
        std::thread::sleep(SETTLE);
        c.invalidate_mesh("a");
        // a caller after the deletion does not join the computation from before it
        let e2 = c.epoch();
        let (v, how) = c
            .get_or_compute_features(e2, "a", "m", || -> Result<_, String> { Ok(marked(2.0)) })
            .unwrap();
        assert_eq!((mark(&v), how), (2.0, Obtained::Computed));
        // a caller whose inputs are from before the deletion computes alone, caching nothing
        c.invalidate_mesh("a");
        let (v, how) = c
            .get_or_compute_features(e2, "a", "m", || -> Result<_, String> { Ok(marked(3.0)) })
            .unwrap();
        assert_eq!((mark(&v), how), (3.0, Obtained::Computed));
        assert!(c.features("a", "m").is_none());
        let e3 = c.epoch();
        c.get_or_compute_features(e3, "a", "m", || -> Result<_, String> { Ok(marked(4.0)) })
            .unwrap();
        go.send(()).unwrap();
        let (v, _) = before.join().unwrap().unwrap();
        assert_eq!(mark(&v), 1.0, "its own caller still gets it");
        assert_eq!(
            c.features("a", "m").map(|f| mark(&f)),
            Some(4.0),
            "the value from before the deletion is not cached"
        );
    }
}
