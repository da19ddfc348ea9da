# heatcorr scaled out on one machine: three replicas sharing one PostgreSQL database and one bucket on
# MinIO, behind nginx on 127.0.0.1:8080. For trying it, not for production: the passwords are fixed
# and the data lives in local volumes.
#
#   docker compose -f deploy/compose.yaml up --build
#
name: heatcorr

x-heatcorr: &heatcorr
  build:
    # the repository root
    context: ..
    dockerfile: Dockerfile
    args:
      # the image's build stage would run the whole test suite first; that is CI's job
      RUN_TESTS: "false"
  image: heatcorr:local
  environment:
    HEATCORR_DATABASE_URL: postgres://heatcorr:heatcorr@postgres:5432/heatcorr
    HEATCORR_OBJECT_STORE: s3://heatcorr/compose
    AWS_ENDPOINT_URL: http://minio:9000
    AWS_ALLOW_HTTP: "true"
    AWS_REGION: us-east-1
    AWS_ACCESS_KEY_ID: heatcorr
    AWS_SECRET_ACCESS_KEY: heatcorr-minio
    HEATCORR_ADDR: 0.0.0.0:8080
    HEATCORR_SHUTDOWN_GRACE_S: "30"
  # the data directory is the image's volume (an anonymous one per replica): scratch files and caches
  read_only: true
  tmpfs:
    - /tmp
  user: "10001:10001"
  cap_drop: [ALL]
  security_opt:
    - no-new-privileges:true
  expose:
    - "8080"
  # HEATCORR_SHUTDOWN_GRACE_S for requests in flight, then time for jobs to checkpoint
  stop_grace_period: 45s
  healthcheck:
    # GET /readyz inside the container: the database, the bucket and a model are there
    test: ["CMD", "heatcorr", "healthcheck"]
    interval: 5s
    timeout: 5s
    retries: 3
    start_period: 60s
  depends_on:
    postgres:
      condition: service_healthy
    minio-bucket:
      condition: service_completed_successfully
  restart: unless-stopped

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: heatcorr
      POSTGRES_PASSWORD: heatcorr
      POSTGRES_DB: heatcorr
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "heatcorr", "-d", "heatcorr"]
      interval: 2s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  # An S3-compatible object store. Pin a release tag instead of latest for repeatable runs.
  minio:
    image: minio/minio:latest
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: heatcorr
      MINIO_ROOT_PASSWORD: heatcorr-minio
    volumes:
      - minio-data:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 2s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  # Creates the bucket once, then exits; the replicas wait for it.
  minio-bucket:
    image: minio/mc:latest
    depends_on:
      minio:
        condition: service_healthy
    environment:
      # mc's alias "local": the MinIO service with its root credentials
      MC_HOST_local: http://heatcorr:heatcorr-minio@minio:9000
    command: ["mb", "--ignore-existing", "local/heatcorr"]
    restart: "no"

  heatcorr-1:
    <<: *heatcorr
  heatcorr-2:
    <<: *heatcorr
  heatcorr-3:
    <<: *heatcorr

  # Round-robin over the three replicas (deploy/nginx.conf), the one published port.
  lb:
    image: nginx:1.27
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "127.0.0.1:8080:8080"
    depends_on:
      heatcorr-1:
        condition: service_healthy
      heatcorr-2:
        condition: service_healthy
      heatcorr-3:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:8080/readyz"]
      interval: 5s
      timeout: 5s
      retries: 3
    restart: unless-stopped

volumes:
  postgres-data:
  minio-data:
