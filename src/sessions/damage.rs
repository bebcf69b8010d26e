//! What can be wrong with a stored session's records, typed: each problem recovery meets has a
//! variant with a stable [`Damage::code`], and a session that cannot be rebuilt carries the
//! list ([`Unrecoverable`]) instead of a sentence to be searched.

use super::codec::DecodeError;

/// One problem with a stored session's records.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[allow(missing_docs)] // a variant's fields are the values its message names
pub enum Damage {
    /// The spec row's checksum does not match.
    #[error("the session's spec fails its checksum")]
    SpecChecksum,
    /// The spec row does not decode.
    #[error("the session's spec: {0}")]
    SpecUndecodable(DecodeError),
    /// The spec decodes but is refused by validation.
    #[error("the stored spec is invalid: {0}")]
    SpecInvalid(String),
    /// A part of a checkpoint is missing or out of order.
    #[error("checkpoint after batch {upto}: part {part} of {parts} is out of place")]
    CheckpointPartOutOfPlace { upto: u64, part: i64, parts: i64 },
    /// A checkpoint (part) fails its checksum.
    #[error("checkpoint after batch {upto} fails its checksum{}", part.map_or(String::new(), |p| format!(" (part {p})")))]
    CheckpointChecksum { upto: u64, part: Option<i64> },
    /// A checkpoint has fewer parts than it says.
    #[error("checkpoint after batch {upto} is incomplete ({seen} of its {parts} parts)")]
    CheckpointIncomplete { upto: u64, seen: i64, parts: i64 },
    /// A checkpoint does not decode.
    #[error("checkpoint after batch {upto}: {error}")]
    CheckpointUndecodable { upto: u64, error: DecodeError },
    /// A checkpoint's content says another batch count than its row.
    #[error("checkpoint after batch {0} is mislabelled")]
    CheckpointMislabelled(u64),
    /// A checkpoint does not restore with the session's spec.
    #[error("checkpoint after batch {upto}: {error}")]
    CheckpointUnrestorable { upto: u64, error: String },
    /// A trajectory segment fails its checksum.
    #[error("trajectory from point {0} fails its checksum")]
    TrajectoryChecksum(u64),
    /// A trajectory segment does not decode.
    #[error("trajectory from point {first}: {error}")]
    TrajectoryUndecodable { first: u64, error: DecodeError },
    /// Trajectory segments overlap or go backwards.
    #[error("trajectory from point {0} is out of order")]
    TrajectoryOutOfOrder(u64),
    /// One batch appears twice in the log.
    #[error("batch {0} is logged twice")]
    BatchTwice(u64),
    /// The log skips batches.
    #[error("the log jumps from batch {last} to {next}: batches are missing")]
    BatchesMissing { last: u64, next: u64 },
    /// A logged batch fails its checksum.
    #[error("batch {0} fails its checksum")]
    BatchChecksum(u64),
    /// A logged batch does not decode.
    #[error("batch {n}: {error}")]
    BatchUndecodable { n: u64, error: DecodeError },
    /// A logged batch is refused when replayed.
    #[error("batch {n} does not replay: {error}")]
    BatchUnreplayable {
        n: u64,
        error: Box<crate::sessions::SessionError>,
    },
    /// Replaying the log from a starting point met `damage` (`upto` 0: the initial state).
    #[error("{}: {damage}", if *upto == 0 { "from the initial state".to_string() } else { format!("from the checkpoint after batch {upto}") })]
    Replay { upto: u64, damage: Box<Damage> },
    /// Batches the ledger says were acknowledged are not in the journal (fsync durability).
    #[error("batches {} to {acknowledged} were acknowledged but the journal no longer holds them (it came back with {recovered}): a journal segment removed, truncated or damaged", recovered + 1)]
    AcknowledgedLost { acknowledged: u64, recovered: u64 },
    /// The database could not be read.
    #[error("{0}")]
    Database(String),
}

impl Damage {
    /// Every code [`Damage::code`] returns.
    pub const CODES: &'static [&'static str] = &[
        "spec_checksum",
        "spec_undecodable",
        "spec_invalid",
        "checkpoint_damaged",
        "checkpoint_unrestorable",
        "trajectory_damaged",
        "batch_logged_twice",
        "batches_missing",
        "batch_checksum",
        "batch_undecodable",
        "batch_unreplayable",
        "acknowledged_batches_lost",
        "database_unreadable",
    ];

    /// A stable snake_case code for the problem (for a replay, of the problem it met).
    pub fn code(&self) -> &'static str {
        match self {
            Self::SpecChecksum => "spec_checksum",
            Self::SpecUndecodable(_) => "spec_undecodable",
            Self::SpecInvalid(_) => "spec_invalid",
            Self::CheckpointPartOutOfPlace { .. }
            | Self::CheckpointChecksum { .. }
            | Self::CheckpointIncomplete { .. }
            | Self::CheckpointUndecodable { .. }
            | Self::CheckpointMislabelled(_) => "checkpoint_damaged",
            Self::CheckpointUnrestorable { .. } => "checkpoint_unrestorable",
            Self::TrajectoryChecksum(_)
            | Self::TrajectoryUndecodable { .. }
            | Self::TrajectoryOutOfOrder(_) => "trajectory_damaged",
            Self::BatchTwice(_) => "batch_logged_twice",
            Self::BatchesMissing { .. } => "batches_missing",
            Self::BatchChecksum(_) => "batch_checksum",
            Self::BatchUndecodable { .. } => "batch_undecodable",
            Self::BatchUnreplayable { .. } => "batch_unreplayable",
            Self::Replay { damage, .. } => damage.code(),
            Self::AcknowledgedLost { .. } => "acknowledged_batches_lost",
            Self::Database(_) => "database_unreadable",
        }
    }
}

impl From<rusqlite::Error> for Damage {
    fn from(e: rusqlite::Error) -> Self {
        Self::Database(e.to_string())
    }
}

/// Why a stored session could not be rebuilt: every problem met, in the order met.
#[derive(Debug, Clone, PartialEq)]
pub struct Unrecoverable(pub Vec<Damage>);

impl Unrecoverable {
    /// The codes of its problems, each once, in the order met.
    pub fn codes(&self) -> Vec<&'static str> {
        let mut codes = Vec::new();
        for d in &self.0 {
            if !codes.contains(&d.code()) {
                codes.push(d.code());
            }
        }
        codes
    }
}

impl From<Damage> for Unrecoverable {
    fn from(d: Damage) -> Self {
        Self(vec![d])
    }
}

impl std::fmt::Display for Unrecoverable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for (i, d) in self.0.iter().enumerate() {
            if i > 0 {
                f.write_str("; ")?;
            }
            write!(f, "{d}")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_replay_says_where_it_started_and_codes_what_it_met() {
        let d = Damage::Replay {
            upto: 0,
            damage: Box::new(Damage::BatchesMissing { last: 3, next: 7 }),
        };
        assert_eq!(
            d.to_string(),
            "from the initial state: the log jumps from batch 3 to 7: batches are missing"
        );
        assert_eq!(d.code(), "batches_missing");
        let c = Damage::CheckpointChecksum {
            upto: 9,
            part: Some(2),
        };
        assert_eq!(
            c.to_string(),
            "checkpoint after batch 9 fails its checksum (part 2)"
        );
        let u = Unrecoverable(vec![c, d, Damage::CheckpointMislabelled(4)]);
        assert_eq!(u.codes(), ["checkpoint_damaged", "batches_missing"]);
        assert!(u.codes().iter().all(|c| Damage::CODES.contains(c)));
    }
}
