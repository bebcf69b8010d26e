//! Many filters and their lifecycles: the layer between the HTTP translation and the pure
//! estimator in [`crate::slam`].
//!
//! - [`spec`]: what a session is created from, validated once ("parse, don't validate").
//! - [`session`]: one filter behind a short std mutex, its FIFO batch application off the async
//!   workers, the cheap snapshot readers use, and its trajectory.
//! - [`events`]: the per-session broadcast of applied batches with a replay ring for resuming.
//! - [`registry`]: the map of live sessions, server-wide limits and counters, recovery at start.
//! - [`journal`]: the input log, CRC-framed segment files written on the request's worker.
//! - [`store`]: durability — the journal, SQLite sessions and checkpoints, the group-committing
//!   writer.
//! - [`codec`]: the binary records the store keeps.
//! - [`error`]: the typed refusals of this layer.
//! - [`admission`]: a batch's turn raced against its request's deadline.
pub mod admission;
pub mod codec;
pub mod error;
pub mod events;
pub mod journal;
pub mod registry;
pub mod session;
pub mod spec;
pub mod store;

pub use admission::Admission;
pub use error::SessionError;
pub use events::{BatchEvent, EventHub, SessionEvent};
pub use registry::{Counters, FailedSession, Limits, RecoveryReport, Registry, Scope, SessionId};
pub use session::{
    BatchResult, Checkpoint, CovarianceBlock, Entity, FleetProgress, KeyframeRecord,
    LandmarkStatus, LandmarkView, MapSnapshot, RobotProgress, RobotView, Session, SessionStats,
    StateCopy, StepInput, StepOutcome, StepStatus, TrajectoryPoint,
};
pub use spec::{Fleet, RobotSpec, SessionSpec, SpecError};
pub use store::{Durability, Store, StoreConfig, StoreCounters, StoreError};
