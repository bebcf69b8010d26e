//! slamd: a networked EKF-SLAM service.
//!
//! - [`slam`]: the estimator — state, motion and sensor models, updates, association,
//!   landmark management. Pure math: no async, no HTTP, no disk.
//! - [`sim`]: simulated worlds and robots with ground truth (demo, tests, benchmarks).
pub mod sim;
pub mod slam;
