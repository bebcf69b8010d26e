//! The closed path a simulated robot drives, as a densely sampled polyline.
//!
//! Paths are closed so that every run ends near where it started: the drift accumulated over
//! a lap is then exposed by re-observing the first landmarks (loop closure).

use std::f64::consts::{FRAC_PI_2, TAU};

use serde::{Deserialize, Serialize};

use super::world::Layout;
use crate::slam::Pose2;

/// Distance between successive samples of a path \[m\].
pub const PATH_SPACING: f64 = 0.1;

/// Lanes of the lawn-mower path are at most this many sensor ranges apart, so neighbouring
/// lanes see overlapping strips.
const LANE_SPACING_RANGES: f64 = 1.4;

/// A closed path: a polyline whose last point connects back to its first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    /// The samples, in driving order; consecutive samples at most [`PATH_SPACING`] apart.
    points: Vec<[f64; 2]>,
    /// Arc length from the first sample to each sample [m].
    cum: Vec<f64>,
    /// Total length of the closed path [m].
    length: f64,
}

impl Trajectory {
    /// A counter-clockwise circle of `radius` about the origin, starting at `(radius, 0)`.
    pub fn circle(radius: f64) -> Trajectory {
        let n = ((TAU * radius / PATH_SPACING).ceil() as usize).max(8);
        let points = (0..n)
            .map(|k| {
                let a = TAU * k as f64 / n as f64;
                [radius * a.cos(), radius * a.sin()]
            })
            .collect();
        Trajectory::from_points(points)
    }

    /// The closed polygon through `vertices` with every corner replaced by a circular arc of
    /// `corner_radius` (smaller where the adjacent edges are too short), so that the path has
    /// no kinks a real vehicle could not follow. Starts where the first edge leaves the arc of
    /// the first vertex, heading along that edge.
    ///
    /// # Panics
    /// If fewer than three vertices are given.
    pub fn rounded_polygon(vertices: &[[f64; 2]], corner_radius: f64) -> Trajectory {
        let n = vertices.len();
        assert!(n >= 3, "a closed polygon needs at least three vertices");
        // For every vertex: where its arc starts (a), ends (b), its centre and signed sweep.
        let corners: Vec<Corner> = (0..n)
            .map(|i| {
                Corner::new(
                    vertices[(i + n - 1) % n],
                    vertices[i],
                    vertices[(i + 1) % n],
                    corner_radius,
                )
            })
            .collect();
        let mut points: Vec<[f64; 2]> = Vec::new();
        // Skips repeats where an edge has shrunk to nothing between two arcs.
        let push = |p: [f64; 2], points: &mut Vec<[f64; 2]>| {
            let fresh = match points.last() {
                Some(q) => (p[0] - q[0]).hypot(p[1] - q[1]) > 1e-9,
                None => true,
            };
            if fresh {
                points.push(p);
            }
        };
        for i in 0..n {
            let from = corners[i].b;
            let next = &corners[(i + 1) % n];
            // The straight edge from this corner's arc to the next one's.
            let len = (next.a[0] - from[0]).hypot(next.a[1] - from[1]);
            let k = (len / PATH_SPACING).ceil() as usize;
            for j in 0..k {
                let t = j as f64 / k as f64;
                push(
                    [
                        from[0] + t * (next.a[0] - from[0]),
                        from[1] + t * (next.a[1] - from[1]),
                    ],
                    &mut points,
                );
            }
            // The next corner's arc (its end is the start of the following edge).
            let k = (next.radius * next.sweep.abs() / PATH_SPACING).ceil() as usize;
            let a0 = (next.a[1] - next.centre[1]).atan2(next.a[0] - next.centre[0]);
            for j in 0..k {
                let a = a0 + next.sweep * j as f64 / k as f64;
                push(
                    [
                        next.centre[0] + next.radius * a.cos(),
                        next.centre[1] + next.radius * a.sin(),
                    ],
                    &mut points,
                );
            }
        }
        // The loop ends where it began; drop a duplicate closing sample.
        if points.len() > 1 {
            let (f, l) = (points[0], points[points.len() - 1]);
            if (f[0] - l[0]).hypot(f[1] - l[1]) <= 1e-9 {
                points.pop();
            }
        }
        Trajectory::from_points(points)
    }

    /// The path a robot drives through `layout`'s world: a circle for loops and clusters, an
    /// up-and-back lap for the corridor, and for square worlds a closed lawn-mower pattern whose
    /// lanes are close enough that a sensor of `max_range` sees (nearly) every landmark; a single
    /// rounded rectangle when the square is small or the range unlimited.
    pub fn for_layout(layout: &Layout, max_range: Option<f64>, corner_radius: f64) -> Trajectory {
        match *layout {
            Layout::Loop { radius, .. } | Layout::Scattered { radius, .. } => {
                Trajectory::circle(radius)
            }
            Layout::Clusters { clusters, .. } => {
                Trajectory::circle(Layout::cluster_ring_radius(clusters))
            }
            Layout::Corridor { length, width, .. } => {
                let y = width / 4.0;
                Trajectory::rounded_polygon(
                    &[[0.0, -y], [length, -y], [length, y], [0.0, y]],
                    corner_radius,
                )
            }
            Layout::Random { half_extent, .. } | Layout::Grid { half_extent, .. } => {
                Trajectory::rounded_polygon(&lawn_mower(half_extent, max_range), corner_radius)
            }
        }
    }

    fn from_points(points: Vec<[f64; 2]>) -> Trajectory {
        let mut cum = Vec::with_capacity(points.len());
        let mut s = 0.0;
        for (k, p) in points.iter().enumerate() {
            if k > 0 {
                let q = points[k - 1];
                s += (p[0] - q[0]).hypot(p[1] - q[1]);
            }
            cum.push(s);
        }
        let (f, l) = (points[0], points[points.len() - 1]);
        let length = s + (f[0] - l[0]).hypot(f[1] - l[1]);
        Trajectory {
            points,
            cum,
            length,
        }
    }

    /// Length of one lap \[m\].
    pub fn length(&self) -> f64 {
        self.length
    }

    /// The samples of the path, in driving order (for plotting).
    pub fn points(&self) -> &[[f64; 2]] {
        &self.points
    }

    /// The point at arc length `s` from the start; `s` wraps around the loop.
    pub fn point_at(&self, s: f64) -> [f64; 2] {
        let s = s.rem_euclid(self.length);
        let i = self.cum.partition_point(|&c| c <= s).saturating_sub(1);
        let (p, q, len) = self.segment(i);
        let t = if len > 0.0 {
            ((s - self.cum[i]) / len).clamp(0.0, 1.0)
        } else {
            0.0
        };
        [p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]
    }

    /// The pose at the start of the path: first sample, heading along the path.
    pub fn start_pose(&self) -> Pose2 {
        let (p, q, _) = self.segment(0);
        Pose2::new(p[0], p[1], (q[1] - p[1]).atan2(q[0] - p[0]))
    }

    /// Sample `i`, the next sample (wrapping) and the distance between them.
    fn segment(&self, i: usize) -> ([f64; 2], [f64; 2], f64) {
        let n = self.points.len();
        let p = self.points[i];
        let q = self.points[(i + 1) % n];
        let end = if i + 1 == n {
            self.length
        } else {
            self.cum[i + 1]
        };
        (p, q, end - self.cum[i])
    }

    /// Progress tracking: the unrolled arc length (laps count, so it grows past one lap) of the
    /// point of the path nearest `(x, y)` among those between `from` and `from + window`.
    /// Never less than `from`, so progress is monotone and the robot cannot skip back a lap.
    pub(crate) fn project(&self, x: f64, y: f64, from: f64, window: f64) -> f64 {
        let n = self.points.len();
        let lap = (from / self.length).floor();
        let local = from - lap * self.length;
        let i0 = self.cum.partition_point(|&c| c <= local).saturating_sub(1);
        let mut best = (f64::INFINITY, from);
        for k in 0.. {
            let i = (i0 + k) % n;
            let start = self.cum[i] + (lap + ((i0 + k) / n) as f64) * self.length;
            if start > from + window {
                break;
            }
            let (p, q, len) = self.segment(i);
            let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
            let t = if len > 0.0 {
                (((x - p[0]) * dx + (y - p[1]) * dy) / (len * len)).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let d2 = (p[0] + t * dx - x).powi(2) + (p[1] + t * dy - y).powi(2);
            if d2 < best.0 {
                best = (d2, (start + t * len).max(from));
            }
        }
        best.1
    }
}

/// Vertices of a closed lawn-mower loop covering the square `[−h, h]²`: an even number of
/// lanes in x, alternately up and down, joined by U-turns, with a return leg along the bottom.
fn lawn_mower(h: f64, max_range: Option<f64>) -> Vec<[f64; 2]> {
    let lanes = match max_range {
        Some(r) => {
            let m = ((2.0 * h) / (LANE_SPACING_RANGES * r)).ceil() as usize;
            m.max(2).div_ceil(2) * 2
        }
        None => 2,
    };
    let w = 2.0 * h / lanes as f64;
    let x = |k: usize| -h + (k as f64 + 0.5) * w;
    let (top, ret, bottom) = (h - w / 2.0, -h + w / 2.0, -h + 1.5 * w);
    let mut v = vec![[x(0), ret], [x(0), top]];
    for k in 1..lanes {
        if k % 2 == 1 {
            v.push([x(k), top]);
            v.push([x(k), if k == lanes - 1 { ret } else { bottom }]);
        } else {
            v.push([x(k), bottom]);
            v.push([x(k), top]);
        }
    }
    v
}

/// One filleted corner of a rounded polygon.
struct Corner {
    /// Where the arc leaves the incoming edge.
    a: [f64; 2],
    /// Where the arc joins the outgoing edge.
    b: [f64; 2],
    centre: [f64; 2],
    radius: f64,
    /// Signed turn angle, counter-clockwise positive [rad].
    sweep: f64,
}

impl Corner {
    fn new(prev: [f64; 2], c: [f64; 2], next: [f64; 2], radius: f64) -> Corner {
        let unit = |from: [f64; 2], to: [f64; 2]| {
            let (dx, dy) = (to[0] - from[0], to[1] - from[1]);
            let len = dx.hypot(dy);
            ([dx / len, dy / len], len)
        };
        let (din, len_in) = unit(prev, c);
        let (dout, len_out) = unit(c, next);
        let sweep =
            (din[0] * dout[1] - din[1] * dout[0]).atan2(din[0] * dout[0] + din[1] * dout[1]);
        let half = sweep.abs() / 2.0;
        if !(1e-9..=FRAC_PI_2 - 1e-6).contains(&half) || radius <= 0.0 {
            // Straight on, a reversal, or no rounding wanted: a sharp corner.
            return Corner {
                a: c,
                b: c,
                centre: c,
                radius: 0.0,
                sweep: 0.0,
            };
        }
        let t = (radius * half.tan()).min(len_in.min(len_out) / 2.0);
        let r = t / half.tan();
        let a = [c[0] - din[0] * t, c[1] - din[1] * t];
        let b = [c[0] + dout[0] * t, c[1] + dout[1] * t];
        let s = sweep.signum();
        let centre = [a[0] - din[1] * r * s, a[1] + din[0] * r * s];
        Corner {
            a,
            b,
            centre,
            radius: r,
            sweep,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn max_gap(t: &Trajectory) -> f64 {
        let p = t.points();
        (0..p.len())
            .map(|i| {
                let q = p[(i + 1) % p.len()];
                (q[0] - p[i][0]).hypot(q[1] - p[i][1])
            })
            .fold(0.0, f64::max)
    }

    #[test]
    fn rounded_rectangle_has_the_right_length_and_no_gaps() {
        // A 10 × 4 rectangle with 1 m corners: 2·(10 + 4) − 8·1 + 2π·1.
        let t =
            Trajectory::rounded_polygon(&[[0.0, 0.0], [10.0, 0.0], [10.0, 4.0], [0.0, 4.0]], 1.0);
        // (Arcs are sampled as chords, which shortens them by a relative (δ/2)²/6.)
        let expected = 28.0 - 8.0 + TAU;
        assert!((t.length() - expected).abs() < 5e-3, "{}", t.length());
        assert!(max_gap(&t) <= PATH_SPACING + 1e-9);
        let s = t.start_pose();
        assert!((s.x - 1.0).abs() < 1e-12 && s.y.abs() < 1e-12 && s.theta.abs() < 1e-12);
        // Every sample lies within the rectangle and on its rounded outline.
        assert!(
            t.points()
                .iter()
                .all(|p| (-1e-9..=10.0 + 1e-9).contains(&p[0])
                    && (-1e-9..=4.0 + 1e-9).contains(&p[1]))
        );
    }

    #[test]
    fn circle_and_point_at_wrap() {
        let t = Trajectory::circle(10.0);
        assert!((t.length() - TAU * 10.0).abs() < 1e-2);
        let a = t.point_at(0.25 * t.length());
        assert!(a[0].abs() < 1e-6 && (a[1] - 10.0).abs() < 1e-3);
        let b = t.point_at(1.25 * t.length());
        assert!((a[0] - b[0]).abs() < 1e-9 && (a[1] - b[1]).abs() < 1e-9);
        let s = t.start_pose();
        assert!((s.theta - FRAC_PI_2).abs() < 1e-2);
    }

    #[test]
    fn projection_is_monotone_and_counts_laps() {
        let t = Trajectory::circle(5.0);
        let l = t.length();
        // A point near the start, seen when progress is almost one lap: the next lap.
        let s = t.project(5.1, 0.05, 0.99 * l, 2.0);
        assert!((s - l - 0.05).abs() < 0.02, "{s} vs {l}");
        // A point behind the current progress does not move it back.
        assert_eq!(t.project(5.0, 0.0, 3.0, 2.0), 3.0);
    }

    #[test]
    fn lawn_mower_lanes_cover_the_square() {
        let h = 30.0;
        let v = lawn_mower(h, Some(6.0));
        let lanes: std::collections::BTreeSet<i64> =
            v.iter().map(|p| (p[0] * 1000.0).round() as i64).collect();
        assert_eq!(lanes.len() % 2, 0);
        let w = 2.0 * h / lanes.len() as f64;
        assert!(w <= LANE_SPACING_RANGES * 6.0);
        let t = Trajectory::rounded_polygon(&v, 3.0);
        assert!(max_gap(&t) <= PATH_SPACING + 1e-9);
        // Every point of the square's interior is within the lane half-spacing (plus the
        // rounding of the corners) of the path.
        for i in 0..=20 {
            for j in 0..=20 {
                let (x, y) = (
                    -0.9 * h + 0.09 * h * i as f64,
                    -0.9 * h + 0.09 * h * j as f64,
                );
                let d = t
                    .points()
                    .iter()
                    .map(|p| (p[0] - x).hypot(p[1] - y))
                    .fold(f64::INFINITY, f64::min);
                assert!(d < 6.0, "({x}, {y}) is {d} m from the path");
            }
        }
    }
}
