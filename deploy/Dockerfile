# The image the manifests run: `tissue-scan` and `mact` with the tissue assets and Mesa's
# lavapipe (CPU Vulkan). Build from the repository root: docker build -f deploy/Dockerfile .
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN apt-get update && apt-get install -y --no-install-recommends pkg-config && \
    cargo build --release --locked --bin tissue-scan --bin mact

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends mesa-vulkan-drivers ca-certificates && \
    rm -rf /var/lib/apt/lists/* && useradd --uid 10001 --no-create-home tissuescan
COPY --from=build /src/target/release/tissue-scan /src/target/release/mact /usr/local/bin/
COPY assets /opt/tissuescan/assets
ENV TISSUE_SCAN_ASSETS=/opt/tissuescan/assets
USER 10001
EXPOSE 50051
