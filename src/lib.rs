//! slamd: a networked EKF-SLAM service.
//!
//! - [`slam`]: the estimator — state, motion and sensor models, updates, association,
//!   landmark management. Pure math: no async, no HTTP, no disk.
//! - [`sim`]: simulated worlds and robots with ground truth (demo, tests, benchmarks).
//! - [`sessions`]: many filters — registry, per-session locking and FIFO batches, snapshots
//!   for readers, SSE events. Domain types only.
//! - [`http`]: the REST API v1 — router, handlers, wire DTOs, problem+json errors, SSE,
//!   metrics and the generated OpenAPI document. Translation only.
//! - [`interop`]: sessions as Foxglove well-known schema messages, MCAP files, TUM
//!   trajectories and the live Foxglove WebSocket endpoint, for the field's tools.
//!   Translation only.
//! - [`cluster`]: several nodes over one PostgreSQL store: the one decision whether a request
//!   is answered here or forwarded to the node holding its session, the cluster-wide
//!   listing, the drain request.
//! - [`cli`]: the serving options of `slamd serve` and `slamd demo`, the `--config` file, and
//!   `slamd healthcheck`.
//! - [`filter_args`]: the estimator's options as command-line values, shared by the commands
//!   that set them.
//! - [`client`]: a typed reqwest client over the same DTOs (tests, tools, load drivers).
//! - [`server`]: `serve(listener, config, shutdown)`, the server's configuration and wiring.
//! - [`demo`]: `slamd demo`, the server with simulated robots posting over HTTP.
//! - [`load`]: `slamd load`, concurrent sessions over HTTP against an echo baseline.
//! - [`replay`]: `slamd replay`, recorded datasets (MRCLAM) through the API, scored against
//!   ground truth.

#![warn(missing_docs)]
pub mod cli;
pub mod client;
pub mod cluster;
pub mod demo;
pub mod filter_args;
pub mod http;
pub mod interop;
pub mod load;
pub mod replay;
pub mod server;
pub mod sessions;
pub mod sim;
pub mod slam;
