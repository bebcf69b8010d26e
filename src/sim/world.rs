//! Landmark layouts and the ground-truth world they generate.
//!
//! A layout is a recipe ([`Layout`]); [`World::generate`] turns it into concrete landmarks,
//! deterministically from a seed, so tests can name a world by `(layout, seed)` alone.

use std::f64::consts::TAU;

use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Lateral band, either side of the path, in which [`Layout::Loop`] scatters landmarks \[m\].
///
/// Close enough to the path that a 6 m sensor sees both sides, far enough that the robot
/// never drives over a landmark.
pub const LOOP_BAND: (f64, f64) = (1.0, 4.0);

/// Spacing along the ring between neighbouring clusters of [`Layout::Clusters`] [m].
const CLUSTER_SPACING: f64 = 6.0;
/// Smallest ring radius of [`Layout::Clusters`] [m].
const CLUSTER_MIN_RADIUS: f64 = 8.0;
/// Clearance between the path and the edge of a cluster [m].
const CLUSTER_CLEARANCE: f64 = 2.0;

/// How the landmarks of a simulated world are arranged.
///
/// Each layout also implies the closed path the robot drives (see
/// [`Trajectory::for_layout`](super::Trajectory::for_layout)), chosen so that the robot
/// passes the landmarks and returns to its start, which is what makes loop closure testable.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Layout {
    /// `count` landmarks uniform in the square `[−half_extent, half_extent]²`: generic clutter-free
    /// worlds and, with large counts, benchmarks.
    Random {
        /// Number of landmarks.
        count: usize,
        /// Half the side of the square \[m\]; positive.
        half_extent: f64,
    },
    /// `count` landmarks uniform in `[−half_extent, half_extent]²`, no minimum spacing, and a
    /// circular path of `radius` about the origin: a world nobody arranged for the filter
    /// (pairs closer than the sensor separates happen), as a user would script one.
    Scattered {
        /// Number of landmarks.
        count: usize,
        /// Half the side of the square \[m\]; positive.
        half_extent: f64,
        /// Radius of the path \[m\]; positive.
        radius: f64,
    },
    /// A square lattice with one landmark at every multiple of `spacing` inside
    /// `[−half_extent, half_extent]²`: regular, repetitive structure that stresses association.
    Grid {
        /// Lattice spacing \[m\]; positive.
        spacing: f64,
        /// Half the side of the square \[m\]; non-negative.
        half_extent: f64,
    },
    /// Two walls `width` apart, from x = 0 to x = `length`, with a landmark every `spacing`
    /// metres on each wall: long stretches of little new information, then a U-turn.
    Corridor {
        /// Length of the corridor along x \[m\]; positive.
        length: f64,
        /// Distance between the walls \[m\]; positive.
        width: f64,
        /// Landmark spacing along each wall \[m\]; positive.
        spacing: f64,
    },
    /// `count` landmarks scattered on both sides of a circular path of `radius` metres
    /// (within [`LOOP_BAND`] of it): the classic loop-closure world.
    Loop {
        /// Radius of the path \[m\]; positive.
        radius: f64,
        /// Number of landmarks.
        count: usize,
    },
    /// `clusters` tight groups of `per_cluster` landmarks within `spread` metres of their
    /// centre, alternately inside and outside a circular path: hard data association.
    Clusters {
        /// Number of clusters.
        clusters: usize,
        /// Landmarks per cluster.
        per_cluster: usize,
        /// Radius of each cluster \[m\]; non-negative.
        spread: f64,
    },
}

impl Layout {
    /// Checks the layout's parameters, naming the first bad one.
    pub fn validate(&self) -> Result<(), String> {
        let positive = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(format!("{name} must be positive and finite (got {v})"))
            }
        };
        match *self {
            Layout::Random { half_extent, .. } => positive("half_extent", half_extent),
            Layout::Scattered {
                half_extent,
                radius,
                ..
            } => {
                positive("half_extent", half_extent)?;
                positive("radius", radius)
            }
            Layout::Grid {
                spacing,
                half_extent,
            } => {
                positive("spacing", spacing)?;
                positive("half_extent", half_extent)
            }
            Layout::Corridor {
                length,
                width,
                spacing,
            } => {
                positive("length", length)?;
                positive("width", width)?;
                positive("spacing", spacing)
            }
            Layout::Loop { radius, .. } => positive("radius", radius),
            Layout::Clusters {
                clusters, spread, ..
            } => {
                if clusters == 0 {
                    return Err("clusters must be at least 1".into());
                }
                if spread.is_finite() && spread >= 0.0 {
                    Ok(())
                } else {
                    Err(format!(
                        "spread must be non-negative and finite (got {spread})"
                    ))
                }
            }
        }
    }

    /// Radius of the ring of cluster centres (and of the path) for [`Layout::Clusters`] [m].
    pub(crate) fn cluster_ring_radius(clusters: usize) -> f64 {
        (clusters as f64 * CLUSTER_SPACING / TAU).max(CLUSTER_MIN_RADIUS)
    }
}

/// One ground-truth landmark.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrueLandmark {
    /// Name used as the known correspondence: `"L0"`, `"L1"`, … in generation order.
    pub id: String,
    /// Position along the world x axis \[m\].
    pub x: f64,
    /// Position along the world y axis \[m\].
    pub y: f64,
    /// An integer-valued label (`index mod signature_classes`), reported with every sighting,
    /// so association by signature can be tested.
    pub signature: f64,
}

impl TrueLandmark {
    /// The position as a vector, the form the sensor model takes.
    pub fn position(&self) -> Vector2<f64> {
        Vector2::new(self.x, self.y)
    }
}

/// The ground-truth map: every landmark of a simulated world.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct World {
    /// The landmarks; landmark `i` has id `"L{i}"`.
    pub landmarks: Vec<TrueLandmark>,
}

impl World {
    /// Generates the landmarks of `layout`, deterministically from `seed`.
    ///
    /// Signatures are `index mod signature_classes` (all zero when `signature_classes` is 0).
    pub fn generate(layout: &Layout, signature_classes: u32, seed: u64) -> World {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        World::from_points(&points(layout, &mut rng), signature_classes)
    }

    /// A world with landmarks at `points`, named and labelled as [`World::generate`] does:
    /// for hand-made worlds in tests.
    pub fn from_points(points: &[(f64, f64)], signature_classes: u32) -> World {
        let landmarks = points
            .iter()
            .enumerate()
            .map(|(i, &(x, y))| TrueLandmark {
                id: format!("L{i}"),
                x,
                y,
                signature: signature_of(i, signature_classes),
            })
            .collect();
        World { landmarks }
    }

    /// The landmark named `id`, if any.
    pub fn get(&self, id: &str) -> Option<&TrueLandmark> {
        let index: usize = id.strip_prefix('L')?.parse().ok()?;
        self.landmarks.get(index).filter(|l| l.id == id)
    }

    /// Number of landmarks.
    pub fn len(&self) -> usize {
        self.landmarks.len()
    }

    /// True when the world has no landmarks.
    pub fn is_empty(&self) -> bool {
        self.landmarks.is_empty()
    }
}

/// The label of landmark `index`.
pub(crate) fn signature_of(index: usize, classes: u32) -> f64 {
    if classes == 0 {
        0.0
    } else {
        (index % classes as usize) as f64
    }
}

/// The landmark positions of a layout.
fn points(layout: &Layout, rng: &mut ChaCha8Rng) -> Vec<(f64, f64)> {
    match *layout {
        Layout::Random { count, half_extent }
        | Layout::Scattered {
            count, half_extent, ..
        } => (0..count)
            .map(|_| {
                (
                    rng.gen_range(-half_extent..=half_extent),
                    rng.gen_range(-half_extent..=half_extent),
                )
            })
            .collect(),
        Layout::Grid {
            spacing,
            half_extent,
        } => {
            let k = (half_extent / spacing + 1e-9).floor() as i64;
            let mut pts = Vec::with_capacity(((2 * k + 1) * (2 * k + 1)) as usize);
            for j in -k..=k {
                for i in -k..=k {
                    pts.push((i as f64 * spacing, j as f64 * spacing));
                }
            }
            pts
        }
        Layout::Corridor {
            length,
            width,
            spacing,
        } => {
            let n = (length / spacing + 1e-9).floor() as usize;
            let mut pts = Vec::with_capacity(2 * (n + 1));
            for i in 0..=n {
                let x = i as f64 * spacing;
                pts.push((x, -width / 2.0));
                pts.push((x, width / 2.0));
            }
            pts
        }
        Layout::Loop { radius, count } => {
            // Evenly spread along the loop (with jitter) so no stretch is blind, alternating
            // sides so both walls of the "road" are populated.
            let (near, far) = LOOP_BAND;
            let far = far.min(0.5 * radius);
            let near = near.min(0.5 * far);
            (0..count)
                .map(|i| {
                    let angle = TAU * (i as f64 + rng.gen_range(-0.4..0.4)) / count as f64;
                    let side = if i % 2 == 0 { 1.0 } else { -1.0 };
                    let r = radius + side * rng.gen_range(near..=far);
                    (r * angle.cos(), r * angle.sin())
                })
                .collect()
        }
        Layout::Clusters {
            clusters,
            per_cluster,
            spread,
        } => {
            let ring = Layout::cluster_ring_radius(clusters);
            let offset = (CLUSTER_CLEARANCE + spread).min(0.5 * ring);
            // Keep members apart by a fraction of their typical spacing: dense, but never two
            // landmarks on top of each other (which no estimator could tell apart). At this
            // packing density rejection sampling almost always succeeds within a few tries.
            let min_sep = 0.7 * spread / (per_cluster.max(1) as f64).sqrt();
            let mut pts = Vec::with_capacity(clusters * per_cluster);
            for c in 0..clusters {
                let angle = TAU * c as f64 / clusters as f64;
                let side = if c % 2 == 0 { 1.0 } else { -1.0 };
                let r = ring + side * offset;
                let (cx, cy) = (r * angle.cos(), r * angle.sin());
                let first = pts.len();
                for _ in 0..per_cluster {
                    let mut candidate = (cx, cy);
                    for _attempt in 0..100 {
                        // Uniform in the disc of radius `spread`.
                        let rho = spread * rng.gen::<f64>().sqrt();
                        let phi = rng.gen_range(0.0..TAU);
                        candidate = (cx + rho * phi.cos(), cy + rho * phi.sin());
                        let clear = pts[first..].iter().all(|&(x, y): &(f64, f64)| {
                            (x - candidate.0).hypot(y - candidate.1) >= min_sep
                        });
                        if clear {
                            break;
                        }
                    }
                    pts.push(candidate);
                }
            }
            pts
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generation_is_deterministic_and_seed_dependent() {
        let layout = Layout::Random {
            count: 50,
            half_extent: 20.0,
        };
        assert_eq!(
            World::generate(&layout, 4, 7),
            World::generate(&layout, 4, 7)
        );
        assert_ne!(
            World::generate(&layout, 4, 7),
            World::generate(&layout, 4, 8)
        );
    }

    #[test]
    fn ids_and_signatures_follow_the_index() {
        let w = World::generate(
            &Layout::Loop {
                radius: 12.0,
                count: 30,
            },
            4,
            1,
        );
        assert_eq!(w.len(), 30);
        for (i, l) in w.landmarks.iter().enumerate() {
            assert_eq!(l.id, format!("L{i}"));
            assert_eq!(l.signature, (i % 4) as f64);
            assert_eq!(w.get(&l.id), Some(l));
        }
        assert!(w.get("L30").is_none() && w.get("X1").is_none() && w.get("L01").is_none());
    }

    #[test]
    fn layouts_have_the_promised_shape() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let loop_pts = points(
            &Layout::Loop {
                radius: 12.0,
                count: 40,
            },
            &mut rng,
        );
        let (inside, outside): (Vec<f64>, Vec<f64>) = loop_pts
            .iter()
            .map(|&(x, y)| x.hypot(y) - 12.0)
            .partition(|d| *d < 0.0);
        assert_eq!((inside.len(), outside.len()), (20, 20));
        assert!(loop_pts.iter().all(|&(x, y)| {
            let d = (x.hypot(y) - 12.0).abs();
            (LOOP_BAND.0..=LOOP_BAND.1).contains(&d)
        }));

        let grid = points(
            &Layout::Grid {
                spacing: 2.0,
                half_extent: 5.0,
            },
            &mut rng,
        );
        assert_eq!(grid.len(), 25);
        assert!(grid.iter().all(|&(x, y)| x.abs() <= 4.0 && y.abs() <= 4.0));

        let corridor = points(
            &Layout::Corridor {
                length: 20.0,
                width: 4.0,
                spacing: 2.0,
            },
            &mut rng,
        );
        assert_eq!(corridor.len(), 22);
        assert!(corridor.iter().all(|&(_, y)| y.abs() == 2.0));

        let spread = 0.6;
        let clusters = points(
            &Layout::Clusters {
                clusters: 6,
                per_cluster: 5,
                spread,
            },
            &mut rng,
        );
        assert_eq!(clusters.len(), 30);
        for c in clusters.chunks(5) {
            let (mx, my) = c.iter().fold((0.0, 0.0), |(a, b), p| (a + p.0, b + p.1));
            let (mx, my) = (mx / 5.0, my / 5.0);
            assert!(c.iter().all(|p| (p.0 - mx).hypot(p.1 - my) <= 2.0 * spread));
        }
    }
}
