# syntax=docker/dockerfile:1
#
# slamd in a container: build with the Rust toolchain, run on a slim Debian as a non-root user.
#
#   docker build -f docker/Dockerfile -t slamd .
#   docker run --rm -p 8080:8080 -v slamd-data:/var/lib/slamd slamd
#   docker run --rm -p 8080:8080 slamd demo --addr 0.0.0.0:8080
#
# The build context is the repository root (see .dockerignore there).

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
# slamd handles SIGTERM itself (graceful shutdown: in-flight requests finish, event streams end).
STOPSIGNAL SIGTERM
ENTRYPOINT ["slamd"]
CMD ["serve", "--addr", "0.0.0.0:8080", "--data-dir", "/var/lib/slamd"]
