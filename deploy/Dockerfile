# WM-UniT service image: `wmunit` on a slim Debian base, running as a non-root user.
#
#   docker build -f deploy/Dockerfile -t wmunit .                     # CPU, weights inside
#   docker build -f deploy/Dockerfile --target runtime -t wmunit:noweights .   # weights mounted
#   docker build -f deploy/Dockerfile --build-arg FEATURES=wgpu -t wmunit:wgpu .  # GPU nodes
#
# Build context: the repository root. The binary finds its weights in
# /usr/local/share/wmunit/weights (bin/../share/wmunit/weights, see deploy/README.md), or in
# $WMUNIT_WEIGHTS_DIR when a volume is mounted elsewhere.

ARG RUST_VERSION=1.95
ARG DEBIAN=bookworm

FROM rust:${RUST_VERSION}-slim-${DEBIAN} AS build
ARG FEATURES=""
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p wmunit-cli ${FEATURES:+--features $FEATURES} \
 && install -D target/release/wmunit /out/wmunit

# The runtime without weights: mount them (docker -v, a Kubernetes volume) and point
# WMUNIT_WEIGHTS_DIR and --checkpoint at them.
FROM debian:${DEBIAN}-slim AS runtime
ARG FEATURES=""
# wgpu loads Vulkan at run time: the loader, and Mesa's drivers (lavapipe is the CPU fallback).
# On NVIDIA nodes the container toolkit mounts the driver's own Vulkan ICD.
RUN if [ "$FEATURES" = "wgpu" ]; then \
      apt-get update && apt-get install -y --no-install-recommends libvulkan1 mesa-vulkan-drivers \
      && rm -rf /var/lib/apt/lists/*; \
    fi \
 && useradd --system --uid 10001 --home-dir /home/wmunit --create-home wmunit
COPY --from=build /out/wmunit /usr/local/bin/wmunit
USER 10001:10001
WORKDIR /home/wmunit
# gRPC (serve) and Prometheus metrics (serve --metrics-addr).
EXPOSE 50051 9090
ENTRYPOINT ["wmunit"]
CMD ["--help"]

# The default image: the repository's shipped weights inside, served by default.
FROM runtime AS bundled
COPY --chown=10001:10001 weights /usr/local/share/wmunit/weights
CMD ["serve", "--checkpoint", "/usr/local/share/wmunit/weights/wm-unit-tabletop", "--addr", "0.0.0.0:50051"]
