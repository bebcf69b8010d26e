//! slamd: a networked EKF-SLAM service.
//!
//! - [`slam`]: the estimator — state, motion and sensor models, updates, association,
//!   landmark management. Pure math: no async, no HTTP, no disk.
//! - [`sim`]: simulated worlds and robots with ground truth (demo, tests, benchmarks).
//! - [`sessions`]: many filters — registry, per-session locking and FIFO batches, snapshots
//!   for readers, SSE events. Domain types only.
//! - [`http`]: the REST API v1 — router, handlers, wire DTOs, problem+json errors, SSE,
//!   metrics and the generated OpenAPI document. Translation only.
//! - [`client`]: a typed reqwest client over the same DTOs (tests, tools, load drivers).
//! - [`server`]: `serve(listener, config, shutdown)`, the server's configuration and wiring.
pub mod client;
pub mod http;
pub mod server;
pub mod sessions;
pub mod sim;
pub mod slam;
