//! The paper's metric (eq. 1): coverage of the sampled target points minus a distance penalty.
//!
//! * Coverage: the share, times 100, of the points `q_j` that were within [`REACH_RADIUS`] of the
//!   probe tip after some step (a point, once covered, stays covered).
//! * Penalty: `L = 0.5 * mean(e_t)`, `e_t` the tip's distance to the tissue surface in mm after
//!   step `t` (penetration depth when inside, deviation when out of contact), averaged over the
//!   episode's steps so far.
//! * Score: `coverage - L`; it is 0 before the first step.

use rapier3d::math::Vec3;

/// Acceptance distance `d` (metres).
pub const REACH_RADIUS: f32 = 0.005;
/// Penalty per millimetre of mean surface distance.
pub const PENALTY_PER_MM: f64 = 0.5;

/// Running metric of one episode. Points are in the tissue's local frame, so they move with it.
#[derive(Clone, Debug)]
pub struct EpisodeMetric {
    points: Vec<Vec3>,
    covered: Vec<bool>,
    covered_count: usize,
    error_sum_mm: f64,
    steps: usize,
}

impl EpisodeMetric {
    /// A metric over the coverage points `points` (local frame).
    pub fn new(points: Vec<Vec3>) -> Self {
        let covered = vec![false; points.len()];
        EpisodeMetric { points, covered, covered_count: 0, error_sum_mm: 0.0, steps: 0 }
    }

    /// Records one step: the tip (local frame) and its surface distance `e_mm` (>= 0).
    pub fn record(&mut self, tip_local: Vec3, e_mm: f64) {
        let r2 = REACH_RADIUS * REACH_RADIUS;
        for (q, covered) in self.points.iter().zip(self.covered.iter_mut()) {
            if !*covered && (*q - tip_local).length_squared() <= r2 {
                *covered = true;
                self.covered_count += 1;
            }
        }
        self.error_sum_mm += e_mm;
        self.steps += 1;
    }

    /// Coverage in percent.
    pub fn coverage(&self) -> f64 {
        if self.points.is_empty() { 0.0 } else { 100.0 * self.covered_count as f64 / self.points.len() as f64 }
    }

    /// Mean surface distance over the recorded steps, mm.
    pub fn mean_error_mm(&self) -> f64 {
        if self.steps == 0 { 0.0 } else { self.error_sum_mm / self.steps as f64 }
    }

    /// Penalty `L = 0.5 * mean e`.
    pub fn penalty(&self) -> f64 {
        PENALTY_PER_MM * self.mean_error_mm()
    }

    /// Score `coverage - L` (0 before the first step).
    pub fn score(&self) -> f64 {
        self.coverage() - self.penalty()
    }

    /// Covered and total point counts.
    pub fn counts(&self) -> (usize, usize) {
        (self.covered_count, self.points.len())
    }

    /// The coverage points (local frame).
    pub fn points(&self) -> &[Vec3] {
        &self.points
    }

    /// Whether each point has been covered.
    pub fn covered(&self) -> &[bool] {
        &self.covered
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_small_case() {
        // Four points 1 cm apart on a line; the tip visits x = 0.004 and x = 0.021.
        let points = (0..4).map(|i| Vec3::new(0.01 * i as f32, 0.0, 0.0)).collect();
        let mut m = EpisodeMetric::new(points);
        assert_eq!(m.score(), 0.0);
        m.record(Vec3::new(0.004, 0.0, 0.0), 2.0); // covers q0 (4 mm); q1 is 6 mm away
        assert_eq!(m.counts(), (1, 4));
        assert_eq!(m.coverage(), 25.0);
        assert_eq!(m.penalty(), 1.0);
        m.record(Vec3::new(0.021, 0.003, 0.0), 6.0); // covers q2 (3.16 mm), not q3 (9.5 mm)
        assert_eq!(m.counts(), (2, 4));
        assert_eq!(m.mean_error_mm(), 4.0);
        assert_eq!(m.score(), 50.0 - 2.0);
        m.record(Vec3::new(0.004, 0.0, 0.0), 0.0); // revisiting covers nothing new
        assert_eq!(m.counts(), (2, 4));
        assert!((m.score() - (50.0 - 0.5 * 8.0 / 3.0)).abs() < 1e-12);
    }
}
