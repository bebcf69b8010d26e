//! Batch records: the steps of one accepted batch, exactly as validated.

use super::{Dec, DecodeError, Enc, BATCH};
use crate::sessions::session::StepInput;
use crate::slam::{Control, Observation, RobotSighting};

/// Encodes a batch of validated steps, exactly as accepted; `flush` is the batch's request to
/// apply everything queued (multi-robot sessions).
pub(crate) fn encode_batch(steps: &[StepInput], flush: bool) -> Vec<u8> {
    let mut e = Enc::with_capacity(16 + steps.len() * 64);
    e.u8(BATCH);
    e.u8(u8::from(flush));
    e.steps(steps);
    e.buf
}

/// Decodes [`encode_batch`]'s output: the steps and the flush flag.
pub(crate) fn decode_batch(buf: &[u8]) -> Result<(Vec<StepInput>, bool), DecodeError> {
    let mut d = Dec::new(buf);
    d.format(BATCH)?;
    let flush = d.bool()?;
    let steps = d.steps()?;
    d.end()?;
    Ok((steps, flush))
}

impl Enc {
    /// Steps, each with its robot and robot sightings.
    pub(super) fn steps(&mut self, steps: &[StepInput]) {
        let e = self;
        e.len(steps.len());
        for s in steps {
            let StepInput {
                robot,
                seq,
                stamp,
                control,
                observations,
                robot_sightings,
            } = s;
            e.len(*robot);
            e.opt_u64(*seq);
            e.opt_f64(*stamp);
            match control {
                None => e.u8(0),
                Some(Control::Velocity { v, w, dt }) => {
                    e.u8(1);
                    for x in [v, w, dt] {
                        e.f64(*x);
                    }
                }
                Some(Control::Odometry {
                    rot1,
                    trans,
                    rot2,
                    dt,
                }) => {
                    e.u8(2);
                    for x in [rot1, trans, rot2, dt] {
                        e.f64(*x);
                    }
                }
                Some(Control::Ackermann { speed, steer, dt }) => {
                    e.u8(3);
                    for x in [speed, steer, dt] {
                        e.f64(*x);
                    }
                }
            }
            e.len(observations.len());
            for o in observations {
                let Observation {
                    range,
                    bearing,
                    landmark,
                    signature,
                } = o;
                e.f64(*range);
                e.f64(*bearing);
                e.opt_str(landmark.as_deref());
                e.opt_f64(*signature);
            }
            e.len(robot_sightings.len());
            for r in robot_sightings {
                let RobotSighting {
                    robot,
                    range,
                    bearing,
                } = r;
                e.len(*robot);
                e.f64(*range);
                e.f64(*bearing);
            }
        }
    }
}

impl Dec<'_> {
    /// [`Enc::steps`]'s output.
    pub(super) fn steps(&mut self) -> Result<Vec<StepInput>, DecodeError> {
        let d = self;
        let n = d.count(4)?;
        let mut steps = Vec::with_capacity(n);
        for _ in 0..n {
            let robot = d.u32()? as usize;
            let seq = d.opt_u64()?;
            let stamp = d.opt_f64()?;
            let control = match d.u8()? {
                0 => None,
                1 => Some(Control::Velocity {
                    v: d.f64()?,
                    w: d.f64()?,
                    dt: d.f64()?,
                }),
                2 => Some(Control::Odometry {
                    rot1: d.f64()?,
                    trans: d.f64()?,
                    rot2: d.f64()?,
                    dt: d.f64()?,
                }),
                3 => Some(Control::Ackermann {
                    speed: d.f64()?,
                    steer: d.f64()?,
                    dt: d.f64()?,
                }),
                _ => return d.err("unknown control kind"),
            };
            let k = d.count(18)?;
            let mut observations = Vec::with_capacity(k);
            for _ in 0..k {
                observations.push(Observation {
                    range: d.f64()?,
                    bearing: d.f64()?,
                    landmark: d.opt_str()?,
                    signature: d.opt_f64()?,
                });
            }
            let k = d.count(20)?;
            let mut robot_sightings = Vec::with_capacity(k);
            for _ in 0..k {
                robot_sightings.push(RobotSighting {
                    robot: d.u32()? as usize,
                    range: d.f64()?,
                    bearing: d.f64()?,
                });
            }
            steps.push(StepInput {
                robot,
                seq,
                stamp,
                control,
                observations,
                robot_sightings,
            });
        }
        Ok(steps)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn steps() -> Vec<StepInput> {
        vec![
            StepInput {
                robot: 0,
                seq: Some(7),
                stamp: Some(1.25),
                control: Some(Control::Odometry {
                    rot1: 0.1,
                    trans: -0.0,
                    rot2: f64::MIN_POSITIVE,
                    dt: 0.1,
                }),
                observations: vec![
                    Observation::known(2.0, -0.3, "tree ñ"),
                    Observation {
                        range: 1.0,
                        bearing: 0.0,
                        landmark: None,
                        signature: Some(3.5),
                    },
                ],
                robot_sightings: vec![],
            },
            StepInput {
                robot: 0,
                seq: None,
                stamp: None,
                control: None,
                observations: vec![],
                robot_sightings: vec![],
            },
        ]
    }

    #[test]
    fn batches_round_trip_bit_for_bit() {
        let s = steps();
        let b = encode_batch(&s, false);
        assert_eq!(b[0], BATCH);
        let (back, flush) = decode_batch(&b).expect("decodes");
        assert_eq!(back, s);
        assert!(!flush);
        // -0.0 == 0.0, so compare the bits too.
        let Some(Control::Odometry { trans, .. }) = back[0].control else {
            panic!("odometry expected")
        };
        assert_eq!(trans.to_bits(), (-0.0f64).to_bits());
    }

    #[test]
    fn multi_robot_batches_round_trip_with_robots_and_flush() {
        let mut s = steps();
        s[1].robot = 3;
        s[1].robot_sightings = vec![RobotSighting {
            robot: 1,
            range: 2.5,
            bearing: -0.0,
        }];
        let b = encode_batch(&s, true);
        assert_eq!(b[0], BATCH);
        assert_eq!(decode_batch(&b).expect("decodes"), (s, true));
        for cut in 0..b.len() {
            assert!(decode_batch(&b[..cut]).is_err(), "cut at {cut}");
        }
    }

    #[test]
    fn every_truncation_and_a_bad_length_are_errors_not_panics() {
        let b = encode_batch(&steps(), false);
        for cut in 0..b.len() {
            assert!(decode_batch(&b[..cut]).is_err(), "cut at {cut}");
        }
        let mut long = b.clone();
        long.push(0);
        assert_eq!(decode_batch(&long).unwrap_err().what, "trailing bytes");
        let mut huge = b;
        huge[2..6].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(decode_batch(&huge).is_err());
    }

    #[test]
    fn another_format_is_refused() {
        let mut b = encode_batch(&steps(), false);
        b[0] = 2;
        assert_eq!(decode_batch(&b).unwrap_err().what, "unknown record format");
    }
}
