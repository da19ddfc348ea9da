//! Every byte the service keeps beside its records: uploads, preprocessed shapes, correspondence
//! results, model directories and training checkpoints, each under a key ([`keys`]). One interface,
//! two implementations: the data directory (the default; each write atomic and durable) and an
//! S3-compatible object store (`HEATCORR_OBJECT_STORE=s3://bucket/prefix`, through the object_store
//! crate), which several replicas share. The interface is blocking: its callers are the blocking
//! pool, job threads and short handler steps, as for the metadata store.

use futures_util::TryStreamExt;
use object_store::{path::Path as ObjectPath, ObjectStore, ObjectStoreExt, PutPayload};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// Where each kind of object lives.
pub mod keys {
    pub fn upload(mesh: &str) -> String {
        format!("uploads/{mesh}")
    }
    pub fn shape(mesh: &str) -> String {
        format!("shapes/{mesh}.shape")
    }
    pub fn correspondence(id: &str) -> String {
        format!("correspondences/{id}.json")
    }
    pub fn checkpoint(job: &str) -> String {
        format!("checkpoints/{job}/trainer.ckpt")
    }
    /// The directory of a job's checkpoints in a shared store.
    pub fn checkpoints(job: &str) -> String {
        format!("checkpoints/{job}")
    }
    /// The checkpoint of run `fence` of a job in a shared store (each run writes its own, so a
    /// server that lost the job never writes over the run that took it over).
    pub fn fenced_checkpoint(job: &str, fence: i64) -> String {
        format!("checkpoints/{job}/trainer.{fence}.ckpt")
    }
    pub fn model(id: &str) -> String {
        format!("models/{id}")
    }
}

#[derive(Debug, thiserror::Error)]
pub enum BlobError {
    #[error("{key}: {source}")]
    Io { key: String, source: std::io::Error },
    #[error("the object store: {0}")]
    Object(String),
    #[error("'{0}' is not a key of this store")]
    BadKey(String),
    #[error("{0} already exists")]
    Exists(String),
}

impl BlobError {
    fn io(key: &str, source: std::io::Error) -> BlobError {
        BlobError::Io {
            key: key.to_string(),
            source,
        }
    }
}

/// The service's bytes. Keys are relative paths made by [`keys`] from validated ids.
pub trait BlobStore: Send + Sync {
    /// The bytes under `key`; `None` when there are none.
    fn get(&self, key: &str) -> Result<Option<Vec<u8>>, BlobError>;
    /// Store `bytes` under `key`, replacing what was there; a reader sees the old bytes or the new,
    /// never a part.
    fn put(&self, key: &str, bytes: &[u8]) -> Result<(), BlobError>;
    /// Remove `key` (nothing to do when it is absent).
    fn delete(&self, key: &str) -> Result<(), BlobError>;
    /// Remove everything under the directory `prefix`.
    fn delete_prefix(&self, prefix: &str) -> Result<(), BlobError>;
    /// The keys under the directory `prefix`, relative to it (none when there is no such directory).
    fn list(&self, prefix: &str) -> Result<Vec<String>, BlobError>;
    /// Where a directory published by one writer goes: the data directory publishes by one rename
    /// that fails when the name is taken, so `base` itself; an object store has no such rename, so a
    /// name of the writer's own (`base.unique`), and the record inserted once says which is the one.
    fn fresh_prefix(&self, base: &str, unique: &str) -> String;
    /// Publish the finished local directory `staging` (consumed) under `prefix`; refused
    /// ([`BlobError::Exists`]) when the data directory already has it.
    fn publish_dir(&self, staging: &Path, prefix: &str) -> Result<(), BlobError>;
    /// The directory under `prefix` as a local directory to read (a model's files): the data
    /// directory's own, or a copy fetched once per `generation` into the local cache.
    fn local_dir(&self, prefix: &str, generation: &str) -> Result<PathBuf, BlobError>;
    /// The local file that holds `key`, where the store is the data directory itself.
    fn local_path(&self, key: &str) -> Option<PathBuf>;
    /// Whether the store can be reached now (for `/readyz`).
    fn ping(&self) -> Result<(), BlobError>;
    /// What it is, for logs (no credentials).
    fn describe(&self) -> String;
}

pub type Blobs = dyn BlobStore;

/// A key or prefix made of plain relative parts (no `..`, no empty or hidden parts).
fn check_key(key: &str) -> Result<(), BlobError> {
    let ok = !key.is_empty()
        && key
            .split('/')
            .all(|p| !p.is_empty() && !p.starts_with('.') && !p.contains('\\'));
    if ok {
        Ok(())
    } else {
        Err(BlobError::BadKey(key.to_string()))
    }
}

/// Open the configured store: the object store at `url` (`s3://bucket/prefix`), else the data
/// directory; `scratch` holds an object store's local copies of model directories.
pub fn open(url: Option<&str>, data_dir: &Path) -> Result<Arc<Blobs>, BlobError> {
    match url {
        None => Ok(Arc::new(DataDirBlobs::new(data_dir))),
        Some(u) => Ok(Arc::new(ObjectBlobs::s3(u, &data_dir.join("cache"))?)),
    }
}

/// The data directory: each key a file under it, written atomically and fsynced.
pub struct DataDirBlobs {
    root: PathBuf,
}

impl DataDirBlobs {
    pub fn new(root: &Path) -> DataDirBlobs {
        DataDirBlobs {
            root: root.to_path_buf(),
        }
    }
    fn path(&self, key: &str) -> Result<PathBuf, BlobError> {
        check_key(key)?;
        Ok(self.root.join(key))
    }
}

/// The files under `dir`, each as its path relative to `dir` (`/`-separated) and its own path,
/// sorted.
fn files_under(dir: &Path) -> std::io::Result<Vec<(String, PathBuf)>> {
    fn walk(dir: &Path, rel: &str, out: &mut Vec<(String, PathBuf)>) -> std::io::Result<()> {
        for e in std::fs::read_dir(dir)? {
            let e = e?;
            let name = e.file_name().to_string_lossy().into_owned();
            let r = if rel.is_empty() {
                name
            } else {
                format!("{rel}/{name}")
            };
            if e.file_type()?.is_dir() {
                walk(&e.path(), &r, out)?;
            } else {
                out.push((r, e.path()));
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    walk(dir, "", &mut out)?;
    out.sort();
    Ok(out)
}

fn absent_ok(r: std::io::Result<()>) -> std::io::Result<()> {
    match r {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        other => other,
    }
}

impl BlobStore for DataDirBlobs {
    fn get(&self, key: &str) -> Result<Option<Vec<u8>>, BlobError> {
        match std::fs::read(self.path(key)?) {
            Ok(b) => Ok(Some(b)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(BlobError::io(key, e)),
        }
    }
    fn put(&self, key: &str, bytes: &[u8]) -> Result<(), BlobError> {
        let p = self.path(key)?;
        if let Some(d) = p.parent() {
            std::fs::create_dir_all(d).map_err(|e| BlobError::io(key, e))?;
        }
        crate::fsutil::write_atomic(&p, bytes).map_err(|e| BlobError::io(key, e))
    }
    fn delete(&self, key: &str) -> Result<(), BlobError> {
        absent_ok(std::fs::remove_file(self.path(key)?)).map_err(|e| BlobError::io(key, e))
    }
    fn delete_prefix(&self, prefix: &str) -> Result<(), BlobError> {
        absent_ok(std::fs::remove_dir_all(self.path(prefix)?)).map_err(|e| BlobError::io(prefix, e))
    }
    fn list(&self, prefix: &str) -> Result<Vec<String>, BlobError> {
        match files_under(&self.path(prefix)?) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Vec::new()),
            Err(e) => Err(BlobError::io(prefix, e)),
            Ok(files) => Ok(files.into_iter().map(|(rel, _)| rel).collect()),
        }
    }
    fn fresh_prefix(&self, base: &str, _unique: &str) -> String {
        base.to_string()
    }
    fn publish_dir(&self, staging: &Path, prefix: &str) -> Result<(), BlobError> {
        crate::fsutil::publish_dir(staging, &self.path(prefix)?).map_err(|e| {
            if e.kind() == std::io::ErrorKind::AlreadyExists {
                BlobError::Exists(prefix.to_string())
            } else {
                BlobError::io(prefix, e)
            }
        })
    }
    fn local_dir(&self, prefix: &str, _generation: &str) -> Result<PathBuf, BlobError> {
        let p = self.path(prefix)?;
        if p.is_dir() {
            Ok(p)
        } else {
            Err(BlobError::io(
                prefix,
                std::io::Error::new(std::io::ErrorKind::NotFound, "no such directory"),
            ))
        }
    }
    fn local_path(&self, key: &str) -> Option<PathBuf> {
        self.path(key).ok()
    }
    fn ping(&self) -> Result<(), BlobError> {
        std::fs::metadata(&self.root)
            .map(|_| ())
            .map_err(|e| BlobError::io("the data directory", e))
    }
    fn describe(&self) -> String {
        format!("the data directory {}", self.root.display())
    }
}

/// An object store (S3-compatible in service, any `object_store` backend in tests): each key an
/// object under `prefix`. Calls run on a small runtime of its own, so they can be made from any
/// thread, a tokio worker's included.
pub struct ObjectBlobs {
    store: Arc<dyn ObjectStore>,
    prefix: String,
    what: String,
    cache: PathBuf,
    runtime: Option<tokio::runtime::Runtime>,
}

/// How long a reachability check waits.
const PING_TIMEOUT: Duration = Duration::from_secs(5);

impl ObjectBlobs {
    /// The S3 bucket and prefix of `url` (`s3://bucket/prefix`), with endpoint, region and
    /// credentials from the `AWS_*` environment (`AWS_ENDPOINT_URL`, `AWS_ACCESS_KEY_ID`,
    /// `AWS_SECRET_ACCESS_KEY`, `AWS_REGION`); path-style requests, and plain HTTP when the
    /// endpoint says `http://`.
    pub fn s3(url: &str, cache: &Path) -> Result<ObjectBlobs, BlobError> {
        let rest = url.strip_prefix("s3://").ok_or_else(|| {
            BlobError::Object(format!(
                "the object store must be given as s3://bucket/prefix, not '{url}'"
            ))
        })?;
        let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
        if bucket.is_empty() {
            return Err(BlobError::Object(format!("'{url}' names no bucket")));
        }
        let mut b = object_store::aws::AmazonS3Builder::from_env()
            .with_bucket_name(bucket)
            .with_virtual_hosted_style_request(false)
            .with_retry(object_store::RetryConfig {
                max_retries: 3,
                retry_timeout: Duration::from_secs(20),
                ..Default::default()
            })
            .with_client_options(
                object_store::ClientOptions::new()
                    .with_connect_timeout(Duration::from_secs(5))
                    .with_timeout(Duration::from_secs(120)),
            );
        let endpoint = std::env::var("AWS_ENDPOINT_URL").unwrap_or_default();
        if endpoint.starts_with("http://") {
            b = b.with_allow_http(true);
        }
        if std::env::var_os("AWS_REGION").is_none()
            && std::env::var_os("AWS_DEFAULT_REGION").is_none()
        {
            b = b.with_region("us-east-1");
        }
        let store = b.build().map_err(|e| BlobError::Object(e.to_string()))?;
        let what = if endpoint.is_empty() {
            format!("s3://{bucket}/{prefix}")
        } else {
            format!("s3://{bucket}/{prefix} at {endpoint}")
        };
        ObjectBlobs::new(Arc::new(store), prefix, &what, cache)
    }

    /// Any object store, keys under `prefix` (empty: the root), model copies under `cache`.
    pub fn new(
        store: Arc<dyn ObjectStore>,
        prefix: &str,
        what: &str,
        cache: &Path,
    ) -> Result<ObjectBlobs, BlobError> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("heatcorr-objects")
            .enable_all()
            .build()
            .map_err(|e| BlobError::Object(format!("starting its runtime: {e}")))?;
        Ok(ObjectBlobs {
            store,
            prefix: prefix.trim_matches('/').to_string(),
            what: what.to_string(),
            cache: cache.to_path_buf(),
            runtime: Some(runtime),
        })
    }

    fn location(&self, key: &str) -> Result<ObjectPath, BlobError> {
        check_key(key)?;
        Ok(if self.prefix.is_empty() {
            ObjectPath::from(key)
        } else {
            ObjectPath::from(format!("{}/{key}", self.prefix))
        })
    }

    /// Run `f` to its end on the store's runtime and wait for it here.
    fn run<T: Send>(&self, f: impl std::future::Future<Output = T> + Send) -> T {
        let handle = self.runtime.as_ref().expect("runtime").handle();
        if tokio::runtime::Handle::try_current().is_ok() {
            // inside another runtime a thread may not block on a future: wait on a thread beside it
            std::thread::scope(|s| match s.spawn(|| handle.block_on(f)).join() {
                Ok(v) => v,
                Err(p) => std::panic::resume_unwind(p),
            })
        } else {
            handle.block_on(f)
        }
    }

    /// The objects under `prefix`, as keys relative to it.
    fn objects(&self, prefix: &str) -> Result<Vec<(String, ObjectPath)>, BlobError> {
        let base = self.location(prefix)?;
        let metas: Vec<object_store::ObjectMeta> = self
            .run(self.store.list(Some(&base)).try_collect())
            .map_err(object_error)?;
        let depth = base.parts().count();
        Ok(metas
            .into_iter()
            .map(|m| {
                let rel: Vec<String> = m
                    .location
                    .parts()
                    .skip(depth)
                    .map(|p| p.as_ref().to_string())
                    .collect();
                (rel.join("/"), m.location)
            })
            .collect())
    }

    /// The local directory that holds the copy of `prefix` at `generation`.
    fn cached_dir(&self, prefix: &str, generation: &str) -> PathBuf {
        let clean = |s: &str| -> String {
            s.chars()
                .map(|c| {
                    if c.is_ascii_alphanumeric() || c == '-' || c == '.' {
                        c
                    } else {
                        '_'
                    }
                })
                .collect()
        };
        self.cache
            .join(format!("{}@{}", clean(prefix), clean(generation)))
    }
}

impl Drop for ObjectBlobs {
    fn drop(&mut self) {
        // dropping a runtime blocks, which a runtime worker may not do
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_background();
        }
    }
}

fn object_error(e: object_store::Error) -> BlobError {
    BlobError::Object(e.to_string())
}

impl BlobStore for ObjectBlobs {
    fn get(&self, key: &str) -> Result<Option<Vec<u8>>, BlobError> {
        let loc = self.location(key)?;
        let store = &self.store;
        self.run(async move {
            match store.get(&loc).await {
                Ok(r) => r.bytes().await.map(|b| Some(b.to_vec())),
                Err(object_store::Error::NotFound { .. }) => Ok(None),
                Err(e) => Err(e),
            }
        })
        .map_err(object_error)
    }
    fn put(&self, key: &str, bytes: &[u8]) -> Result<(), BlobError> {
        let loc = self.location(key)?;
        let payload = PutPayload::from(bytes.to_vec());
        self.run(self.store.put(&loc, payload))
            .map(|_| ())
            .map_err(object_error)
    }
    fn delete(&self, key: &str) -> Result<(), BlobError> {
        let loc = self.location(key)?;
        match self.run(self.store.delete(&loc)) {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(object_error(e)),
        }
    }
    fn delete_prefix(&self, prefix: &str) -> Result<(), BlobError> {
        for (rel, _) in self.objects(prefix)? {
            self.delete(&format!("{prefix}/{rel}"))?;
        }
        // and this replica's local copies of it
        if let Ok(entries) = std::fs::read_dir(&self.cache) {
            let mine = self.cached_dir(prefix, "");
            let stem = mine.file_name().map(|n| n.to_string_lossy().into_owned());
            for e in entries.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                if stem.as_deref().is_some_and(|s| name.starts_with(s)) {
                    let _ = std::fs::remove_dir_all(e.path());
                }
            }
        }
        Ok(())
    }
    fn list(&self, prefix: &str) -> Result<Vec<String>, BlobError> {
        let mut keys: Vec<String> = self.objects(prefix)?.into_iter().map(|(k, _)| k).collect();
        keys.sort();
        Ok(keys)
    }
    fn fresh_prefix(&self, base: &str, unique: &str) -> String {
        format!("{base}.{unique}")
    }
    fn publish_dir(&self, staging: &Path, prefix: &str) -> Result<(), BlobError> {
        check_key(prefix)?;
        let all = files_under(staging).map_err(|e| BlobError::io(prefix, e))?;
        for (rel, path) in all {
            let bytes = std::fs::read(&path).map_err(|e| BlobError::io(&rel, e))?;
            self.put(&format!("{prefix}/{rel}"), &bytes)?;
        }
        let _ = std::fs::remove_dir_all(staging);
        Ok(())
    }
    fn local_dir(&self, prefix: &str, generation: &str) -> Result<PathBuf, BlobError> {
        let dir = self.cached_dir(prefix, generation);
        if dir.is_dir() {
            return Ok(dir);
        }
        let objects = self.objects(prefix)?;
        if objects.is_empty() {
            return Err(BlobError::io(
                prefix,
                std::io::Error::new(std::io::ErrorKind::NotFound, "no such directory"),
            ));
        }
        // fetched into a directory of its own, then renamed into place: a reader sees all or nothing
        let tmp = self
            .cache
            .join(format!(".fetch-{}", uuid::Uuid::new_v4().simple()));
        let fetch = || -> Result<(), BlobError> {
            for (rel, loc) in &objects {
                let bytes = self
                    .run(async { self.store.get(loc).await?.bytes().await })
                    .map_err(object_error)?;
                let p = tmp.join(rel);
                if let Some(d) = p.parent() {
                    std::fs::create_dir_all(d).map_err(|e| BlobError::io(rel, e))?;
                }
                std::fs::write(&p, &bytes).map_err(|e| BlobError::io(rel, e))?;
            }
            Ok(())
        };
        let done = fetch().and_then(|()| {
            match std::fs::rename(&tmp, &dir) {
                Ok(()) => Ok(()),
                // another thread fetched it first
                Err(_) if dir.is_dir() => Ok(()),
                Err(e) => Err(BlobError::io(prefix, e)),
            }
        });
        let _ = std::fs::remove_dir_all(&tmp);
        done.map(|()| dir)
    }
    fn local_path(&self, _key: &str) -> Option<PathBuf> {
        None
    }
    fn ping(&self) -> Result<(), BlobError> {
        let base = (!self.prefix.is_empty()).then(|| ObjectPath::from(self.prefix.as_str()));
        let store = &self.store;
        self.run(async move {
            tokio::time::timeout(PING_TIMEOUT, store.list_with_delimiter(base.as_ref())).await
        })
        .map_err(|_| BlobError::Object("no answer within 5 s".into()))?
        .map(|_| ())
        .map_err(object_error)
    }
    fn describe(&self) -> String {
        format!("the object store {}", self.what)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn contract(b: &Blobs, scratch: &Path) {
        assert_eq!(b.get("uploads/a").unwrap(), None);
        b.put("uploads/a", b"one").unwrap();
        b.put("uploads/a", b"two").unwrap();
        assert_eq!(b.get("uploads/a").unwrap().as_deref(), Some(&b"two"[..]));
        b.delete("uploads/a").unwrap();
        b.delete("uploads/a").unwrap();
        assert_eq!(b.get("uploads/a").unwrap(), None);
        for bad in ["", "../x", "a/../b", "/abs", "a//b", ".hidden"] {
            assert!(matches!(b.get(bad), Err(BlobError::BadKey(_))), "{bad}");
        }
        // a directory published, read back as a local directory, deleted
        let staging = scratch.join("staging");
        std::fs::create_dir_all(staging.join("sub")).unwrap();
        std::fs::write(staging.join("card.json"), b"{}").unwrap();
        std::fs::write(staging.join("sub/w.bin"), b"weights").unwrap();
        let prefix = b.fresh_prefix("models/m", "u1");
        b.publish_dir(&staging, &prefix).unwrap();
        let dir = b.local_dir(&prefix, "g1").unwrap();
        assert_eq!(std::fs::read(dir.join("card.json")).unwrap(), b"{}");
        assert_eq!(std::fs::read(dir.join("sub/w.bin")).unwrap(), b"weights");
        assert_eq!(
            b.get(&format!("{prefix}/sub/w.bin")).unwrap().as_deref(),
            Some(&b"weights"[..])
        );
        assert_eq!(b.list(&prefix).unwrap(), ["card.json", "sub/w.bin"]);
        b.delete_prefix(&prefix).unwrap();
        assert_eq!(b.get(&format!("{prefix}/card.json")).unwrap(), None);
        assert!(b.list(&prefix).unwrap().is_empty());
        assert!(b.local_dir(&prefix, "g2").is_err());
        b.ping().unwrap();
    }

    #[test]
    fn the_data_directory_keeps_the_contract() {
        let root = std::env::temp_dir().join(format!("heatcorr-blobs-{}", uuid::Uuid::new_v4()));
        std::fs::create_dir_all(&root).unwrap();
        let b = DataDirBlobs::new(&root);
        contract(&b, &root.join("scratch"));
        assert_eq!(
            b.local_path("shapes/x.shape"),
            Some(root.join("shapes/x.shape"))
        );
        // what is published is never replaced
        let s = root.join("s2");
        std::fs::create_dir_all(&s).unwrap();
        b.publish_dir(&s, "models/n").unwrap();
        std::fs::create_dir_all(&s).unwrap();
        assert!(matches!(
            b.publish_dir(&s, "models/n"),
            Err(BlobError::Exists(_))
        ));
        std::fs::remove_dir_all(root).ok();
    }

    #[test]
    fn an_object_store_keeps_the_contract_from_any_thread() {
        let root = std::env::temp_dir().join(format!("heatcorr-blobs-{}", uuid::Uuid::new_v4()));
        let b = ObjectBlobs::new(
            Arc::new(object_store::memory::InMemory::new()),
            "pre/fix",
            "memory",
            &root.join("cache"),
        )
        .unwrap();
        contract(&b, &root.join("scratch"));
        assert_eq!(b.local_path("shapes/x.shape"), None);
        assert_ne!(
            b.fresh_prefix("models/m", "u1"),
            b.fresh_prefix("models/m", "u2")
        );
        // from inside a tokio runtime (a handler's thread) as well
        let rt = tokio::runtime::Runtime::new().unwrap();
        rt.block_on(async {
            b.put("uploads/z", b"z").unwrap();
            assert_eq!(b.get("uploads/z").unwrap().as_deref(), Some(&b"z"[..]));
        });
        drop(rt);
        std::fs::remove_dir_all(root).ok();
    }
}
