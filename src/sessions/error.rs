//! The typed refusals of the sessions layer; the HTTP layer maps each to one problem code.

use crate::slam::InputError;

use super::spec::SpecError;
use super::store::StoreError;

/// Why a sessions-layer call did nothing.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[allow(missing_docs)] // a variant's fields are the values its message names
pub enum SessionError {
    /// No session has this id (or it was deleted).
    #[error("no session with id {0}")]
    NotFound(String),
    /// The server holds its maximum number of sessions.
    #[error("the server already holds {limit} sessions")]
    TooManySessions { limit: usize },
    /// The owner holds its maximum number of sessions.
    #[error("this owner already holds {limit} sessions (the per-owner limit)")]
    TooManyOwnerSessions { limit: usize },
    /// The spec was refused.
    #[error(transparent)]
    Spec(#[from] SpecError),
    /// A batch without steps (and, in a multi-robot session, without `flush`): it would do
    /// nothing, yet count as a batch and take a journal record.
    #[error("the batch has no steps")]
    EmptyBatch,
    /// A batch has more steps than allowed.
    #[error("the batch has {got} steps; the limit is {limit}")]
    TooManySteps { got: usize, limit: usize },
    /// A step has more sightings than allowed.
    #[error("step {step}: {got} sightings; the limit is {limit}")]
    TooManySightings {
        step: usize,
        got: usize,
        limit: usize,
    },
    /// A step's stamp is not finite.
    #[error("step {step}: stamp must be finite")]
    NonFiniteStamp { step: usize },
    /// One step of the batch is invalid; the whole batch was refused.
    #[error("step {step}: {error}")]
    Step {
        /// Index of the step in its batch.
        step: usize,
        /// What the filter refused.
        error: InputError,
    },
    /// A step of a multi-robot session has no stamp: it could not be ordered.
    #[error("step {step}: multi-robot sessions order steps by stamp, so each needs one")]
    MissingStamp { step: usize },
    /// A step is older than the session's last applied step or its robot's last accepted
    /// one: applying it would be out of order, so the whole batch was refused.
    #[error("step {step}: stamp {stamp} is older than {limit}, already applied or accepted")]
    StampTooOld { step: usize, stamp: f64, limit: f64 },
    /// A step's seq is at or below the last applied one but was never applied: it arrived
    /// after a later step, so the whole batch was refused (see [`super::seqs`]).
    #[error("step {step}: seq {seq} was not applied and is not above the last applied seq {last}; steps must arrive in seq order")]
    SeqOutOfOrder { step: usize, seq: u64, last: u64 },
    /// A step's seq jumps further past the last applied one than the server allows.
    #[error("step {step}: seq {seq} is more than {limit} above the last applied seq (or 0)")]
    SeqGapTooLarge { step: usize, seq: u64, limit: u64 },
    /// A robot name (or index) the session does not have.
    #[error("no robot {0} in this session")]
    UnknownRobot(String),
    /// Robots were named in a single-robot session.
    #[error("this session has a single robot; robot paths and robot sightings need a multi-robot session")]
    NotMultiRobot,
    /// The smoothed path was asked of a session created without a smoother.
    #[error("this session was created without a smoother; create it with \"smoother\" to read a smoothed trajectory")]
    NoSmoother,
    /// A multi-robot session was addressed without saying which robot.
    #[error("this session has several robots: each step must name its robot")]
    RobotRequired,
    /// The batch as a whole names more new landmarks than the map may hold.
    #[error("the map would hold {would} landmarks; the limit is {limit}")]
    TooManyLandmarks { would: usize, limit: usize },
    /// Applying the batch would make the state non-finite (an overflow); nothing was applied.
    #[error("applying this batch would make the state non-finite (an overflow of the mean or covariance); nothing was applied")]
    NonFiniteState,
    /// The server's memory budget (`--max-memory`) cannot hold what this would add.
    #[error("this needs {need} more bytes; the server's memory budget holds {used} of {limit}")]
    MemoryBudgetExceeded { need: u64, used: u64, limit: u64 },
    /// A covariance query named a landmark that is not in the state.
    #[error("no landmark {0} in the state")]
    UnknownLandmark(String),
    /// The full state exceeds what the caller accepted.
    #[error("the state has dimension {dim}; the limit for this request is {max}")]
    StateTooLarge { dim: usize, max: usize },
    /// A previous batch panicked while holding the filter; its state cannot be trusted.
    #[error("the session's filter failed internally and is unavailable")]
    Poisoned,
    /// The request's time ran out while its batch waited for its turn; nothing was applied.
    #[error("the request's time ran out while the batch waited for its turn; nothing was applied")]
    TimedOut,
    /// The blocking apply task did not complete (panic or runtime shutdown).
    #[error("the batch could not be applied: {0}")]
    Internal(String),
    /// The change could not be made durable (disk full, I/O error); nothing was applied.
    #[error(transparent)]
    Storage(#[from] StoreError),
    /// The session's stored data could not be recovered at start; it is kept on disk
    /// untouched until the session is deleted.
    #[error("session {id} could not be recovered at start: {reason}")]
    Failed {
        /// Its id.
        id: String,
        /// What was wrong with its data.
        reason: super::damage::Unrecoverable,
    },
    /// An imported document does not describe a valid session state.
    #[error("invalid import: {0}")]
    InvalidImport(#[from] super::session::ImportError),
    /// The state cannot be exported.
    #[error("the session cannot be exported: {0}")]
    NotExportable(String),
}
