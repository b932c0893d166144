# syntax=docker/dockerfile:1
# vln-server container image: a multi-stage build (release `dist` profile: fat LTO, one
# codegen unit), then a slim Debian runtime with the bundled model, running as a non-root user.
#
#   docker build -f deploy/Dockerfile -t vln-server:dev .      (from the repository root)
#   docker run --rm -p 50051:50051 -p 9464:9464 vln-server:dev
#
# Ports: 50051 gRPC (vln.v1.Navigator, grpc.health.v1, reflection), 9464 Prometheus metrics.
# Every flag of `vln-server --help` can be set with its VLN_* environment variable.

ARG RUST_VERSION=1.95
ARG DEBIAN_RELEASE=bookworm

FROM rust:${RUST_VERSION}-slim-${DEBIAN_RELEASE} AS build
WORKDIR /src
# protox compiles the proto in build.rs, so no protoc is needed; every crate is pure Rust.
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --locked --profile dist -p vln-server -p vln-client \
 && mkdir -p /out \
 && cp target/dist/vln-server target/dist/vln-client /out/

FROM debian:${DEBIAN_RELEASE}-slim AS runtime
RUN groupadd --system --gid 10001 vln \
 && useradd --system --uid 10001 --gid vln --no-create-home --shell /usr/sbin/nologin vln
COPY --from=build /out/vln-server /out/vln-client /usr/local/bin/
COPY models/default /opt/vln/models/default
ENV VLN_MODEL=/opt/vln/models/default \
    VLN_LISTEN=0.0.0.0:50051 \
    VLN_METRICS_LISTEN=0.0.0.0:9464 \
    VLN_LOG_FORMAT=json
USER 10001:10001
EXPOSE 50051 9464
# grpc.health.v1 Check of the whole server; `vln-client health` exits 0 only on SERVING
# (Kubernetes ignores this and uses the Deployment's native gRPC probes).
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
    CMD ["vln-client", "health", "--server", "http://127.0.0.1:50051", "--timeout", "2"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["vln-server"]
