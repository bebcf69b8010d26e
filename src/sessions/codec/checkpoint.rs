//! Checkpoint records (a session's whole state after some batch, but its trajectory) and the
//! trajectory segments written beside them.

use nalgebra::{Matrix2, Vector2};

use super::{Dec, DecodeError, Enc, CHECKPOINT, POINTS, POINTS_WITHOUT_ELAPSED};
use crate::sessions::seqs::SeqRuns;
use crate::sessions::session::{
    Checkpoint, FleetProgress, KeyframeRecord, RobotProgress, TrajectoryPoint,
};
use crate::slam::filter::local_area::LocalAreaSnapshot;
use crate::slam::{
    CloneRing, FilterSnapshot, FilterStats, GateRecord, HeldClosure, Landmark, LandmarkId,
    Provisional,
};

/// Flag: a multi-robot session (its ordering state follows).
const MULTI: u8 = 1;
/// Flag: a smoother (its keyframe rings and records follow).
const SMOOTHED: u8 = 2;
/// Flag: the local-area mode inside an area (the area follows); clear in records written
/// before the mode existed.
const LOCAL_AREA: u8 = 4;
/// Flag: per-robot gate records (`gate_consensus` on; they follow, last); clear in records
/// written before the option existed and without it.
const GATE_RECORDS: u8 = 8;
/// Flag: some provisional features are dormant anchors (tentative initiation; their indices
/// in the provisional list follow, last); clear in records written before they existed and
/// while none is dormant, so those records are unchanged.
const DORMANT: u8 = 16;
/// Flag: sightings held back as unconfirmed loop closures (tentative initiation; they follow
/// the dormant marks, last); clear in records written before the rule existed and while none
/// is held, so those records are unchanged.
const HELD_CLOSURES: u8 = 32;
/// Flag: per-robot anchors (the observability-constrained linearisation; they follow the held
/// closures, last); clear in records written before it existed and with any other
/// linearisation, so those records are unchanged.
const ANCHORS: u8 = 64;

/// A landmark's optional positions, as bits of the byte before them: its first estimate
/// (the only bit in records written before anchors existed), then its anchor.
const FIRST_ESTIMATE_BIT: u8 = 1;
/// See [`FIRST_ESTIMATE_BIT`].
const ANCHOR_BIT: u8 = 2;

/// Encodes a checkpoint without its trajectory: the store keeps trajectory points in segments
/// written once each (see [`encode_points`]), so a checkpoint's size does not grow with the
/// length of the robot's history.
pub(crate) fn encode_checkpoint(c: &Checkpoint) -> Vec<u8> {
    let Checkpoint {
        filter,
        last_seq,
        applied_seqs,
        last_stamp,
        version,
        batches,
        steps_applied,
        steps_duplicate,
        apply_time_total,
        apply_time_max_step,
        next_index,
        trajectory: _,
        fleet,
        keyframes,
    } = c;
    let smoothed = !filter.clones.is_empty();
    let dormant: Vec<usize> = (filter.provisional.iter().enumerate())
        .filter_map(|(k, p)| p.dormant.then_some(k))
        .collect();
    let mut e = Enc::with_capacity(256 + 8 * (filter.mean.len() + filter.covariance_lower.len()));
    e.u8(CHECKPOINT);
    e.filter_state(filter);
    e.opt_u64(*last_seq);
    e.opt_f64(*last_stamp);
    e.u64(*version);
    e.u64(*batches);
    e.u64(*steps_applied);
    e.u64(*steps_duplicate);
    e.duration(*apply_time_total);
    e.duration(*apply_time_max_step);
    e.u64(*next_index);
    e.u8(if fleet.is_some() { MULTI } else { 0 }
        | if smoothed { SMOOTHED } else { 0 }
        | if filter.local_area.is_some() {
            LOCAL_AREA
        } else {
            0
        }
        | if filter.gate_records.is_empty() {
            0
        } else {
            GATE_RECORDS
        }
        | if dormant.is_empty() { 0 } else { DORMANT }
        | if filter.held_closures.is_empty() {
            0
        } else {
            HELD_CLOSURES
        }
        | if filter.anchors.is_empty() {
            0
        } else {
            ANCHORS
        });
    if let Some(fleet) = fleet {
        e.fleet_progress(fleet);
    }
    if smoothed {
        e.smoothing(&filter.clones, keyframes);
    }
    if fleet.is_none() {
        match applied_seqs {
            Some(runs) => e.runs(runs),
            None => e.runs(&SeqRuns::upto(*last_seq)),
        }
    }
    if let Some(area) = &filter.local_area {
        e.local_area(area);
    }
    if !filter.gate_records.is_empty() {
        e.gate_records(&filter.gate_records);
    }
    if !dormant.is_empty() {
        e.len(dormant.len());
        for k in dormant {
            e.len(k);
        }
    }
    if !filter.held_closures.is_empty() {
        e.held_closures(&filter.held_closures);
    }
    if !filter.anchors.is_empty() {
        e.len(filter.anchors.len());
        for [x, y] in &filter.anchors {
            e.f64(*x);
            e.f64(*y);
        }
    }
    e.buf
}

/// Decodes [`encode_checkpoint`]'s output (with an empty trajectory).
pub(crate) fn decode_checkpoint(buf: &[u8]) -> Result<Checkpoint, DecodeError> {
    let mut d = Dec::new(buf);
    d.format(CHECKPOINT)?;
    let mut filter = d.filter_state()?;
    let last_seq = d.opt_u64()?;
    let last_stamp = d.opt_f64()?;
    let version = d.u64()?;
    let batches = d.u64()?;
    let steps_applied = d.u64()?;
    let steps_duplicate = d.u64()?;
    let apply_time_total = d.duration()?;
    let apply_time_max_step = d.duration()?;
    let next_index = d.u64()?;
    let flags =
        d.flags(MULTI | SMOOTHED | LOCAL_AREA | GATE_RECORDS | DORMANT | HELD_CLOSURES | ANCHORS)?;
    let fleet = if flags & MULTI != 0 {
        Some(d.fleet_progress()?)
    } else {
        None
    };
    let (clones, keyframes) = if flags & SMOOTHED != 0 {
        d.smoothing()?
    } else {
        (Vec::new(), Vec::new())
    };
    let applied_seqs = if fleet.is_none() {
        Some(d.runs()?)
    } else {
        None
    };
    if flags & LOCAL_AREA != 0 {
        filter.local_area = Some(Box::new(d.local_area()?));
    }
    if flags & GATE_RECORDS != 0 {
        filter.gate_records = d.gate_records()?;
    }
    if flags & DORMANT != 0 {
        for _ in 0..d.count(4)? {
            let k = d.u32()? as usize;
            match filter.provisional.get_mut(k) {
                Some(p) => p.dormant = true,
                None => return d.err("a dormant mark past the provisional list"),
            }
        }
    }
    if flags & HELD_CLOSURES != 0 {
        filter.held_closures = d.held_closures()?;
    }
    if flags & ANCHORS != 0 {
        let n = d.count(16)?;
        filter.anchors = (0..n)
            .map(|_| Ok([d.f64()?, d.f64()?]))
            .collect::<Result<_, DecodeError>>()?;
    }
    d.end()?;
    filter.clones = clones;
    Ok(Checkpoint {
        filter,
        last_seq,
        applied_seqs,
        last_stamp,
        version,
        batches,
        steps_applied,
        steps_duplicate,
        apply_time_total,
        apply_time_max_step,
        next_index,
        trajectory: Vec::new(),
        fleet,
        keyframes,
    })
}

impl Enc {
    /// A fleet's ordering state: each robot's progress, the watermark, the held steps and
    /// each robot's accepted seqs.
    fn fleet_progress(&mut self, fleet: &FleetProgress) {
        let FleetProgress {
            robots,
            watermark,
            pending,
            accepted,
        } = fleet;
        self.len(robots.len());
        for r in robots {
            let RobotProgress {
                seq,
                stamp,
                applied_seq,
                applied_stamp,
            } = r;
            self.opt_u64(*seq);
            self.opt_f64(*stamp);
            self.opt_u64(*applied_seq);
            self.opt_f64(*applied_stamp);
        }
        self.opt_f64(*watermark);
        self.steps(pending);
        for (k, r) in robots.iter().enumerate() {
            match accepted.get(k) {
                Some(runs) => self.runs(runs),
                None => self.runs(&SeqRuns::upto(r.seq)),
            }
        }
    }

    /// The smoother's part: each robot's keyframe ring and the keyframe records.
    fn smoothing(&mut self, clones: &[CloneRing], keyframes: &[KeyframeRecord]) {
        self.len(clones.len());
        for r in clones {
            let CloneRing {
                clock,
                last,
                next,
                filled,
            } = r;
            self.f64(*clock);
            self.f64(*last);
            self.u64(*next as u64);
            self.u64(*filled as u64);
        }
        self.len(keyframes.len());
        for k in keyframes {
            let KeyframeRecord {
                robot,
                index,
                stamp,
                slot,
                filtered,
                retired,
            } = k;
            self.len(*robot);
            self.u64(*index);
            self.opt_f64(*stamp);
            self.len(*slot);
            self.pose(filtered);
            match retired {
                None => self.u8(0),
                Some(p) => {
                    self.u8(1);
                    self.pose(p);
                }
            }
        }
    }

    fn held_closures(&mut self, held: &[HeldClosure]) {
        self.len(held.len());
        for HeldClosure {
            robot,
            landmark,
            scans_left,
            at,
        } in held
        {
            self.len(*robot);
            self.str(landmark);
            self.u32(*scans_left);
            self.f64(at[0]);
            self.f64(at[1]);
        }
    }

    fn gate_records(&mut self, records: &[GateRecord]) {
        self.len(records.len());
        for GateRecord {
            clock,
            refused,
            overrides,
        } in records
        {
            self.f64(*clock);
            self.len(refused.len());
            for (t, name) in refused {
                self.f64(*t);
                self.str(name);
            }
            self.u64(*overrides);
        }
    }

    /// The filter's part of a checkpoint: mean, covariance, landmarks, provisional features,
    /// counters (its keyframe rings go with the smoother's part).
    fn filter_state(&mut self, f: &FilterSnapshot) {
        let FilterSnapshot {
            mean,
            covariance_lower,
            landmarks,
            next_auto_id,
            provisional,
            stats,
            clones: _,
            local_area: _,
            gate_records: _,
            held_closures: _,
            anchors: _,
        } = f;
        let e = self;
        e.f64s(mean);
        e.f64s(covariance_lower);
        e.landmarks(landmarks);
        e.u64(*next_auto_id);
        e.len(provisional.len());
        for p in provisional {
            let Provisional {
                id,
                position,
                covariance,
                sightings,
                last_seen,
                misses,
                label,
                dormant: _,
            } = p;
            e.str(id);
            e.f64(position.x);
            e.f64(position.y);
            for x in covariance.as_slice() {
                e.f64(*x);
            }
            e.u32(*sightings);
            e.u64(*last_seen);
            e.u32(*misses);
            e.opt_f64(*label);
        }
        let FilterStats {
            steps,
            updates,
            created,
            provisional,
            rejected,
            rejected_outlier,
            ambiguous,
            pruned,
            refused_controls,
            nis_sum,
            nis_count,
        } = stats;
        for x in [
            steps,
            updates,
            created,
            provisional,
            rejected,
            rejected_outlier,
            ambiguous,
            pruned,
            refused_controls,
        ] {
            e.u64(*x);
        }
        e.f64(*nis_sum);
        e.u64(*nis_count);
    }
}

impl Enc {
    fn landmarks(&mut self, landmarks: &[Landmark]) {
        let e = self;
        e.len(landmarks.len());
        for l in landmarks {
            let Landmark {
                id,
                observations,
                evidence,
                label,
                first_estimate,
                anchor,
            } = l;
            e.str(id);
            e.u64(*observations);
            e.f64(*evidence);
            e.opt_f64(*label);
            e.u8(if first_estimate.is_some() {
                FIRST_ESTIMATE_BIT
            } else {
                0
            } | if anchor.is_some() { ANCHOR_BIT } else { 0 });
            for [x, y] in first_estimate.iter().chain(anchor) {
                e.f64(*x);
                e.f64(*y);
            }
        }
    }

    /// State indices or slots, `None` as `u64::MAX`.
    fn indices(&mut self, v: impl ExactSizeIterator<Item = Option<usize>>) {
        self.len(v.len());
        for i in v {
            self.u64(i.map_or(u64::MAX, |i| i as u64));
        }
    }

    /// The local area of a filter checkpointed inside one.
    fn local_area(&mut self, a: &LocalAreaSnapshot) {
        let LocalAreaSnapshot {
            full_mean,
            full_covariance_lower,
            full_landmarks,
            entry_rows,
            entry_slots,
            origin,
            slot_origin,
            phi,
            psi,
            theta,
            center,
        } = a;
        self.f64s(full_mean);
        self.f64s(full_covariance_lower);
        self.landmarks(full_landmarks);
        self.indices(entry_rows.iter().map(|&i| Some(i)));
        self.indices(entry_slots.iter().map(|&i| Some(i)));
        self.indices(origin.iter().copied());
        self.indices(slot_origin.iter().copied());
        self.f64s(phi);
        self.f64s(psi);
        self.f64s(theta);
        self.f64(center[0]);
        self.f64(center[1]);
    }
}

impl Dec<'_> {
    /// [`Enc::fleet_progress`]'s output.
    fn fleet_progress(&mut self) -> Result<FleetProgress, DecodeError> {
        let n = self.count(4)?;
        let mut robots = Vec::with_capacity(n);
        for _ in 0..n {
            robots.push(RobotProgress {
                seq: self.opt_u64()?,
                stamp: self.opt_f64()?,
                applied_seq: self.opt_u64()?,
                applied_stamp: self.opt_f64()?,
            });
        }
        let watermark = self.opt_f64()?;
        let pending = self.steps()?;
        let accepted = robots
            .iter()
            .map(|_| self.runs())
            .collect::<Result<_, _>>()?;
        Ok(FleetProgress {
            robots,
            watermark,
            pending,
            accepted,
        })
    }

    /// [`Enc::smoothing`]'s output.
    #[allow(clippy::type_complexity)]
    fn smoothing(&mut self) -> Result<(Vec<CloneRing>, Vec<KeyframeRecord>), DecodeError> {
        let n = self.count(32)?;
        let mut clones = Vec::with_capacity(n);
        for _ in 0..n {
            clones.push(CloneRing {
                clock: self.f64()?,
                last: self.f64()?,
                next: usize::try_from(self.u64()?).unwrap_or(usize::MAX),
                filled: usize::try_from(self.u64()?).unwrap_or(usize::MAX),
            });
        }
        let n = self.count(38)?;
        let mut keyframes = Vec::with_capacity(n);
        for _ in 0..n {
            keyframes.push(KeyframeRecord {
                robot: self.u32()? as usize,
                index: self.u64()?,
                stamp: self.opt_f64()?,
                slot: self.u32()? as usize,
                filtered: self.pose()?,
                retired: if self.bool()? {
                    Some(self.pose()?)
                } else {
                    None
                },
            });
        }
        Ok((clones, keyframes))
    }

    /// [`Enc::filter_state`]'s output, with no keyframe rings yet.
    fn filter_state(&mut self) -> Result<FilterSnapshot, DecodeError> {
        let d = self;
        let mean = d.f64s()?;
        let covariance_lower = d.f64s()?;
        let landmarks = d.landmarks()?;
        let next_auto_id = d.u64()?;
        let n = d.count(69)?;
        let mut provisional = Vec::with_capacity(n);
        for _ in 0..n {
            let id = d.str()?.into();
            let position = Vector2::new(d.f64()?, d.f64()?);
            let mut c = [0.0; 4];
            for x in &mut c {
                *x = d.f64()?;
            }
            provisional.push(Provisional {
                id,
                position,
                covariance: Matrix2::from_column_slice(&c),
                sightings: d.u32()?,
                last_seen: d.u64()?,
                misses: d.u32()?,
                label: d.opt_f64()?,
                dormant: false,
            });
        }
        let stats = FilterStats {
            steps: d.u64()?,
            updates: d.u64()?,
            created: d.u64()?,
            provisional: d.u64()?,
            rejected: d.u64()?,
            rejected_outlier: d.u64()?,
            ambiguous: d.u64()?,
            pruned: d.u64()?,
            refused_controls: d.u64()?,
            nis_sum: d.f64()?,
            nis_count: d.u64()?,
        };
        Ok(FilterSnapshot {
            mean,
            covariance_lower,
            landmarks,
            next_auto_id,
            provisional,
            stats,
            clones: Vec::new(),
            local_area: None,
            gate_records: Vec::new(),
            held_closures: Vec::new(),
            anchors: Vec::new(),
        })
    }

    fn held_closures(&mut self) -> Result<Vec<HeldClosure>, DecodeError> {
        // Each is at least its robot, name length, scans and two coordinates.
        let n = self.count(28)?;
        let mut out = Vec::with_capacity(n);
        for _ in 0..n {
            out.push(HeldClosure {
                robot: self.u32()? as usize,
                landmark: LandmarkId::from(self.str()?),
                scans_left: self.u32()?,
                at: [self.f64()?, self.f64()?],
            });
        }
        Ok(out)
    }

    fn gate_records(&mut self) -> Result<Vec<GateRecord>, DecodeError> {
        // A record is at least its clock, length and count; a refusal its time and name length.
        let n = self.count(20)?;
        let mut out = Vec::with_capacity(n);
        for _ in 0..n {
            let clock = self.f64()?;
            let m = self.count(12)?;
            let mut refused = Vec::with_capacity(m);
            for _ in 0..m {
                let t = self.f64()?;
                refused.push((t, LandmarkId::from(self.str()?)));
            }
            let overrides = self.u64()?;
            out.push(GateRecord {
                clock,
                refused,
                overrides,
            });
        }
        Ok(out)
    }

    fn landmarks(&mut self) -> Result<Vec<Landmark>, DecodeError> {
        let d = self;
        let n = d.count(21)?;
        let mut landmarks = Vec::with_capacity(n);
        for _ in 0..n {
            let mut l = Landmark {
                id: d.str()?.into(),
                observations: d.u64()?,
                evidence: d.f64()?,
                label: d.opt_f64()?,
                first_estimate: None,
                anchor: None,
            };
            let bits = d.flags(FIRST_ESTIMATE_BIT | ANCHOR_BIT)?;
            if bits & FIRST_ESTIMATE_BIT != 0 {
                l.first_estimate = Some([d.f64()?, d.f64()?]);
            }
            if bits & ANCHOR_BIT != 0 {
                l.anchor = Some([d.f64()?, d.f64()?]);
            }
            landmarks.push(l);
        }
        Ok(landmarks)
    }

    /// [`Enc::indices`]'s output.
    fn indices(&mut self) -> Result<Vec<Option<usize>>, DecodeError> {
        let n = self.count(8)?;
        (0..n)
            .map(|_| {
                let v = self.u64()?;
                Ok((v != u64::MAX).then(|| usize::try_from(v).unwrap_or(usize::MAX)))
            })
            .collect()
    }

    /// [`Enc::local_area`]'s output.
    fn local_area(&mut self) -> Result<LocalAreaSnapshot, DecodeError> {
        let d = self;
        let full_mean = d.f64s()?;
        let full_covariance_lower = d.f64s()?;
        let full_landmarks = d.landmarks()?;
        let all = |v: Vec<Option<usize>>| v.into_iter().map(|i| i.unwrap_or(usize::MAX)).collect();
        let entry_rows = all(d.indices()?);
        let entry_slots = all(d.indices()?);
        let origin = d.indices()?;
        let slot_origin = d.indices()?;
        Ok(LocalAreaSnapshot {
            full_mean,
            full_covariance_lower,
            full_landmarks,
            entry_rows,
            entry_slots,
            origin,
            slot_origin,
            phi: d.f64s()?,
            psi: d.f64s()?,
            theta: d.f64s()?,
            center: [d.f64()?, d.f64()?],
        })
    }
}

/// Encodes trajectory points.
pub(crate) fn encode_points<'a>(
    points: impl ExactSizeIterator<Item = &'a TrajectoryPoint>,
) -> Vec<u8> {
    let mut e = Enc::with_capacity(8 + 54 * points.len());
    e.u8(POINTS);
    e.len(points.len());
    for p in points {
        let TrajectoryPoint {
            index,
            robot,
            seq,
            stamp,
            elapsed,
            pose,
        } = p;
        e.u64(*index);
        e.len(*robot);
        e.opt_u64(*seq);
        e.opt_f64(*stamp);
        e.f64(*elapsed);
        e.pose(pose);
    }
    e.buf
}

/// Decodes [`encode_points`]'s output, or a segment written before points carried their
/// elapsed time (which then reads as 0).
pub(crate) fn decode_points(buf: &[u8]) -> Result<Vec<TrajectoryPoint>, DecodeError> {
    let mut d = Dec::new(buf);
    let with_elapsed = buf.first() == Some(&POINTS);
    d.format(if with_elapsed {
        POINTS
    } else {
        POINTS_WITHOUT_ELAPSED
    })?;
    let n = d.count(if with_elapsed { 46 } else { 38 })?;
    let mut points = Vec::with_capacity(n);
    for _ in 0..n {
        points.push(TrajectoryPoint {
            index: d.u64()?,
            robot: d.u32()? as usize,
            seq: d.opt_u64()?,
            stamp: d.opt_f64()?,
            elapsed: if with_elapsed { d.f64()? } else { 0.0 },
            pose: d.pose()?,
        });
    }
    d.end()?;
    Ok(points)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sessions::session::StepInput;
    use crate::slam::Pose2;

    fn state(multi: bool, smoothed: bool) -> Checkpoint {
        let runs = SeqRuns {
            runs: [(0, 3), (5, 9)].into_iter().collect(),
        };
        let pose = Pose2::new(1.0, -2.0, 0.25);
        Checkpoint {
            filter: FilterSnapshot {
                mean: vec![0.0, -0.0, f64::MIN_POSITIVE, 4.0, 5.0],
                covariance_lower: (0..15).map(|k| f64::from(k) / 7.0).collect(),
                landmarks: vec![Landmark {
                    id: "tree ñ".into(),
                    observations: 4,
                    evidence: 1.5,
                    label: Some(2.0),
                    first_estimate: Some([4.0, 5.0]),
                    anchor: None,
                }],
                next_auto_id: 3,
                provisional: vec![Provisional {
                    id: "L3".into(),
                    position: Vector2::new(1.0, 2.0),
                    covariance: Matrix2::new(1.0, 0.5, 0.5, 2.0),
                    sightings: 1,
                    last_seen: 7,
                    misses: 0,
                    label: None,
                    dormant: false,
                }],
                stats: FilterStats {
                    steps: 9,
                    nis_sum: 1.0 / 3.0,
                    ..FilterStats::default()
                },
                clones: if smoothed {
                    vec![CloneRing {
                        clock: 2.0,
                        last: 1.5,
                        next: 1,
                        filled: 2,
                    }]
                } else {
                    Vec::new()
                },
                local_area: None,
                gate_records: Vec::new(),
                held_closures: Vec::new(),
                anchors: Vec::new(),
            },
            last_seq: Some(9),
            applied_seqs: (!multi).then(|| runs.clone()),
            last_stamp: Some(2.25),
            version: 10,
            batches: 11,
            steps_applied: 9,
            steps_duplicate: 1,
            apply_time_total: std::time::Duration::new(2, 5),
            apply_time_max_step: std::time::Duration::from_micros(7),
            next_index: 10,
            trajectory: Vec::new(),
            fleet: multi.then(|| FleetProgress {
                robots: vec![RobotProgress {
                    seq: Some(9),
                    stamp: Some(2.25),
                    applied_seq: Some(8),
                    applied_stamp: Some(2.0),
                }],
                watermark: Some(2.0),
                pending: vec![StepInput {
                    robot: 0,
                    seq: Some(9),
                    stamp: Some(2.25),
                    control: None,
                    observations: Vec::new(),
                    robot_sightings: Vec::new(),
                }],
                accepted: vec![runs],
            }),
            keyframes: if smoothed {
                vec![KeyframeRecord {
                    robot: 0,
                    index: 8,
                    stamp: None,
                    slot: 1,
                    filtered: pose,
                    retired: Some(pose),
                }]
            } else {
                Vec::new()
            },
        }
    }

    #[test]
    fn checkpoints_round_trip_in_every_shape() {
        for (multi, smoothed) in [(false, false), (true, false), (false, true), (true, true)] {
            let c = state(multi, smoothed);
            let b = encode_checkpoint(&c);
            assert_eq!(b[0], CHECKPOINT);
            assert_eq!(
                decode_checkpoint(&b).expect("decodes"),
                c,
                "{multi} {smoothed}"
            );
            for cut in [0, 1, b.len() / 2, b.len() - 1] {
                assert!(decode_checkpoint(&b[..cut]).is_err(), "cut at {cut}");
            }
        }
    }

    /// Every shape of checkpoint encodes to the exact bytes it had before the encoder was
    /// split into parts: stores hold this format, so a refactor must not move a byte.
    #[test]
    fn checkpoints_keep_their_exact_bytes() {
        let sums: Vec<(usize, u32)> = [(false, false), (true, false), (false, true), (true, true)]
            .into_iter()
            .map(|(multi, smoothed)| {
                let b = encode_checkpoint(&state(multi, smoothed));
                (b.len(), crate::sessions::journal::crc(&[&b]))
            })
            .collect();
        assert_eq!(
            sums,
            vec![
                (524, 3_977_300_016),
                (608, 482_865_375),
                (630, 213_307_201),
                (714, 461_864_776)
            ],
            "the record format moved"
        );
    }

    /// A checkpoint taken inside a local area (the area as it stands) round-trips.
    #[test]
    fn a_local_area_round_trips() {
        use crate::slam::filter::local_area::LocalAreaSnapshot;
        let mut c = state(false, false);
        c.filter.local_area = Some(Box::new(LocalAreaSnapshot {
            full_mean: vec![0.5, 1.5, 2.5],
            full_covariance_lower: vec![1.0, 0.1, 0.2, 2.0, 0.3, 3.0],
            full_landmarks: c.filter.landmarks.clone(),
            entry_rows: vec![0, 2],
            entry_slots: vec![0],
            origin: vec![Some(0), None, Some(2)],
            slot_origin: vec![None, Some(0)],
            phi: (0..6).map(f64::from).collect(),
            psi: vec![1.0, 0.5, 0.5, 2.0],
            theta: vec![0.25, -0.75],
            center: [3.0, -4.0],
        }));
        let b = encode_checkpoint(&c);
        assert_eq!(decode_checkpoint(&b).expect("decodes"), c);
        assert!(decode_checkpoint(&b[..b.len() - 1]).is_err());
    }

    /// A checkpoint of a session with the gate consensus rule carries each robot's refusals.
    #[test]
    fn gate_records_round_trip() {
        let mut c = state(true, true);
        c.filter.gate_records = vec![
            GateRecord {
                clock: 12.5,
                refused: vec![(12.0, "L6".into()), (12.25, "tree ñ".into())],
                overrides: 7,
            },
            GateRecord::default(),
        ];
        let b = encode_checkpoint(&c);
        assert_eq!(decode_checkpoint(&b).expect("decodes"), c);
        for cut in [b.len() - 1, b.len() - 9] {
            assert!(decode_checkpoint(&b[..cut]).is_err(), "cut at {cut}");
        }
    }

    /// Held loop closures come last (after the gate records and dormant marks); a checkpoint
    /// without one is the record it was before they existed.
    #[test]
    fn held_closures_round_trip() {
        let plain = encode_checkpoint(&state(true, true));
        let mut c = state(true, true);
        c.filter.gate_records = vec![GateRecord::default(), GateRecord::default()];
        c.filter.provisional[0].dormant = true;
        c.filter.held_closures = vec![
            HeldClosure {
                robot: 1,
                landmark: "tree ñ".into(),
                scans_left: 2,
                at: [3.25, -1.5],
            },
            HeldClosure {
                robot: 0,
                landmark: "L6".into(),
                scans_left: 0,
                at: [0.0, 1e-9],
            },
        ];
        let b = encode_checkpoint(&c);
        assert_eq!(decode_checkpoint(&b).expect("decodes"), c);
        for cut in [b.len() - 1, b.len() - 8, b.len() - 30] {
            assert!(decode_checkpoint(&b[..cut]).is_err(), "cut at {cut}");
        }
        c.filter.held_closures.clear();
        c.filter.gate_records.clear();
        c.filter.provisional[0].dormant = false;
        assert_eq!(encode_checkpoint(&c), plain);
    }

    /// A checkpoint with dormant anchors marks them (after everything else), and one without
    /// is the record it was before they existed.
    #[test]
    fn dormant_marks_round_trip() {
        let plain = encode_checkpoint(&state(true, true));
        let mut c = state(true, true);
        let awake = c.filter.provisional[0].clone();
        c.filter.provisional.push(Provisional {
            id: "L4".into(),
            dormant: true,
            ..awake
        });
        c.filter.provisional[0].dormant = false;
        let b = encode_checkpoint(&c);
        let back = decode_checkpoint(&b).expect("decodes");
        assert_eq!(back, c);
        assert_eq!(
            back.filter
                .provisional
                .iter()
                .map(|p| p.dormant)
                .collect::<Vec<_>>(),
            [false, true]
        );
        c.filter.provisional[1].dormant = false;
        let without = encode_checkpoint(&c);
        assert_eq!(without.len() + 8, b.len(), "one count and one index");
        assert!(plain.len() < without.len());
        // A mark past the list is damage, not a panic.
        let mut bad = b.clone();
        let at = bad.len() - 4;
        bad[at..].copy_from_slice(&9u32.to_le_bytes());
        assert!(decode_checkpoint(&bad).is_err());
    }

    /// The observability-constrained linearisation's anchors: each landmark's beside its
    /// first estimate, the robots' last; a checkpoint without them is the record it was
    /// before they existed.
    #[test]
    fn anchors_round_trip() {
        let plain = encode_checkpoint(&state(true, true));
        let mut c = state(true, true);
        c.filter.anchors = vec![[0.5, -1.25], [1e-9, 3.0]];
        c.filter.landmarks[0].anchor = Some([4.5, 6.0]);
        let b = encode_checkpoint(&c);
        assert_eq!(decode_checkpoint(&b).expect("decodes"), c);
        assert_eq!(
            b.len(),
            plain.len() + 16 + 4 + 2 * 16,
            "one anchor, a count, two"
        );
        for cut in [b.len() - 1, b.len() - 8, b.len() - 33] {
            assert!(decode_checkpoint(&b[..cut]).is_err(), "cut at {cut}");
        }
        // An anchor without a first estimate (a landmark restored from before first
        // estimates were kept, then anchored) has its own bit.
        c.filter.landmarks[0].first_estimate = None;
        let b = encode_checkpoint(&c);
        assert_eq!(decode_checkpoint(&b).expect("decodes"), c);
        c.filter.anchors.clear();
        c.filter.landmarks[0].anchor = None;
        c.filter.landmarks[0].first_estimate = Some([4.0, 5.0]);
        assert_eq!(encode_checkpoint(&c), plain);
        // A landmark's position bits past the two known are damage, not a guess.
        let tag_at = plain
            .windows(17)
            .position(|w| w[0] == FIRST_ESTIMATE_BIT && w[1..9] == 4.0f64.to_le_bytes())
            .expect("the first estimate's tag");
        let mut bad = plain.clone();
        bad[tag_at] = 4;
        assert!(decode_checkpoint(&bad).is_err());
    }

    #[test]
    fn unknown_checkpoint_flags_are_refused() {
        let mut b = encode_checkpoint(&state(false, false));
        // A single robot's checkpoint ends with its flags and its two applied seq runs.
        let flags_at = b.len() - (4 + 2 * 16) - 1;
        assert_eq!(b[flags_at], 0);
        b[flags_at] = 128;
        assert_eq!(decode_checkpoint(&b).unwrap_err().what, "unknown flags");
    }

    #[test]
    fn points_round_trip_with_their_robot() {
        let points = vec![
            TrajectoryPoint {
                index: 0,
                robot: 2,
                seq: None,
                stamp: Some(0.5),
                elapsed: 0.0,
                pose: Pose2::new(1.0, 2.0, 3.0),
            },
            TrajectoryPoint {
                index: 1,
                robot: 0,
                seq: Some(4),
                stamp: None,
                elapsed: 1.25,
                pose: Pose2::default(),
            },
        ];
        let b = encode_points(points.iter());
        assert_eq!(decode_points(&b).expect("decodes"), points);
        assert!(decode_points(&b[..b.len() - 1]).is_err());
    }

    #[test]
    fn points_written_without_elapsed_read_as_zero() {
        let mut e = Enc::with_capacity(64);
        e.u8(POINTS_WITHOUT_ELAPSED);
        e.len(1);
        e.u64(7);
        e.len(0);
        e.opt_u64(Some(3));
        e.opt_f64(Some(0.5));
        e.pose(&Pose2::new(1.0, 2.0, 0.5));
        let read = decode_points(&e.buf).expect("decodes");
        let want = TrajectoryPoint {
            index: 7,
            robot: 0,
            seq: Some(3),
            stamp: Some(0.5),
            elapsed: 0.0,
            pose: Pose2::new(1.0, 2.0, 0.5),
        };
        assert_eq!(read, [want]);
    }
}
