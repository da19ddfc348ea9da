//! The job queue: jobs live in SQLite; `workers` std threads (off the async runtime) claim them
//! atomically and run them through a [`JobRunner`] for their kind. Progress goes to the job row and wakes
//! the event streams. Cancel flips the job's flag; shutdown flips every flag and puts the interrupted jobs
//! back in the queue, to resume from their last checkpoint on the next start.

use super::blobs::Blobs;
use super::store::{JobRow, JobStatus, Lease, ProgressUpdate, Store};
use serde_json::{json, Value};
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// One progress report from a running job.
#[derive(Debug, Clone, Default)]
pub struct Progress {
    pub iteration: u64,
    pub t: Option<f64>,
    pub loss: Option<f64>,
    pub iterations_per_second: Option<f64>,
    pub eta_seconds: Option<f64>,
    /// A checkpoint written at this iteration (relative to the data directory).
    pub checkpoint: Option<String>,
}

/// What a runner sees of its job.
pub struct JobContext<'a> {
    pub job: &'a JobRow,
    /// Set when the job must stop (user cancel or shutdown): checkpoint and return `Outcome::Stopped`.
    pub cancel: &'a AtomicBool,
    /// Local directory for this job's checkpoints (created) and its scratch files.
    pub checkpoint_dir: PathBuf,
    /// Uploads, shapes, results, models and the checkpoints kept beyond this replica.
    pub blobs: Arc<Blobs>,
    /// How long this server's claim holds the job unrenewed.
    pub lease: Duration,
    pub progress: &'a dyn Fn(Progress),
}

pub enum Outcome {
    Succeeded {
        model: Option<String>,
        result: Option<Value>,
    },
    Stopped,
}

/// Runs jobs of one kind. Implementations are blocking and must poll `ctx.cancel`.
pub trait JobRunner: Send + Sync + 'static {
    fn run(&self, ctx: &JobContext) -> Result<Outcome, String>;
}

struct RunningJob {
    stop: Arc<AtomicBool>,
    user_cancel: Arc<AtomicBool>,
    /// The fencing token of this run's claim.
    fence: i64,
}

pub struct Queue {
    store: Arc<Store>,
    blobs: Arc<Blobs>,
    data_dir: PathBuf,
    /// This server's name on the jobs it holds (unique per start).
    owner: String,
    /// How long a claim holds a job unrenewed.
    lease: Duration,
    runners: HashMap<String, Arc<dyn JobRunner>>,
    running: Mutex<HashMap<String, RunningJob>>,
    shutdown: AtomicBool,
    wake: (Mutex<u64>, Condvar),
    events: tokio::sync::watch::Sender<u64>,
    threads: Mutex<Vec<std::thread::JoinHandle<()>>>,
}

impl Queue {
    pub fn new(
        store: Arc<Store>,
        blobs: Arc<Blobs>,
        data_dir: PathBuf,
        runners: HashMap<String, Arc<dyn JobRunner>>,
        lease: Duration,
    ) -> Arc<Queue> {
        Arc::new(Queue {
            store,
            blobs,
            owner: format!("{}-{}", std::process::id(), uuid::Uuid::new_v4().simple()),
            lease,
            data_dir,
            runners,
            running: Mutex::new(HashMap::new()),
            shutdown: AtomicBool::new(false),
            wake: (Mutex::new(0), Condvar::new()),
            events: tokio::sync::watch::channel(0).0,
            threads: Mutex::new(Vec::new()),
        })
    }

    pub fn has_runner(&self, kind: &str) -> bool {
        self.runners.contains_key(kind)
    }

    pub fn kinds(&self) -> Vec<String> {
        self.runners.keys().cloned().collect()
    }

    /// Start `n` worker threads, and the thread that renews the leases of the jobs they run.
    pub fn start(self: &Arc<Self>, n: usize) {
        let mut threads = self.threads.lock().unwrap_or_else(|p| p.into_inner());
        if n > 0 {
            let q = Arc::clone(self);
            let h = std::thread::Builder::new()
                .name("heatcorr-job-leases".into())
                .spawn(move || q.lease_loop())
                .expect("spawn the lease thread");
            threads.push(h);
        }
        for i in 0..n {
            let q = Arc::clone(self);
            let h = std::thread::Builder::new()
                .name(format!("heatcorr-job-{i}"))
                .spawn(move || q.worker_loop())
                .expect("spawn job worker");
            threads.push(h);
        }
    }

    /// Receiver that changes whenever any job changes (progress, status).
    pub fn subscribe(&self) -> tokio::sync::watch::Receiver<u64> {
        self.events.subscribe()
    }

    fn notify_change(&self) {
        self.events.send_modify(|v| *v += 1);
    }

    /// Wake idle workers (a job was enqueued).
    pub fn notify_enqueued(&self) {
        let (m, c) = &self.wake;
        *m.lock().unwrap_or_else(|p| p.into_inner()) += 1;
        c.notify_all();
        self.notify_change();
    }

    /// How many jobs this server runs now (the store counts those of every server).
    pub fn running_here(&self) -> usize {
        self.running.lock().unwrap_or_else(|p| p.into_inner()).len()
    }

    /// Stop a running job at the user's request (the store already has `cancel_requested`).
    pub fn signal_cancel(&self, id: &str) {
        if let Some(r) = self
            .running
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(id)
        {
            r.user_cancel.store(true, Ordering::SeqCst);
            r.stop.store(true, Ordering::SeqCst);
        }
        self.notify_change();
    }

    /// Stop accepting work, ask running jobs to checkpoint and stop, and wait for the workers.
    pub fn shutdown(&self) {
        self.shutdown.store(true, Ordering::SeqCst);
        for r in self
            .running
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .values()
        {
            r.stop.store(true, Ordering::SeqCst);
        }
        self.wake.1.notify_all();
        let threads: Vec<_> =
            std::mem::take(&mut *self.threads.lock().unwrap_or_else(|p| p.into_inner()));
        for t in threads {
            let _ = t.join();
        }
        self.notify_change();
    }

    fn lease_ms(&self) -> i64 {
        self.lease.as_millis().min(i64::MAX as u128) as i64
    }

    /// Renew the lease of every job this server runs, three times a lease: a job whose lease was
    /// lost (another server took it after this one stalled) is stopped, and one cancelled through
    /// another server is cancelled here.
    fn lease_loop(&self) {
        let every = self.lease / 3;
        let mut last = Instant::now();
        while !self.shutdown.load(Ordering::SeqCst) {
            std::thread::sleep(Duration::from_millis(50).min(every));
            if last.elapsed() < every {
                continue;
            }
            last = Instant::now();
            let held: Vec<(String, i64)> = self
                .running
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .iter()
                .map(|(id, r)| (id.clone(), r.fence))
                .collect();
            for (id, fence) in held {
                let lease = self.store.renew_lease(&id, fence, self.lease_ms());
                let running = self.running.lock().unwrap_or_else(|p| p.into_inner());
                let Some(r) = running.get(&id).filter(|r| r.fence == fence) else {
                    continue;
                };
                match lease {
                    Ok(Lease::Held {
                        cancel_requested: true,
                    }) => {
                        r.user_cancel.store(true, Ordering::SeqCst);
                        r.stop.store(true, Ordering::SeqCst);
                    }
                    Ok(Lease::Held { .. }) => {}
                    Ok(Lease::Lost) => {
                        tracing::warn!(job_id = %id, "the job's lease was lost (another server runs it now); stopping it here");
                        r.stop.store(true, Ordering::SeqCst);
                    }
                    Err(e) => {
                        tracing::warn!(job_id = %id, error = %e, "renewing the job's lease failed")
                    }
                }
            }
        }
    }

    fn worker_loop(&self) {
        let kinds: Vec<String> = self.kinds();
        let kinds: Vec<&str> = kinds.iter().map(|s| s.as_str()).collect();
        while !self.shutdown.load(Ordering::SeqCst) {
            let seen = *self.wake.0.lock().unwrap_or_else(|p| p.into_inner());
            match self.store.claim_job(&kinds, &self.owner, self.lease_ms()) {
                // a job cancelled while its server was gone ends here, unrun
                Ok(Some(job)) if job.cancel_requested => {
                    if let Err(e) = self.store.finish_job(
                        &job.id,
                        job.fence,
                        JobStatus::Cancelled,
                        None,
                        None,
                        None,
                    ) {
                        tracing::error!(error = %e, "recording the cancel failed");
                    }
                    self.notify_change();
                }
                Ok(Some(job)) => self.run_one(job),
                Ok(None) => {
                    let (m, c) = &self.wake;
                    let g = m.lock().unwrap_or_else(|p| p.into_inner());
                    if *g == seen && !self.shutdown.load(Ordering::SeqCst) {
                        let _ = c.wait_timeout(g, Duration::from_millis(500));
                    }
                }
                Err(e) => {
                    tracing::error!(error = %e, "claiming a job failed");
                    std::thread::sleep(Duration::from_millis(500));
                }
            }
        }
    }

    fn run_one(&self, job: JobRow) {
        let span = tracing::info_span!("job", job_id = %job.id, kind = %job.kind);
        let _enter = span.enter();
        tracing::info!(
            attempt = job.attempts,
            from_iteration = job.iteration,
            "job started"
        );
        let stop = Arc::new(AtomicBool::new(
            job.cancel_requested || self.shutdown.load(Ordering::SeqCst),
        ));
        let user_cancel = Arc::new(AtomicBool::new(job.cancel_requested));
        self.running
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(
                job.id.clone(),
                RunningJob {
                    stop: stop.clone(),
                    user_cancel: user_cancel.clone(),
                    fence: job.fence,
                },
            );
        self.notify_change();

        let checkpoint_dir = self.data_dir.join("checkpoints").join(&job.id);
        let history = Mutex::new(match &job.loss_history {
            Value::Array(a) => a.clone(),
            _ => Vec::new(),
        });
        // the whole history is written at most every FULL_HISTORY_EVERY (and at checkpoints and the
        // end); every progress row carries the bounded summary
        let last_full = Mutex::new(Instant::now());
        let record_progress = |p: &Progress, h: &[Value], full: bool| {
            let whole = full.then(|| Value::Array(h.to_vec()));
            let update = ProgressUpdate {
                iteration: p.iteration as i64,
                t: p.t,
                loss_history: whole.as_ref(),
                loss_summary: &loss_summary(h),
                iterations_per_second: p.iterations_per_second,
                eta_seconds: p.eta_seconds,
                checkpoint: p.checkpoint.as_deref(),
            };
            if let Err(e) = self.store.update_progress(&job.id, job.fence, &update) {
                tracing::error!(error = %e, "recording progress failed");
            }
        };
        let last_write = Mutex::new(Instant::now() - Duration::from_secs(10));
        let last_progress: Mutex<Option<Progress>> = Mutex::new(None);
        let progress = |p: Progress| {
            *last_progress.lock().unwrap_or_else(|e| e.into_inner()) = Some(p.clone());
            let mut h = history.lock().unwrap_or_else(|e| e.into_inner());
            // A job resumed from a checkpoint repeats the iterations after it: rewind the history.
            while h
                .last()
                .and_then(|e| e[0].as_u64())
                .is_some_and(|last| last >= p.iteration)
            {
                h.pop();
            }
            if let Some(l) = p.loss.filter(|l| l.is_finite()) {
                h.push(json!([p.iteration, l]));
            }
            if let Some(ips) = p.iterations_per_second {
                metrics::gauge!("heatcorr_training_iterations_per_second").set(ips);
            }
            let mut lw = last_write.lock().unwrap_or_else(|e| e.into_inner());
            // Throttle row writes to 5 per second, except checkpoints (always recorded).
            if p.checkpoint.is_some() || lw.elapsed() >= Duration::from_millis(200) {
                *lw = Instant::now();
                let mut lf = last_full.lock().unwrap_or_else(|e| e.into_inner());
                let full = p.checkpoint.is_some() || lf.elapsed() >= FULL_HISTORY_EVERY;
                if full {
                    *lf = Instant::now();
                }
                record_progress(&p, &h, full);
                self.notify_change();
            }
        };
        let result = match self.runners.get(&job.kind) {
            None => Err(format!(
                "no runner for job kind '{}' in this build",
                job.kind
            )),
            Some(runner) => {
                if let Err(e) = std::fs::create_dir_all(&checkpoint_dir) {
                    Err(format!("cannot create checkpoint directory: {e}"))
                } else {
                    let ctx = JobContext {
                        job: &job,
                        cancel: &stop,
                        checkpoint_dir: checkpoint_dir.clone(),
                        blobs: self.blobs.clone(),
                        lease: self.lease,
                        progress: &progress,
                    };
                    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        runner.run(&ctx)
                    })) {
                        Ok(r) => r,
                        Err(_) => Err("internal error: the job panicked".to_string()),
                    }
                }
            }
        };
        self.running
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .remove(&job.id);
        // Progress rows are throttled: record the last progress the job reported before its end state.
        if let Some(p) = last_progress
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .take()
        {
            record_progress(&p, &history.lock().unwrap_or_else(|e| e.into_inner()), true);
        }
        self.record_outcome(&job, result, user_cancel.load(Ordering::SeqCst));
        self.notify_change();
    }

    /// The job's end state from its runner's result, written under the run's fencing token: a
    /// server that lost the job writes nothing.
    fn record_outcome(&self, job: &JobRow, result: Result<Outcome, String>, user_cancelled: bool) {
        let ends = !matches!(result, Ok(Outcome::Stopped)) || user_cancelled;
        let write = match result {
            Ok(Outcome::Succeeded { model, result }) => {
                tracing::info!(model = ?model, "job succeeded");
                self.store.finish_job(
                    &job.id,
                    job.fence,
                    JobStatus::Succeeded,
                    model.as_deref(),
                    result.as_ref(),
                    None,
                )
            }
            Ok(Outcome::Stopped) if user_cancelled => {
                tracing::info!("job cancelled");
                self.store
                    .finish_job(&job.id, job.fence, JobStatus::Cancelled, None, None, None)
            }
            Ok(Outcome::Stopped) => {
                let requeued = self.store.requeue_job(&job.id, job.fence);
                match &requeued {
                    Ok(true) => tracing::info!("job interrupted by shutdown; requeued"),
                    Ok(false) => tracing::info!("job stopped: its lease went to another server"),
                    Err(_) => {}
                }
                requeued
            }
            Err(e) => {
                tracing::warn!(error = %e, "job failed");
                self.store
                    .finish_job(&job.id, job.fence, JobStatus::Failed, None, None, Some(&e))
            }
        };
        match write {
            // an ended job is never resumed: its checkpoints (here and in a shared store) go
            Ok(true) if ends => self.remove_checkpoints(&job.id),
            Ok(_) => {}
            Err(e) => tracing::error!(error = %e, "recording the job result failed"),
        }
    }

    /// Remove an ended job's checkpoints: this server's local copy and the shared store's.
    fn remove_checkpoints(&self, id: &str) {
        let local = self.data_dir.join("checkpoints").join(id);
        if let Err(e) = std::fs::remove_dir_all(&local) {
            if e.kind() != std::io::ErrorKind::NotFound {
                tracing::warn!(error = %e, "removing the job's local checkpoints failed");
            }
        }
        if let Err(e) = self
            .blobs
            .delete_prefix(&super::blobs::keys::checkpoints(id))
        {
            tracing::warn!(error = %e, "removing the job's checkpoints from the store failed");
        }
    }
}

/// How often a running job's whole loss history is written to its row (besides checkpoints and the end).
const FULL_HISTORY_EVERY: Duration = Duration::from_secs(5);
/// The last values a [`loss_summary`] keeps.
pub const SUMMARY_RECENT: usize = 100;
/// The most points of a [`loss_summary`]'s downsampled curve.
pub const SUMMARY_POINTS: usize = 200;

/// A bounded summary of a loss history (`[[iteration, loss], ...]`): `points` (its length), `recent`
/// (the last [`SUMMARY_RECENT`] entries) and `downsampled` (at most [`SUMMARY_POINTS`] entries evenly
/// spaced over the whole run, the first and the last included). Its size does not grow with the run.
pub fn loss_summary(h: &[Value]) -> Value {
    let n = h.len();
    let downsampled: Vec<Value> = if n <= SUMMARY_POINTS {
        h.to_vec()
    } else {
        // index i * (n - 1) / (SUMMARY_POINTS - 1): strictly increasing, 0 first and n - 1 last
        (0..SUMMARY_POINTS)
            .map(|i| h[i * (n - 1) / (SUMMARY_POINTS - 1)].clone())
            .collect()
    };
    json!({
        "points": n,
        "recent": h[n.saturating_sub(SUMMARY_RECENT)..],
        "downsampled": downsampled,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A runner that counts to `spec.iterations`, checkpointing every 10 iterations into the checkpoint
    /// directory and resuming from the last checkpoint: it exercises the queue's claim, progress, cancel,
    /// shutdown and resume paths without training anything.
    struct Counting {
        executed: Arc<std::sync::atomic::AtomicU64>,
    }
    impl JobRunner for Counting {
        fn run(&self, ctx: &JobContext) -> Result<Outcome, String> {
            let n = ctx.job.spec["iterations"].as_u64().ok_or("no iterations")?;
            if ctx.job.spec["fail"].as_bool() == Some(true) {
                return Err("asked to fail".into());
            }
            let ck = ctx.checkpoint_dir.join("ckpt");
            let mut i: u64 = std::fs::read_to_string(&ck)
                .ok()
                .and_then(|s| s.trim().parse().ok())
                .unwrap_or(0);
            while i < n {
                if ctx.cancel.load(Ordering::SeqCst) {
                    crate::fsutil::write_atomic(&ck, i.to_string().as_bytes())
                        .map_err(|e| e.to_string())?;
                    return Ok(Outcome::Stopped);
                }
                std::thread::sleep(Duration::from_millis(3));
                i += 1;
                self.executed.fetch_add(1, Ordering::SeqCst);
                let checkpoint = if i.is_multiple_of(10) {
                    crate::fsutil::write_atomic(&ck, i.to_string().as_bytes())
                        .map_err(|e| e.to_string())?;
                    Some(format!("checkpoints/{}/ckpt", ctx.job.id))
                } else {
                    None
                };
                (ctx.progress)(Progress {
                    iteration: i,
                    loss: Some(1.0 / i as f64),
                    checkpoint,
                    ..Default::default()
                });
            }
            Ok(Outcome::Succeeded {
                model: Some(format!("model-of-{}", ctx.job.id)),
                result: None,
            })
        }
    }

    fn wait_for(store: &Store, id: &str, pred: impl Fn(&JobRow) -> bool) -> JobRow {
        let start = Instant::now();
        loop {
            let j = store.get_job(id).unwrap().unwrap();
            if pred(&j) {
                return j;
            }
            assert!(
                start.elapsed() < Duration::from_secs(20),
                "timed out waiting on job {id}: {j:?}"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn queue(
        dir: &std::path::Path,
        executed: &Arc<std::sync::atomic::AtomicU64>,
    ) -> (Arc<Store>, Arc<Queue>) {
        let store: Arc<Store> =
            Arc::new(crate::service::store::SqliteStore::open(&dir.join("db.sqlite3")).unwrap());
        store.recover_jobs().unwrap();
        let mut runners: HashMap<String, Arc<dyn JobRunner>> = HashMap::new();
        runners.insert(
            "count".into(),
            Arc::new(Counting {
                executed: executed.clone(),
            }),
        );
        let blobs = Arc::new(crate::service::blobs::DataDirBlobs::new(dir));
        let q = Queue::new(
            store.clone(),
            blobs,
            dir.to_path_buf(),
            runners,
            Duration::from_secs(30),
        );
        q.start(2);
        (store, q)
    }

    #[test]
    fn jobs_run_cancel_fail_and_resume_after_shutdown() {
        let dir = std::env::temp_dir().join(format!("heatcorr-queue-{}", uuid::Uuid::new_v4()));
        std::fs::create_dir_all(&dir).unwrap();
        let executed = Arc::new(std::sync::atomic::AtomicU64::new(0));
        let (store, q) = queue(&dir, &executed);

        store
            .enqueue_job("ok", "count", &json!({"iterations": 20}), 20, 10)
            .unwrap()
            .unwrap();
        store
            .enqueue_job(
                "bad",
                "count",
                &json!({"iterations": 5, "fail": true}),
                5,
                10,
            )
            .unwrap()
            .unwrap();
        q.notify_enqueued();
        let ok = wait_for(&*store, "ok", |j| j.status == JobStatus::Succeeded);
        assert_eq!(ok.model.as_deref(), Some("model-of-ok"));
        assert_eq!(ok.iteration, 20);
        assert!(!ok.loss_history.as_array().unwrap().is_empty());
        let bad = wait_for(&*store, "bad", |j| j.status == JobStatus::Failed);
        assert_eq!(bad.error.as_deref(), Some("asked to fail"));

        // cancel a running job
        store
            .enqueue_job("c", "count", &json!({"iterations": 100000}), 100000, 10)
            .unwrap()
            .unwrap();
        q.notify_enqueued();
        wait_for(&*store, "c", |j| {
            j.status == JobStatus::Running && j.iteration > 0
        });
        store.request_cancel("c").unwrap();
        q.signal_cancel("c");
        let c = wait_for(&*store, "c", |j| j.status == JobStatus::Cancelled);
        assert!(c.iteration < 100000);

        // shutdown mid-run: the job goes back to the queue with its checkpoint, then resumes
        store
            .enqueue_job("long", "count", &json!({"iterations": 400}), 400, 10)
            .unwrap()
            .unwrap();
        q.notify_enqueued();
        wait_for(&*store, "long", |j| {
            j.checkpoint.is_some() && j.iteration >= 30
        });
        q.shutdown();
        let parked = store.get_job("long").unwrap().unwrap();
        assert_eq!(parked.status, JobStatus::Queued);
        drop(q);
        drop(store);
        let before = executed.load(Ordering::SeqCst);
        let (store, q) = queue(&dir, &executed);
        let done = wait_for(&*store, "long", |j| j.status == JobStatus::Succeeded);
        assert_eq!(done.attempts, 2);
        let second_run = executed.load(Ordering::SeqCst) - before;
        assert!(
            second_run < 400 - 20,
            "resumed from the checkpoint, ran {second_run} iterations again"
        );
        assert_eq!(
            store.get_job("c").unwrap().unwrap().status,
            JobStatus::Cancelled,
            "cancelled stays cancelled"
        );
        q.shutdown();
        std::fs::remove_dir_all(dir).ok();
    }
}
