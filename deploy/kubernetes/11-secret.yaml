# Credentials. The values here are placeholders: replace every REPLACE_ME before applying, or create
# the Secret from your secret store instead (same name, same keys) and skip this file.
apiVersion: v1
kind: Secret
metadata:
  name: heatcorr-secrets
  namespace: heatcorr
  labels:
    app.kubernetes.io/name: heatcorr
type: Opaque
stringData:
  # The shared PostgreSQL database (metadata and the job queue); one connection per replica. Over
  # TLS, verified: append ?sslmode=verify-full (and &sslrootcert=PATH for a CA outside the image's
  # roots, mounted into the pod).
  HEATCORR_DATABASE_URL: "postgres://heatcorr:REPLACE_ME@postgres.example.internal:5432/heatcorr"
  # Object store credentials, allowed to read, write, list and delete under HEATCORR_OBJECT_STORE.
  AWS_ACCESS_KEY_ID: "REPLACE_ME"
  AWS_SECRET_ACCESS_KEY: "REPLACE_ME"
  # Admin bearer tokens, comma-separated; with any set, every route but /healthz and /readyz needs one.
  HEATCORR_API_TOKENS: "REPLACE_ME_admin_token"
  # A token that reads /metrics only (for Prometheus).
  HEATCORR_METRICS_TOKEN: "REPLACE_ME_metrics_token"
