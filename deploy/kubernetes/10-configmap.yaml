# Non-secret settings, read by every replica as environment variables (the Deployment's envFrom).
# Credentials are in 11-secret.yaml. Every HEATCORR_* name is an option of `heatcorr serve --help`.
apiVersion: v1
kind: ConfigMap
metadata:
  name: heatcorr-config
  namespace: heatcorr
  labels:
    app.kubernetes.io/name: heatcorr
data:
  # The shared bucket and key prefix for uploads, shapes, maps, checkpoints and models; replace
  # "heatcorr" with your bucket. Every replica must use the same one.
  HEATCORR_OBJECT_STORE: "s3://heatcorr/heatcorr"
  # The S3-compatible endpoint (MinIO, Ceph RGW, ...); remove it for AWS S3 itself.
  AWS_ENDPOINT_URL: "https://s3.example.internal"
  AWS_REGION: "us-east-1"
  # "true" only for a plain-http endpoint inside the cluster
  AWS_ALLOW_HTTP: "false"
  # Per-replica concurrency, sized to the Deployment's limits (2 CPU, 3Gi): a correspondence of two
  # ~7k-vertex meshes stays well under 1 GiB, preprocessing a 50k-vertex mesh takes ~0.5 GB, a
  # training job 1-2 GB. More throughput comes from more replicas (the HPA), not more workers.
  HEATCORR_MAX_CONCURRENT_MATCHES: "2"
  HEATCORR_PREPROCESS_WORKERS: "1"
  HEATCORR_JOB_WORKERS: "1"
  # Queued jobs over all replicas (the limit is checked in PostgreSQL); 429 beyond.
  HEATCORR_MAX_QUEUED_JOBS: "16"
  # A replica that dies hands its running training job to another after this long (the job resumes
  # from its last checkpoint in the bucket); the replica renews it three times in that time.
  HEATCORR_JOB_LEASE_S: "30"
  # Requests in flight get this long after SIGTERM; the Deployment's terminationGracePeriodSeconds
  # must cover it plus the preStop pause.
  HEATCORR_SHUTDOWN_GRACE_S: "30"
  RUST_LOG: "info"
