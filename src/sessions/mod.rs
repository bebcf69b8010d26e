//! Many filters and their lifecycles: the layer between the HTTP translation and the pure
//! estimator in [`crate::slam`].
//!
//! - [`spec`]: what a session is created from, validated once ("parse, don't validate").
//! - [`session`]: one filter behind a short std mutex, its FIFO batch application off the async
//!   workers, the cheap snapshot readers use, and its trajectory.
//! - [`events`]: the per-session broadcast of applied batches with a replay ring for resuming.
//! - [`registry`]: the map of live sessions, server-wide limits and counters, recovery at start.
//! - [`seqs`]: which client seqs a session has applied: duplicates told from late steps.
//! - [`memory`]: the server-wide memory budget sessions and large reads count against.
//! - [`journal`]: the input log, CRC-framed segment files written on the request's worker.
//! - `acks`: the acknowledgement ledger: how far each session was acknowledged, and the
//!   tombstones of deleted ones, so recovery can tell a lost tail from a quiet session.
//! - [`store`]: durability — the journal, SQLite sessions and checkpoints, the group-committing
//!   writer.
//! - [`postgres`]: sessions in PostgreSQL, shared by several nodes under leases (#20).
//! - [`storage`]: the interface both stores implement.
//! - [`codec`]: the binary records the store keeps.
//! - [`admission`]: a batch's turn raced against its request's deadline.
//! - [`error`]: the typed refusals of this layer.
pub(crate) mod acks;
pub mod admission;
pub mod codec;
pub mod damage;
pub mod error;
pub mod events;
pub mod journal;
pub mod memory;
pub mod postgres;
mod recovery;
pub mod registry;
pub mod seqs;
pub mod session;
pub mod spec;
pub mod storage;
pub mod store;

pub use admission::Admission;
pub use error::SessionError;
pub use events::{BatchEvent, EventHub, SessionEvent};
pub use registry::{
    Counters, FailedSession, Limits, RecoveryReport, Registry, Scope, SessionId, ShortSession,
};
pub use session::{
    BatchResult, Checkpoint, CovarianceBlock, Entity, FleetProgress, KeyframeRecord,
    LandmarkStatus, LandmarkView, LastSightings, MapLandmarks, MapSnapshot, RobotProgress,
    RobotView, Session, SessionStats, StateCopy, StepInput, StepOutcome, StepStatus,
    TrajectoryPoint, TrajectoryRange,
};
pub use spec::{Fleet, RobotSpec, SessionSpec, SpecError};
pub use store::{Durability, OpenError, Store, StoreConfig, StoreCounters, StoreError};
