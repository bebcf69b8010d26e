//! Wire types about sessions as wholes and the service around them: a session's info, the
//! listing (with sessions that came back short or failed), health, the SSE `batch` event and
//! the problem body every error is sent as.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::dto::{LandmarkDto, PoseDto, StatsResponse};
use super::spec::SessionSpecDto;
use crate::sessions::storage::SessionStore;
use crate::sessions::BatchEvent;
use crate::slam::LandmarkId;

/// A session: settings, position in its stream and stats.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SessionInfo {
    /// Session id (a UUID).
    pub id: String,
    /// Its label.
    pub name: Option<String>,
    /// Creation time [s since the Unix epoch].
    pub created_at: f64,
    /// Session version.
    pub version: u64,
    /// Last applied seq.
    pub seq: Option<u64>,
    /// The resolved settings.
    pub config: SessionSpecDto,
    /// Counters.
    pub stats: StatsResponse,
    /// With several nodes over PostgreSQL: the node that holds the session. Its Foxglove
    /// endpoint is the one that serves it (the REST API answers on every node).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub node: Option<SessionNode>,
}

/// The node that holds a session, with several nodes over PostgreSQL.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct SessionNode {
    /// Its `--node-id`.
    pub id: String,
    /// Its `--advertise` URL, when it has one.
    pub url: Option<String>,
}

impl SessionNode {
    /// This node, when its store is shared by several (`None` on a store of one node).
    pub fn of(store: Option<&std::sync::Arc<dyn SessionStore>>) -> Option<Self> {
        let store = store.filter(|s| s.shared())?;
        Some(Self {
            id: store.node()?.to_string(),
            url: store.advertise().map(str::to_string),
        })
    }
}

/// A session in a listing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SessionSummary {
    /// Session id.
    pub id: String,
    /// Its label.
    pub name: Option<String>,
    /// Creation time [s since the Unix epoch].
    pub created_at: f64,
    /// Session version.
    pub version: u64,
    /// Last applied seq.
    pub seq: Option<u64>,
    /// Steps applied.
    pub steps: u64,
    /// Confirmed landmarks.
    pub landmarks: usize,
    /// Provisional features.
    pub provisional: usize,
    /// With several nodes over PostgreSQL: the node that holds it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub node: Option<SessionNode>,
}

/// All sessions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SessionList {
    /// Number of sessions.
    pub count: usize,
    /// Oldest first.
    pub sessions: Vec<SessionSummary>,
    /// Stored sessions whose data could not be recovered at start (checksum mismatch,
    /// missing log records, …). They are not served; `DELETE` removes their data. Omitted
    /// when there are none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub failed: Vec<FailedSessionDto>,
    /// Sessions that came back at the last start with fewer batches than had been
    /// acknowledged (`os` durability: a power loss, or damage to the journal). They are
    /// served from where they came back. Omitted when there are none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub recovered_short: Vec<ShortSessionDto>,
}

/// A session that came back short of what was acknowledged.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ShortSessionDto {
    /// Session id.
    pub id: String,
    /// Its label.
    pub name: Option<String>,
    /// The last batch acknowledged before the restart (batches are numbered from 1).
    pub acknowledged: u64,
    /// The last batch it came back with.
    pub recovered: u64,
    /// Acknowledged batches lost.
    pub batches_lost: u64,
}

/// A stored session that could not be recovered.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FailedSessionDto {
    /// Session id.
    pub id: String,
    /// Its label, if its settings were readable.
    pub name: Option<String>,
    /// Creation time [s since the Unix epoch].
    pub created_at: f64,
    /// What is wrong with its data, in words.
    pub reason: String,
    /// What is wrong with its data, one stable code per kind of problem met, in the order met:
    /// `spec_checksum`, `spec_undecodable`, `spec_invalid`, `checkpoint_damaged`,
    /// `checkpoint_unrestorable`, `trajectory_damaged`, `batch_logged_twice`, `batches_missing`,
    /// `batch_checksum`, `batch_undecodable`, `batch_unreplayable`, `acknowledged_batches_lost`,
    /// `database_unreadable`.
    #[serde(default)]
    pub codes: Vec<String>,
}

/// Liveness.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Health {
    /// `ok`.
    pub status: String,
    /// Live sessions.
    pub sessions: usize,
    /// Server version.
    pub version: String,
    /// With a shared store (`--store postgres://…`): whether this node reaches it and how many
    /// sessions it owns. Absent with the embedded store or in memory.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub store: Option<StoreHealthDto>,
}

/// A node's view of the shared store, in `/healthz`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StoreHealthDto {
    /// Whether the last operation on the store reached it.
    pub reachable: bool,
    /// Sessions this node holds the lease of.
    pub owned: usize,
    /// This node's `--node-id`.
    pub node: Option<String>,
    /// Whether the node is draining (`POST /v1/admin/drain`, SIGTERM): it creates no
    /// sessions and hands its own to the other nodes.
    #[serde(default)]
    pub draining: bool,
}

/// The `data` of an SSE `batch` event (its `id` is `version`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct BatchEventDto {
    /// Session version after the batch.
    pub version: u64,
    /// Last applied seq.
    pub seq: Option<u64>,
    /// Stamp of the last applied step that had one.
    pub stamp: Option<f64>,
    /// Pose after the batch.
    pub pose: PoseDto,
    /// Steps applied.
    pub steps_applied: usize,
    /// Landmarks a sighting of the batch touched, as they are now (the rest moved only
    /// through correlations; read the map for them).
    pub changed: Vec<LandmarkDto>,
    /// Landmarks pruned.
    #[schema(value_type = Vec<String>)]
    pub removed: Vec<LandmarkId>,
}

impl From<&BatchEvent> for BatchEventDto {
    fn from(e: &BatchEvent) -> Self {
        Self {
            version: e.version,
            seq: e.seq,
            stamp: e.stamp,
            pose: e.pose.into(),
            steps_applied: e.steps_applied,
            changed: e.changed.iter().map(LandmarkDto::from).collect(),
            removed: e.removed.clone(),
        }
    }
}

/// An RFC 9457 problem (`application/problem+json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Problem {
    /// `urn:slamd:problem:<code>`.
    #[serde(rename = "type")]
    pub kind: String,
    /// Short summary of the problem type.
    pub title: String,
    /// HTTP status.
    pub status: u16,
    /// What went wrong in this request.
    pub detail: String,
    /// Stable snake_case code to match on.
    pub code: String,
    /// Index of the offending step in the batch.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step: Option<usize>,
    /// Index of the offending sighting in that step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sighting: Option<usize>,
}
