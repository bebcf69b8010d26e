//! The hostile world, against the real `slamd` binary: what a browser page, a slow or buggy
//! client, a damaged disk and a clever batch can do to a server, and what it must not do
//! (issue #15). Each module is one family of attacks; each test fails on the release before
//! the fixes and names the item it covers.
//!
//! - [`journal`]: damaged, missing or rolled-back data on disk (item 1) and checkpoints past
//!   SQLite's BLOB limit.
//! - [`stalls`]: timeouts, reads beside a heavy batch, slow connections, shutdown (items 2, 4, 6).
//! - [`http`]: metrics labels, CORS and `Host`, connections after a refusal, tokens in logs,
//!   small protocol edges (items 7, 9, 10, 11, 13).
//! - [`association`]: the association work budget (item 5).
//! - [`input`]: sequence numbers, non-finite state, the memory budget (items 3, 8, 12).
//! - [`tls`]: HTTPS with `--tls-cert`/`--tls-key`, untrusted and plain clients (issue #18).
//! - [`foxglove`]: the live Foxglove endpoint against a client that never reads, garbage
//!   frames and a subscription flood; over TLS; sessions coming and going (issue #19).
//! - [`crash`]: the binary killed with SIGKILL under concurrent writers, 20 times over: nothing
//!   acknowledged is lost, no batch is half-applied (was `tests/crash.rs`).
//! - [`cluster`]: three nodes over PostgreSQL, the busiest SIGKILLed each cycle; a node paused
//!   past its lease (issue #20).
//! - [`cluster_forward`]: requests through a node that does not hold the session (forwarded:
//!   bodies, ETags, SSE, tokens, a forged mark), the cluster-wide list and quota, a drain
//!   under load (issue #20).

#[path = "../support/mod.rs"]
mod support;

mod bin;

mod association;
mod cluster;
mod cluster_forward;
mod crash;
mod foxglove;
mod http;
mod input;
mod journal;
mod reference;
mod stalls;
mod tls;
