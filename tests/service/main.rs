//! The service in process: a real server on 127.0.0.1:0 driven through the typed client and
//! raw HTTP, its registry and store. One test binary; each module was its own before issue #17.
//!
//! - [`api`]: the API end to end, streams and caching included.
//! - [`refusals`]: every error code of the contract, each leaving the session unchanged.
//! - [`auth`]: who may do what (roles, owners, quotas, the rate limit).
//! - [`durability`]: restarts, checkpoints, damaged records, a full disk, deletion.
//! - [`export_import`]: a session exported from one server and imported into another.
//! - [`multi_api`]: multi-robot sessions through the API, the reorder window, recovery.
//! - [`interop`]: the MCAP export and TUM trajectories: headers, caching, refusals, values.
//! - [`input_props`]: hostile JSON at the edge, refused with a stable code or applied healthy.
//! - [`local_area`]: the exact local-area mode: dense answers, recovery, refusals.
//! - [`openapi`]: the committed contract is what the code generates.
//! - [`pg_store`]: the PostgreSQL store: takeover, fencing, PostgreSQL cut off (#20).
//!
//! `cargo test --test service`; one module: `cargo test --test service durability::`.

#[path = "../support/mod.rs"]
mod support;

mod api;
mod auth;
mod durability;
mod export_import;
mod input_props;
mod interop;
mod local_area;
mod multi_api;
mod openapi;
mod pg_store;
mod refusals;
