//! The export document (`GET /v1/sessions/{id}/export`, `POST /v1/sessions/import`): a wire
//! type of its own, versioned by `format_version`, so that renaming or reshaping a domain type
//! ([`Checkpoint`], [`FilterSnapshot`], …) cannot change the public API. Version 1 is the
//! layout slamd has always written (the domain types' serde form at the time it was frozen
//! here); `api/export-v1-state.json` pins its `state`.
//!
//! Every conversion is total in both directions: the document carries the state exactly, and
//! `Checkpoint::check_import` judges whether it fits the spec it comes with.

use std::collections::VecDeque;
use std::time::Duration;

use axum::http::StatusCode;
use nalgebra::{Matrix2, Vector2};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::error::ApiError;
use super::spec::SessionSpecDto;
use crate::sessions::seqs::SeqRuns;
use crate::sessions::{
    Checkpoint, FleetProgress, KeyframeRecord, RobotProgress, SessionSpec, StepInput,
    TrajectoryPoint,
};
use crate::slam::{
    CloneRing, Control, FilterSnapshot, FilterStats, GateRecord, HeldClosure, Landmark, LandmarkId,
    Observation, Pose2, Provisional, RobotSighting,
};

/// `format` of an export document.
pub const EXPORT_FORMAT: &str = "slamd-session";
/// `format_version` this server writes and reads.
pub const EXPORT_VERSION: u32 = 1;

/// A whole session as one self-contained document: `GET /v1/sessions/{id}/export` writes it,
/// `POST /v1/sessions/import` creates a new session from it whose state is bit for bit the
/// exported one (numbers are written with round-trip precision).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SessionExport {
    /// Always `slamd-session`.
    pub format: String,
    /// Layout version, 1; import refuses versions it does not know.
    pub format_version: u32,
    /// The server that wrote it, e.g. `slamd 0.1.0`.
    pub exported_by: String,
    /// Export time [s since the Unix epoch].
    pub exported_at: f64,
    /// Id of the exported session (informational: import assigns a new id).
    pub source_id: String,
    /// Owner of the exported session. An import by an admin (or into a server without
    /// tokens) keeps it; anyone else's import belongs to the importer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub owner: Option<String>,
    /// Creation time of the exported session [s since the Unix epoch].
    pub created_at: f64,
    /// The resolved settings, exactly as `POST /v1/sessions` takes them.
    pub config: SessionSpecDto,
    /// The state after the session's last batch: `filter` (`mean`; `covariance_lower`, the
    /// lower triangle of P column by column, n(n+1)/2 values; `landmarks` in state order;
    /// `provisional`; `next_auto_id`; `stats`), `last_seq`, `last_stamp`, `version`,
    /// `batches`, step counters and timings, `next_index` and the kept `trajectory`.
    #[schema(value_type = Object)]
    pub state: ExportStateDto,
}

impl SessionExport {
    /// The spec to import, after checking the document's format and version.
    pub fn to_spec(&self) -> Result<SessionSpec, ApiError> {
        if self.format != EXPORT_FORMAT {
            return Err(ApiError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "invalid_import",
                format!("format: expected {EXPORT_FORMAT:?}"),
            ));
        }
        if self.format_version != EXPORT_VERSION {
            return Err(ApiError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "unsupported_export_version",
                format!(
                    "format_version {}: this server reads version {EXPORT_VERSION}",
                    self.format_version
                ),
            ));
        }
        self.config.to_spec()
    }
}

/// `state` of an export, version 1: the wire twin of [`Checkpoint`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExportStateDto {
    /// The filter without its configuration.
    pub filter: FilterStateDto,
    /// Highest seq applied.
    pub last_seq: Option<u64>,
    /// Single-robot sessions: the applied seqs remembered.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub applied_seqs: Option<SeqRunsDto>,
    /// Stamp of the last applied step that had one.
    pub last_stamp: Option<f64>,
    /// Session version.
    pub version: u64,
    /// Batches accepted.
    pub batches: u64,
    /// Steps applied.
    pub steps_applied: u64,
    /// Steps skipped as duplicates.
    pub steps_duplicate: u64,
    /// Time spent in the filter.
    pub apply_time_total: DurationDto,
    /// Longest single step.
    pub apply_time_max_step: DurationDto,
    /// Index the next trajectory point gets.
    pub next_index: u64,
    /// The kept trajectory, oldest first.
    pub trajectory: Vec<ExportPointDto>,
    /// Multi-robot sessions: the ordering state.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fleet: Option<FleetProgressDto>,
    /// With a smoother: the keyframes back to the oldest kept trajectory point.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub keyframes: Vec<KeyframeDto>,
}

/// The wire twin of [`FilterSnapshot`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FilterStateDto {
    /// The mean.
    pub mean: Vec<f64>,
    /// The lower triangle of P column by column, `n(n+1)/2` values.
    pub covariance_lower: Vec<f64>,
    /// Landmark metadata in state order.
    pub landmarks: Vec<LandmarkStateDto>,
    /// Counter behind assigned names.
    pub next_auto_id: u64,
    /// Features seen but not yet in the state.
    pub provisional: Vec<ProvisionalDto>,
    /// Lifetime counters.
    pub stats: FilterStatsDto,
    /// Per robot, its keyframe ring (empty without a smoother).
    #[serde(default)]
    pub clones: Vec<CloneRingDto>,
    /// Per robot, its recent gate refusals (empty without `gate_consensus`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub gate_records: Vec<GateRecordDto>,
    /// Sightings held back as unconfirmed loop closures (tentative initiation; absent while
    /// none is held).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub held_closures: Vec<HeldClosureDto>,
    /// Per robot, its anchor (observability-constrained linearisation only).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub anchors: Vec<[f64; 2]>,
}

/// The wire twin of [`HeldClosure`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeldClosureDto {
    /// The robot that saw it (its index in the session's robots).
    pub robot: usize,
    /// The landmark it was matched to.
    pub landmark: String,
    /// That robot's scans left in which a second sighting may confirm it.
    pub scans_left: u32,
    /// Where it placed the landmark \[m\].
    pub at: [f64; 2],
}

/// The wire twin of [`GateRecord`].
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GateRecordDto {
    /// Control time since the start \[s\].
    pub clock: f64,
    /// `[clock, landmark]` of each landmark's latest refusal in the window.
    pub refused: Vec<(f64, String)>,
    /// Refused sightings applied so far.
    pub overrides: u64,
}

impl From<GateRecordDto> for GateRecord {
    fn from(v: GateRecordDto) -> Self {
        Self {
            clock: v.clock,
            refused: v.refused.into_iter().map(|(t, n)| (t, n.into())).collect(),
            overrides: v.overrides,
        }
    }
}

impl From<&GateRecord> for GateRecordDto {
    fn from(v: &GateRecord) -> Self {
        Self {
            clock: v.clock,
            refused: v.refused.iter().map(|(t, n)| (*t, n.to_string())).collect(),
            overrides: v.overrides,
        }
    }
}

/// The wire twin of [`Landmark`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LandmarkStateDto {
    /// Its name.
    pub id: String,
    /// Sightings that updated or created it.
    pub observations: u64,
    /// Evidence counter for pruning.
    pub evidence: f64,
    /// Its label when signatures are labels.
    pub label: Option<f64>,
    /// The position it was initialised at.
    #[serde(default)]
    pub first_estimate: Option<[f64; 2]>,
    /// Where the unobservable rotation moves it (observability-constrained linearisation
    /// only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub anchor: Option<[f64; 2]>,
}

/// The wire twin of [`Provisional`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProvisionalDto {
    /// Name it will keep when confirmed.
    pub id: String,
    /// Estimated world position `[x, y]`.
    pub position: [f64; 2],
    /// Covariance of that estimate, column by column.
    pub covariance: [f64; 4],
    /// Consistent sightings so far.
    pub sightings: u32,
    /// Step count at the last sighting.
    pub last_seen: u64,
    /// Scans since the last sighting in which it should have been seen.
    pub misses: u32,
    /// Label, when signatures are labels.
    pub label: Option<f64>,
    /// A dormant anchor: out of view when it timed out, kept without sightings until a new
    /// name merges into it (absent: not dormant).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub dormant: bool,
}

/// The wire twin of [`FilterStats`].
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FilterStatsDto {
    /// Steps applied.
    pub steps: u64,
    /// Sightings that updated a landmark.
    pub updates: u64,
    /// Landmarks created in the state.
    pub created: u64,
    /// Sightings held provisional.
    pub provisional: u64,
    /// Sightings rejected, any reason.
    pub rejected: u64,
    /// Of those, by the outlier gate.
    pub rejected_outlier: u64,
    /// Sightings dropped as ambiguous.
    pub ambiguous: u64,
    /// Landmarks removed by pruning.
    pub pruned: u64,
    /// Validated controls whose prediction overflowed and was skipped.
    pub refused_controls: u64,
    /// Sum of the NIS of applied sightings.
    pub nis_sum: f64,
    /// Number of NIS values in `nis_sum`.
    pub nis_count: u64,
}

/// The wire twin of [`CloneRing`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct CloneRingDto {
    /// Control time since the start \[s\].
    pub clock: f64,
    /// `clock` at the newest keyframe.
    pub last: f64,
    /// The slot the next keyframe goes to.
    pub next: usize,
    /// Slots holding a keyframe.
    pub filled: usize,
}

/// A duration as whole seconds and nanoseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct DurationDto {
    /// Whole seconds.
    pub secs: u64,
    /// Nanoseconds, below 10⁹.
    pub nanos: u32,
}

/// The wire twin of [`SeqRuns`]: disjoint runs `[first, last]`, ascending.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct SeqRunsDto {
    /// The runs.
    pub runs: VecDeque<(u64, u64)>,
}

/// A pose `{x, y, theta}`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ExportPoseDto {
    /// \[m\].
    pub x: f64,
    /// \[m\].
    pub y: f64,
    /// \[rad\].
    pub theta: f64,
}

/// The wire twin of [`TrajectoryPoint`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ExportPointDto {
    /// Its index.
    pub index: u64,
    /// The robot whose pose this is.
    #[serde(default)]
    pub robot: usize,
    /// The step's seq.
    pub seq: Option<u64>,
    /// The step's stamp.
    pub stamp: Option<f64>,
    /// The sum of `dt` up to and including this step \[s\]; absent when 0 (so documents of
    /// sessions that never moved, and those written before it existed, read alike).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub elapsed: f64,
    /// The pose estimate right after that step.
    pub pose: ExportPoseDto,
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// The wire twin of [`KeyframeRecord`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct KeyframeDto {
    /// The robot it belongs to.
    pub robot: usize,
    /// The index of the trajectory point it was taken at.
    pub index: u64,
    /// That point's stamp.
    pub stamp: Option<f64>,
    /// The clone slot holding it.
    pub slot: usize,
    /// The filtered pose it was cloned from.
    pub filtered: ExportPoseDto,
    /// Its final smoothed estimate, once retired.
    pub retired: Option<ExportPoseDto>,
}

/// The wire twin of [`FleetProgress`].
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FleetProgressDto {
    /// Per robot, in state order.
    pub robots: Vec<RobotProgressDto>,
    /// Stamp of the last applied step.
    pub watermark: Option<f64>,
    /// Accepted steps not applied yet, in application order.
    pub pending: Vec<PendingStepDto>,
    /// Per robot, the seqs accepted.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub accepted: Vec<SeqRunsDto>,
}

/// The wire twin of [`RobotProgress`].
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RobotProgressDto {
    /// Highest seq accepted.
    pub seq: Option<u64>,
    /// Newest stamp accepted.
    pub stamp: Option<f64>,
    /// Highest seq applied.
    pub applied_seq: Option<u64>,
    /// Stamp of its last applied step.
    pub applied_stamp: Option<f64>,
}

/// The wire twin of [`StepInput`] (a queued step of a fleet).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PendingStepDto {
    /// The robot's index.
    #[serde(default)]
    pub robot: usize,
    /// Client sequence number.
    pub seq: Option<u64>,
    /// Client time stamp \[s\].
    pub stamp: Option<f64>,
    /// The motion, if any.
    pub control: Option<PendingControlDto>,
    /// Landmark sightings.
    pub observations: Vec<PendingObservationDto>,
    /// Sightings of other robots.
    #[serde(default)]
    pub robot_sightings: Vec<PendingRobotSightingDto>,
}

/// The wire twin of [`Control`], tagged by its model's name.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum PendingControlDto {
    /// Velocity model.
    Velocity {
        /// [m/s].
        v: f64,
        /// [rad/s].
        w: f64,
        /// \[s\].
        dt: f64,
    },
    /// Odometry model.
    Odometry {
        /// \[rad\].
        rot1: f64,
        /// \[m\].
        trans: f64,
        /// \[rad\].
        rot2: f64,
        /// \[s\].
        dt: f64,
    },
    /// Ackermann model.
    Ackermann {
        /// [m/s].
        speed: f64,
        /// \[rad\].
        steer: f64,
        /// \[s\].
        dt: f64,
    },
}

/// The wire twin of [`Observation`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PendingObservationDto {
    /// \[m\].
    pub range: f64,
    /// \[rad\].
    pub bearing: f64,
    /// The landmark's name, if known.
    pub landmark: Option<String>,
    /// The signature, if any.
    pub signature: Option<f64>,
}

/// The wire twin of [`RobotSighting`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PendingRobotSightingDto {
    /// The robot seen (its index).
    pub robot: usize,
    /// \[m\].
    pub range: f64,
    /// \[rad\].
    pub bearing: f64,
}

/// Both directions between a wire struct and its domain twin whose fields have the same names
/// and convert with `From`/`Into` one by one.
macro_rules! twin_struct {
    ($wire:ident <=> $domain:ident { $($field:ident),+ $(,)? }) => {
        impl From<$wire> for $domain {
            fn from(v: $wire) -> Self {
                let $wire { $($field),+ } = v;
                Self { $($field: twin($field)),+ }
            }
        }
        impl From<&$domain> for $wire {
            fn from(v: &$domain) -> Self {
                let $domain { $($field),+ } = v;
                Self { $($field: twin($field.clone())),+ }
            }
        }
    };
}

/// One field of a [`twin_struct!`]: the identity, or its twin's conversion.
fn twin<A, B: Twin<A>>(a: A) -> B {
    B::twin(a)
}

/// A field type convertible to its twin.
trait Twin<A> {
    fn twin(a: A) -> Self;
}

macro_rules! same {
    ($($t:ty),+) => { $(impl Twin<$t> for $t { fn twin(a: $t) -> Self { a } })+ };
}
same!(u32, u64, usize, f64, String, [f64; 2], VecDeque<(u64, u64)>);

/// The export writes a landmark's name as a plain string.
impl Twin<String> for LandmarkId {
    fn twin(a: String) -> Self {
        a.into()
    }
}

impl Twin<LandmarkId> for String {
    fn twin(a: LandmarkId) -> Self {
        a.into()
    }
}

impl<A, B: Twin<A>> Twin<Option<A>> for Option<B> {
    fn twin(a: Option<A>) -> Self {
        a.map(B::twin)
    }
}

impl<A, B: Twin<A>> Twin<Vec<A>> for Vec<B> {
    fn twin(a: Vec<A>) -> Self {
        a.into_iter().map(B::twin).collect()
    }
}

/// Wire and domain twins convert through their `From` impls.
macro_rules! twins {
    ($($wire:ty => $domain:ty),+ $(,)?) => {$(
        impl Twin<$wire> for $domain { fn twin(a: $wire) -> Self { a.into() } }
        impl Twin<$domain> for $wire { fn twin(a: $domain) -> Self { (&a).into() } }
    )+};
}

twins!(
    FilterStateDto => FilterSnapshot,
    LandmarkStateDto => Landmark,
    ProvisionalDto => Provisional,
    FilterStatsDto => FilterStats,
    CloneRingDto => CloneRing,
    DurationDto => Duration,
    SeqRunsDto => SeqRuns,
    ExportPoseDto => Pose2,
    ExportPointDto => TrajectoryPoint,
    KeyframeDto => KeyframeRecord,
    FleetProgressDto => FleetProgress,
    RobotProgressDto => RobotProgress,
    PendingStepDto => StepInput,
    PendingControlDto => Control,
    PendingObservationDto => Observation,
    PendingRobotSightingDto => RobotSighting,
);

twin_struct!(ExportStateDto <=> Checkpoint {
    filter, last_seq, applied_seqs, last_stamp, version, batches, steps_applied,
    steps_duplicate, apply_time_total, apply_time_max_step, next_index, trajectory, fleet,
    keyframes,
});
// By hand rather than `twin_struct!`: an export holds the dense state (see
// `Session::export`), so the local-area mode's area never reaches the wire.
impl From<FilterStateDto> for FilterSnapshot {
    fn from(v: FilterStateDto) -> Self {
        let FilterStateDto {
            mean,
            covariance_lower,
            landmarks,
            next_auto_id,
            provisional,
            stats,
            clones,
            gate_records,
            held_closures,
            anchors,
        } = v;
        Self {
            mean: twin(mean),
            covariance_lower: twin(covariance_lower),
            landmarks: twin(landmarks),
            next_auto_id: twin(next_auto_id),
            provisional: twin(provisional),
            stats: twin(stats),
            clones: twin(clones),
            local_area: None,
            gate_records: gate_records.into_iter().map(GateRecord::from).collect(),
            held_closures: held_closures.into_iter().map(HeldClosure::from).collect(),
            anchors,
        }
    }
}
impl From<&FilterSnapshot> for FilterStateDto {
    fn from(v: &FilterSnapshot) -> Self {
        debug_assert!(v.local_area.is_none(), "exports are dense");
        Self {
            mean: twin(v.mean.clone()),
            covariance_lower: twin(v.covariance_lower.clone()),
            landmarks: twin(v.landmarks.clone()),
            next_auto_id: twin(v.next_auto_id),
            provisional: twin(v.provisional.clone()),
            stats: twin(v.stats.clone()),
            clones: twin(v.clones.clone()),
            gate_records: v.gate_records.iter().map(GateRecordDto::from).collect(),
            held_closures: v.held_closures.iter().map(HeldClosureDto::from).collect(),
            anchors: v.anchors.clone(),
        }
    }
}
twin_struct!(LandmarkStateDto <=> Landmark {
    id, observations, evidence, label, first_estimate, anchor,
});
twin_struct!(HeldClosureDto <=> HeldClosure { robot, landmark, scans_left, at });
twin_struct!(FilterStatsDto <=> FilterStats {
    steps, updates, created, provisional, rejected, rejected_outlier, ambiguous, pruned,
    refused_controls, nis_sum, nis_count,
});
twin_struct!(CloneRingDto <=> CloneRing { clock, last, next, filled });
twin_struct!(SeqRunsDto <=> SeqRuns { runs });
twin_struct!(ExportPoseDto <=> Pose2 { x, y, theta });
twin_struct!(ExportPointDto <=> TrajectoryPoint { index, robot, seq, stamp, elapsed, pose });
twin_struct!(KeyframeDto <=> KeyframeRecord { robot, index, stamp, slot, filtered, retired });
twin_struct!(FleetProgressDto <=> FleetProgress { robots, watermark, pending, accepted });
twin_struct!(RobotProgressDto <=> RobotProgress { seq, stamp, applied_seq, applied_stamp });
twin_struct!(PendingStepDto <=> StepInput {
    robot, seq, stamp, control, observations, robot_sightings,
});
twin_struct!(PendingObservationDto <=> Observation { range, bearing, landmark, signature });
twin_struct!(PendingRobotSightingDto <=> RobotSighting { robot, range, bearing });

impl From<ProvisionalDto> for Provisional {
    fn from(p: ProvisionalDto) -> Self {
        let ProvisionalDto {
            id,
            position,
            covariance,
            sightings,
            last_seen,
            misses,
            label,
            dormant,
        } = p;
        Self {
            id: id.into(),
            position: Vector2::from(position),
            covariance: Matrix2::from_column_slice(&covariance),
            sightings,
            last_seen,
            misses,
            label,
            dormant,
        }
    }
}

impl From<&Provisional> for ProvisionalDto {
    fn from(p: &Provisional) -> Self {
        let Provisional {
            id,
            position,
            covariance,
            sightings,
            last_seen,
            misses,
            label,
            dormant,
        } = p;
        let c = covariance.as_slice();
        Self {
            id: id.to_string(),
            position: [position.x, position.y],
            covariance: [c[0], c[1], c[2], c[3]],
            sightings: *sightings,
            last_seen: *last_seen,
            misses: *misses,
            label: *label,
            dormant: *dormant,
        }
    }
}

impl From<DurationDto> for Duration {
    fn from(d: DurationDto) -> Self {
        // As serde reads a Duration: nanoseconds beyond a second carry into the seconds.
        Duration::from_secs(d.secs).saturating_add(Duration::from_nanos(u64::from(d.nanos)))
    }
}

impl From<&Duration> for DurationDto {
    fn from(d: &Duration) -> Self {
        Self {
            secs: d.as_secs(),
            nanos: d.subsec_nanos(),
        }
    }
}

impl From<PendingControlDto> for Control {
    fn from(c: PendingControlDto) -> Self {
        match c {
            PendingControlDto::Velocity { v, w, dt } => Control::Velocity { v, w, dt },
            PendingControlDto::Odometry {
                rot1,
                trans,
                rot2,
                dt,
            } => Control::Odometry {
                rot1,
                trans,
                rot2,
                dt,
            },
            PendingControlDto::Ackermann { speed, steer, dt } => {
                Control::Ackermann { speed, steer, dt }
            }
        }
    }
}

impl From<&Control> for PendingControlDto {
    fn from(c: &Control) -> Self {
        match *c {
            Control::Velocity { v, w, dt } => Self::Velocity { v, w, dt },
            Control::Odometry {
                rot1,
                trans,
                rot2,
                dt,
            } => Self::Odometry {
                rot1,
                trans,
                rot2,
                dt,
            },
            Control::Ackermann { speed, steer, dt } => Self::Ackermann { speed, steer, dt },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A state that uses every part of the layout: a fleet with queued steps of every control
    /// kind, a smoother's keyframes, provisional features, remembered seqs.
    fn rich() -> Checkpoint {
        let pose = |x: f64| Pose2::new(x, -x / 3.0, 0.1 * x);
        let runs = |a: u64, b: u64| SeqRuns {
            runs: VecDeque::from([(0, a), (a + 2, b)]),
        };
        Checkpoint {
            filter: rich_filter(),
            last_seq: Some(12),
            applied_seqs: Some(runs(5, 12)),
            last_stamp: Some(3.0),
            version: 13,
            batches: 14,
            steps_applied: 12,
            steps_duplicate: 2,
            apply_time_total: Duration::new(1, 250),
            apply_time_max_step: Duration::from_micros(1500),
            next_index: 15,
            trajectory: vec![TrajectoryPoint {
                index: 14,
                robot: 1,
                seq: Some(12),
                stamp: None,
                elapsed: 0.0,
                pose: pose(1.0),
            }],
            fleet: Some(rich_fleet(runs)),
            keyframes: vec![KeyframeRecord {
                robot: 0,
                index: 13,
                stamp: Some(2.75),
                slot: 1,
                filtered: pose(2.0),
                retired: Some(pose(3.0)),
            }],
        }
    }

    /// The filter part of [`rich`]: two landmarks (one labelled), a provisional feature,
    /// every counter set, two keyframe rings.
    fn rich_filter() -> FilterSnapshot {
        FilterSnapshot {
            local_area: None,
            gate_records: Vec::new(),
            held_closures: Vec::new(),
            anchors: Vec::new(),
            mean: vec![0.1, 0.2, 0.3, 1.0 / 3.0, 2.0, 3.0, 4.0, 5.0],
            covariance_lower: (0..36).map(|k| f64::from(k) * 1e-3 + 1e-17).collect(),
            landmarks: vec![
                Landmark {
                    id: "L7".into(),
                    observations: 3,
                    evidence: 2.5,
                    label: Some(2.0),
                    first_estimate: Some([4.0, 5.0]),
                    anchor: None,
                },
                Landmark {
                    id: "tree".into(),
                    observations: 1,
                    evidence: 1.0,
                    label: None,
                    first_estimate: None,
                    anchor: None,
                },
            ],
            next_auto_id: 8,
            provisional: vec![Provisional {
                id: "L8".into(),
                position: Vector2::new(7.0, -1.0),
                covariance: Matrix2::new(0.5, 0.125, 0.125, 0.25),
                sightings: 2,
                last_seen: 11,
                misses: 1,
                label: Some(1.0),
                dormant: false,
            }],
            stats: FilterStats {
                steps: 12,
                updates: 9,
                created: 2,
                provisional: 3,
                rejected: 4,
                rejected_outlier: 1,
                ambiguous: 5,
                pruned: 6,
                refused_controls: 7,
                nis_sum: 8.125,
                nis_count: 9,
            },
            clones: vec![
                CloneRing {
                    clock: 2.5,
                    last: 2.0,
                    next: 1,
                    filled: 2,
                },
                CloneRing::default(),
            ],
        }
    }

    /// The fleet part of [`rich`]: two robots' progress, three pending steps (one per motion
    /// model), each robot's accepted seqs.
    fn rich_fleet(runs: impl Fn(u64, u64) -> SeqRuns) -> FleetProgress {
        let step = |robot: usize, seq: u64, control: Control| StepInput {
            robot,
            seq: Some(seq),
            stamp: Some(seq as f64 * 0.25),
            control: Some(control),
            observations: vec![
                Observation {
                    range: 1.5,
                    bearing: -0.25,
                    landmark: Some("L7".into()),
                    signature: Some(2.0),
                },
                Observation {
                    range: 4.0,
                    bearing: 1.0 / 3.0,
                    landmark: None,
                    signature: None,
                },
            ],
            robot_sightings: vec![RobotSighting {
                robot: 1 - robot,
                range: 2.0,
                bearing: 0.5,
            }],
        };
        FleetProgress {
            robots: vec![
                RobotProgress {
                    seq: Some(12),
                    stamp: Some(3.0),
                    applied_seq: Some(10),
                    applied_stamp: Some(2.5),
                },
                RobotProgress::default(),
            ],
            watermark: Some(2.5),
            pending: vec![
                step(
                    0,
                    11,
                    Control::Velocity {
                        v: 1.0,
                        w: 0.1,
                        dt: 0.25,
                    },
                ),
                step(
                    1,
                    12,
                    Control::Odometry {
                        rot1: 0.1,
                        trans: 0.5,
                        rot2: -0.1,
                        dt: 0.25,
                    },
                ),
                step(
                    0,
                    13,
                    Control::Ackermann {
                        speed: 2.0,
                        steer: 0.05,
                        dt: 0.25,
                    },
                ),
            ],
            accepted: vec![runs(3, 12), SeqRuns::default()],
        }
    }

    /// The layout version 1 pins (`api/export-v1-state.json`, written by slamd before the
    /// export had a type of its own): what is exported today, and what import reads.
    const V1: &str = include_str!("../../api/export-v1-state.json");

    #[test]
    fn the_state_is_written_in_the_v1_layout() {
        let written = serde_json::to_value(ExportStateDto::from(&rich())).unwrap();
        let pinned: serde_json::Value = serde_json::from_str(V1).unwrap();
        assert_eq!(written, pinned);
    }

    #[test]
    fn a_v1_state_imports_exactly() {
        let read: ExportStateDto = serde_json::from_str(V1).unwrap();
        assert_eq!(Checkpoint::from(read), rich());
    }

    /// The observability-constrained linearisation's anchors go out and come back; without
    /// them the export is the v1 layout above.
    #[test]
    fn anchors_survive_an_export() {
        let mut c = rich();
        c.filter.anchors = vec![[0.5, -0.25], [1.0 / 3.0, 2.0]];
        c.filter.landmarks[0].anchor = Some([4.5, 5.25]);
        let json = serde_json::to_string(&ExportStateDto::from(&c)).unwrap();
        let read: ExportStateDto = serde_json::from_str(&json).unwrap();
        assert_eq!(Checkpoint::from(read), c);
    }

    #[test]
    fn durations_carry_excess_nanoseconds_like_serde() {
        let d = Duration::from(DurationDto {
            secs: 1,
            nanos: 2_500_000_000,
        });
        assert_eq!(d, Duration::new(3, 500_000_000));
    }
}
