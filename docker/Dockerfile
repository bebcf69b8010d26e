# syntax=docker/dockerfile:1
#
# slamd in a container: build with the Rust toolchain, run on a slim Debian as a non-root user.
#
#   docker build -f docker/Dockerfile -t slamd .
#   docker run -d --name slamd -p 8080:8080 -v slamd-data:/var/lib/slamd slamd
#   docker logs slamd          # the first start prints the generated admin token
#   docker run --rm -p 8080:8080 slamd demo --no-persist
#
# It serves the network with bearer tokens: SLAMD_TOKENS names the tokens file, and on a first
# start without one a file of random tokens is created in the volume (SLAMD_GENERATE_TOKENS).
# To bring your own, mount it (or a Docker secret) and point SLAMD_TOKENS at it:
#   docker run … -v $PWD/tokens.json:/etc/slamd/tokens.json:ro -e SLAMD_TOKENS=/etc/slamd/tokens.json slamd
# Any other option is an environment variable (SLAMD_DURABILITY=os, …), a flag after `serve`,
# or a key of a mounted `--config` file. README: "Running in Docker".
#
# The build context is the repository root (see .dockerignore there). tests/peers/deploy.rs runs this
# file's ENTRYPOINT, CMD, ENV and HEALTHCHECK natively, so they cannot drift from the binary.

FROM rust:1-bookworm AS builder
WORKDIR /src
COPY . .
# Cache mounts keep the crate registry and the target directory between builds (BuildKit); the
# binary is copied out of the cached target directory in the same step, since the mount is
# not part of the image. --locked: build exactly the committed Cargo.lock.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked --bin slamd \
    && install -D -m 0755 target/release/slamd /out/slamd \
    && strip /out/slamd

FROM debian:bookworm-slim
# A fixed, unprivileged uid so volume ownership is predictable across rebuilds.
RUN useradd --system --uid 10001 --user-group --home-dir /var/lib/slamd \
        --shell /usr/sbin/nologin slamd \
    && install -d -o slamd -g slamd -m 0750 /var/lib/slamd
COPY --from=builder /out/slamd /usr/local/bin/slamd
USER slamd:slamd
WORKDIR /var/lib/slamd
VOLUME ["/var/lib/slamd"]
EXPOSE 8080
ENV SLAMD_ADDR=0.0.0.0:8080 \
    SLAMD_DATA_DIR=/var/lib/slamd \
    SLAMD_TOKENS=/var/lib/slamd/tokens.json \
    SLAMD_GENERATE_TOKENS=true
# The slim image has no curl: the binary checks itself (GET /healthz on SLAMD_ADDR's port).
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 CMD ["slamd", "healthcheck"]
# slamd handles SIGTERM itself (graceful shutdown: in-flight requests finish, event streams end,
# every session is checkpointed).
STOPSIGNAL SIGTERM
ENTRYPOINT ["slamd"]
CMD ["serve"]
