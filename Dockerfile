# syntax=docker/dockerfile:1
# heatcorr service image (not built in the development environment: no container engine there).
#
#   docker build -t heatcorr .
#   docker run --rm -p 8080:8080 -v heatcorr-data:/var/lib/heatcorr heatcorr
#
# Build stage: `cargo test --locked` unless RUN_TESTS=false, then the release binary (stripped).
# Tests that need ../shared/data, python3 with numpy or chromium skip with a visible line inside the
# image (CI=true is not set there; .ci/run, which installs them, is the CI of record).
FROM rust:1.95-bookworm AS build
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

# Runtime stage: Debian slim, a non-root user, the shipped model inside, the data directory a volume.
FROM debian:bookworm-slim
LABEL org.opencontainers.image.title="heatcorr" \
      org.opencontainers.image.description="Dense vertex-to-vertex correspondences between 3D meshes (FM-Net trained with heat kernels)"
RUN useradd --system --uid 10001 --user-group --home-dir /var/lib/heatcorr --shell /usr/sbin/nologin heatcorr \
    && mkdir -p /var/lib/heatcorr /opt/heatcorr \
    && chown heatcorr:heatcorr /var/lib/heatcorr
COPY --from=build /usr/local/bin/heatcorr /usr/local/bin/heatcorr
COPY --from=build /src/models /opt/heatcorr/models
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
