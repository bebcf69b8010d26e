//! The estimator (`slamd::slam`, `slamd::sim`) without a server: dense references, property
//! tests and simulated worlds. One test binary; each module was its own before issue #17.
//!
//! - [`filter_reference`]: the fast filter against a naive dense reference, options included.
//! - [`multi_reference`]: the multi-robot filter against its dense reference.
//! - [`observability`]: the observability-constrained linearisation against its dense
//!   reference, and the world rotation it never learns.
//! - [`calibration`]: online odometry calibration: Jacobians by finite differences, convergence.
//! - [`gate_consensus`]: many landmarks refused at once re-admitted, a misread still refused.
//! - [`smoother_reference`]: the fixed-lag smoother against a dense EKF and the batch MAP.
//! - [`filter_props`]: whatever a client sends, a typed refusal or a healthy state.
//! - [`filter_sim`]: loop closure, consistency and numerical health on simulated worlds.
//! - [`association`]: unknown correspondences scored against ground truth over many seeds.
//! - [`tentative`]: tentative initiation: marginalised out exactly, every sighting used, merges.
//! - [`layers`]: `src/slam` uses no async, HTTP or disk (a check on its source).
//!
//! `cargo test --test estimator`; one module: `cargo test --test estimator filter_reference::`.

#[path = "../support/mod.rs"]
mod support;

mod association;
mod calibration;
mod filter_props;
mod filter_reference;
mod filter_sim;
mod gate_consensus;
mod layers;
mod local_area;
mod multi_reference;
mod observability;
mod smoother_reference;
mod tentative;
