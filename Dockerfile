# syntax=docker/dockerfile:1
# heatcorr service image.
#
#   docker build -t heatcorr .
#   docker run --rm -p 8080:8080 -v heatcorr-data:/var/lib/heatcorr heatcorr
#
# Build arguments:
#   RUST_IMAGE     the build stage's base (a Debian image with cargo >= the crate's rust-version)
#   RUNTIME_IMAGE  the runtime stage's base (Debian bookworm or newer: the binary links glibc 2.36)
#   BINARY_FROM    `build` (default) compiles in the build stage; `prebuilt` takes the binary at
#                  prebuilt/heatcorr in the build context instead (built outside, on bookworm's glibc),
#                  which is how tests/container.rs builds the image without a network or a second
#                  compilation
#   RUN_TESTS      `true` (default) runs `cargo test --locked` in the build stage first
ARG RUST_IMAGE=rust:1.95-bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim
ARG BINARY_FROM=build

# Build stage: `cargo test --locked` unless RUN_TESTS=false, then the release binary (stripped).
# Tests that need ../shared/data, python3 with numpy or chromium skip with a visible line inside the
# image (CI=true is not set there; .ci/run, which installs them, is the CI of record).
FROM ${RUST_IMAGE} AS build
ARG RUN_TESTS=true
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY .ci ./.ci
COPY src ./src
COPY tests ./tests
COPY models ./models
COPY openapi.yaml ./openapi.yaml
# tests/readme.rs runs the README's recipes; .ci/run pip-installs the Python client
COPY README.md ./README.md
COPY clients ./clients
# the registry and the target directory are cache mounts: a source change rebuilds the crate, not
# every dependency
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    if [ "$RUN_TESTS" = "true" ]; then cargo test --locked; fi \
    && cargo build --release --locked --bin heatcorr \
    && cp target/release/heatcorr /usr/local/bin/heatcorr

# A binary built outside (BINARY_FROM=prebuilt); only built when selected.
FROM ${RUNTIME_IMAGE} AS prebuilt
COPY prebuilt/heatcorr /usr/local/bin/heatcorr

FROM ${BINARY_FROM} AS binary
# one instruction, so that this stage is an image of its own (podman 4 fails removing a stage that is
# only another stage's name)
ARG BINARY_FROM
LABEL org.heatcorr.binary-from=${BINARY_FROM}

# The CA certificates of the build image (Debian's ca-certificates bundle), for TLS to the object
# store and to PostgreSQL: the slim runtime base has none, and installing them there would need the
# network at build time.
FROM ${RUST_IMAGE} AS certs

# Runtime stage: Debian slim, a non-root user, the shipped models inside, the data directory a volume.
FROM ${RUNTIME_IMAGE}
LABEL org.opencontainers.image.title="heatcorr" \
      org.opencontainers.image.description="Dense vertex-to-vertex correspondences between 3D meshes (FM-Net trained with heat kernels)" \
      org.opencontainers.image.licenses="MIT OR Apache-2.0"
RUN useradd --system --uid 10001 --user-group --home-dir /var/lib/heatcorr --shell /usr/sbin/nologin heatcorr \
    && mkdir -p /var/lib/heatcorr /opt/heatcorr \
    && chown heatcorr:heatcorr /var/lib/heatcorr
COPY --from=binary /usr/local/bin/heatcorr /usr/local/bin/heatcorr
COPY --from=certs /etc/ssl/certs/ca-certificates.crt /etc/ssl/certs/ca-certificates.crt
COPY models /opt/heatcorr/models
ENV HEATCORR_ADDR=0.0.0.0:8080 \
    HEATCORR_DATA_DIR=/var/lib/heatcorr \
    HEATCORR_MODELS_DIR=/opt/heatcorr/models \
    RUST_LOG=info
USER heatcorr
WORKDIR /var/lib/heatcorr
VOLUME ["/var/lib/heatcorr"]
EXPOSE 8080
STOPSIGNAL SIGTERM
# readiness at HEATCORR_ADDR's port (0.0.0.0 probed on loopback), so changing the address keeps it right
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 CMD ["heatcorr", "healthcheck"]
ENTRYPOINT ["heatcorr"]
CMD ["serve"]
