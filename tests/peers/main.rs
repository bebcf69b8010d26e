//! What drives slamd from outside, each against a real server: the dashboard in headless
//! Chromium, the Python client's suite, the container's command line, the dataset replays, the
//! load tool and the demo. One test binary; each module was its own before issue #17.
//!
//! - [`dashboard`]: the browser UI over WebDriver (needs `chromium` and `chromium-driver`);
//!   [`dashboard_window`]: a big map read by window, the redraw at 10,000 landmarks;
//!   [`browser`]: their server and WebDriver harness.
//! - [`foxglove`]: the live Foxglove endpoint against `@foxglove/ws-protocol` (needs Node.js).
//! - [`python`]: `clients/python`'s pytest suite against the binary (needs Python 3).
//! - [`deploy`]: the Dockerfile's runtime command and the configuration file.
//! - [`interop`]: the MCAP export read by the `mcap` Python reader, the replay's TUM files by
//!   `evo` (needs Python 3).
//! - [`mrclam`], [`mrclam_multi`], [`victoria`]: the committed dataset slices replayed and
//!   scored within their measured bounds.
//! - [`load`]: `slamd load` on small settings.
//! - [`demo`]: `slamd demo` end to end.
//!
//! The dashboard, Foxglove and Python tests skip loudly when their tool is missing, and fail instead
//! under `CI=true`. `cargo test --test peers`; one module: `cargo test --test peers victoria::`.

#[path = "../support/mod.rs"]
mod support;

mod browser;
mod dashboard;
mod dashboard_window;
mod demo;
mod deploy;
mod foxglove;
mod interop;
mod load;
mod mrclam;
mod mrclam_multi;
mod python;
mod victoria;
