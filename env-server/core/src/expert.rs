//! The scripted expert: plans a path on the surface from the simulator's geometry and follows it
//! in 5 mm steps (the paper's demonstrations).
//!
//! * Contour: the projected region outline, lifted onto the surface, starting at the outline
//!   point nearest the tip and closing the loop.
//! * Raster: parallel lines from the region's upper edge (image up, world +y) to its lower edge,
//!   [`LINE_SPACING`] apart and offset half a spacing inside the region so every point lies within
//!   reach of a line, each line bounded by the outline, joined boustrophedon-style, z following
//!   the surface.
//!
//! The plan lives in the tissue's frame, so when a dynamic episode moves the tissue the expert
//! replans implicitly: it heads for its next waypoint where the waypoint now is, sliding along
//! the surface, and carries on.
//!
//! The expert can answer at any state, not only on its own path (interactive imitation labels
//! the states a policy visits): [`ScriptedExpert::next`] is a pure query, and when someone else
//! moved the probe, [`ScriptedExpert::track`] marks the path it passed as visited, so the expert
//! heads for the next point nobody has visited yet, or, where the probe left the path and rejoined
//! it further along, carries on from there.

use crate::geom2d::{self, P2};
use crate::region::{TargetRegion, lift};
use crate::scene::Scene;
use crate::task::Task;
use rapier3d::math::Vec3;

/// Step length of the demonstrations (metres).
pub const STEP: f32 = 0.005;
/// Distance between raster lines (metres). With 5 mm steps the farthest point from the path is
/// sqrt(3.25^2 + 2.5^2) = 4.1 mm in plan view, inside the 5 mm reach even on 30-degree slopes.
pub const LINE_SPACING: f64 = 0.0065;
/// Spacing of the planned path's points (metres).
const PATH_RESOLUTION: f64 = 0.001;
/// How far along its path (metres) the expert looks for where a probe that someone else moved
/// rejoined it.
const REJOIN_WINDOW: f64 = 0.08;

/// Expert state for one episode.
#[derive(Clone, Debug)]
pub struct ScriptedExpert {
    /// Planned path on the surface (tissue frame).
    path: Vec<Vec3>,
    /// Path points that must be visited, not cut (raster line ends).
    corner: Vec<bool>,
    /// How far along its path the expert is.
    progress: Progress,
}

/// How far along its path the expert is: what one step changes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Progress {
    /// Index of the next path point to reach.
    cursor: usize,
    /// Whether the probe has reached the path (then it stays on the surface).
    on_surface: bool,
}

impl ScriptedExpert {
    /// Plans the episode's path from the region and the tip position (world).
    pub fn plan(task: Task, scene: &Scene, region: &TargetRegion, tip: Vec3) -> Self {
        let start = scene.to_local(tip);
        let start = [start.x as f64, start.y as f64];
        let (waypoints, corner_waypoints) = match task {
            Task::Contour => (contour_waypoints(&region.outline_xy, start), vec![]),
            Task::Raster => raster_waypoints(&region.outline_xy, start),
        };
        let mut xy = Vec::new();
        let mut corner = Vec::new();
        for (i, w) in waypoints.iter().enumerate() {
            if i > 0 {
                let prev = waypoints[i - 1];
                let pieces = (geom2d::dist(prev, *w) / PATH_RESOLUTION).ceil().max(1.0) as usize;
                for k in 1..pieces {
                    let t = k as f64 / pieces as f64;
                    xy.push([prev[0] + t * (w[0] - prev[0]), prev[1] + t * (w[1] - prev[1])]);
                    corner.push(false);
                }
            }
            xy.push(*w);
            corner.push(corner_waypoints.contains(&i));
        }
        // Lift onto the surface; drop the rare point off the tissue together with its flag.
        let (mut path, mut flags) = (Vec::new(), Vec::new());
        for (p, c) in xy.into_iter().zip(corner) {
            if let Some(s) = lift(scene, vec![p]).pop() {
                path.push(s);
                flags.push(c);
            }
        }
        ScriptedExpert { path, corner: flags, progress: Progress { cursor: 0, on_surface: false } }
    }

    /// The planned path (tissue frame).
    pub fn path(&self) -> &[Vec3] {
        &self.path
    }

    /// Steps the plan takes from the tip at `tip` (world) if nothing moves: the approach, the
    /// path in one-step chords, and one extra step per corner.
    pub fn planned_steps(&self, scene: &Scene, tip: Vec3) -> usize {
        let Some(first) = self.path.first() else { return 0 };
        let approach = ((*first - scene.to_local(tip)).length() / STEP).ceil() as usize;
        let length: f32 = self.path.windows(2).map(|w| (w[1] - w[0]).length()).sum();
        let corners = self.corner.iter().filter(|c| **c).count();
        approach + (length / STEP).ceil() as usize + corners
    }

    /// Next tip target (world) for the tip at `tip` (world), and moves along the plan.
    pub fn act(&mut self, scene: &Scene, tip: Vec3) -> Vec3 {
        let (target, progress) = self.next(scene, tip);
        self.progress = progress;
        target
    }

    /// Next tip target (world) for the tip at `tip` (world) and the progress once it is reached;
    /// changes nothing.
    pub fn next(&self, scene: &Scene, tip: Vec3) -> (Vec3, Progress) {
        let Progress { cursor, on_surface } = self.progress;
        let here = scene.to_local(tip);
        let Some(&next) = self.path.get(cursor) else {
            // Done: stay in contact where the probe is (the tissue may have moved under it).
            let stay = scene.surface_world(tip.x, tip.y).filter(|_| on_surface).unwrap_or(tip);
            return (stay, self.progress);
        };
        if (next - here).length() > STEP {
            // Travel towards the path: descend onto it, or slide along the surface back to it.
            let mut p = here + (next - here).normalize() * STEP;
            if let Some(s) = scene.surface_local(p.x, p.y) {
                p.z = if on_surface { s.z } else { p.z.max(s.z) };
            }
            return (scene.to_world(p), self.progress);
        }
        // On the path: the farthest point within one step, never cutting a corner.
        let mut j = cursor;
        while j + 1 < self.path.len() && !self.corner[j] && (self.path[j + 1] - here).length() <= STEP {
            j += 1;
        }
        (scene.to_world(self.path[j]), Progress { cursor: j + 1, on_surface: true })
    }

    /// How far along its path the expert is.
    pub fn progress(&self) -> Progress {
        self.progress
    }

    /// Takes `progress` (from [`ScriptedExpert::next`]) as the expert's own.
    pub fn advance(&mut self, progress: Progress) {
        self.progress = progress;
    }

    /// Someone else moved the tip from `from` to `to` (world): the path points in order from
    /// the next one that the move passed within one step of count as visited (not those still
    /// ahead of `to`: the expert resumes where the probe is). A probe more than a step from
    /// the next point but within one step of a point further along (at most [`REJOIN_WINDOW`]
    /// ahead, not past the next corner) rejoined the path there: the expert resumes at the
    /// nearest such point rather than heading back for the stretch the probe skipped, which it
    /// would otherwise do for the rest of the episode, and which nothing in the probe's view
    /// tells a policy.
    pub fn track(&mut self, scene: &Scene, from: Vec3, to: Vec3) {
        let (a, b) = (scene.to_local(from), scene.to_local(to));
        while self.path.get(self.progress.cursor).is_some_and(|&p| passed(p, a, b)) {
            self.progress = Progress { cursor: self.progress.cursor + 1, on_surface: true };
        }
        let cursor = self.progress.cursor;
        let away = |j: usize| (self.path[j] - b).length();
        if self.path.get(cursor).is_none_or(|_| away(cursor) <= STEP) {
            return;
        }
        let end = self.path.len().min(cursor + (REJOIN_WINDOW / PATH_RESOLUTION) as usize);
        let stretch = (cursor..end).position(|j| self.corner[j]).map_or(end, |i| cursor + i + 1);
        if let Some(j) = (cursor..stretch).filter(|&j| away(j) <= STEP).min_by(|&i, &j| away(i).total_cmp(&away(j))) {
            self.progress = Progress { cursor: j, on_surface: true };
        }
    }
}

/// Whether a move from `a` to `b` passed `p`: within one step of the segment, and not ahead of
/// `b` by more than half the path's resolution.
fn passed(p: Vec3, a: Vec3, b: Vec3) -> bool {
    let ab = b - a;
    let slack = 0.5 * PATH_RESOLUTION as f32;
    if ab.length() < slack {
        return (p - b).length() <= slack;
    }
    let along = (p - a).dot(ab) / ab.length();
    let t = (along / ab.length()).clamp(0.0, 1.0);
    along <= ab.length() + slack && (a + ab * t - p).length() <= STEP
}

/// The outline, starting at its point nearest `start` and closing the loop.
fn contour_waypoints(outline: &[P2], start: P2) -> Vec<P2> {
    let ring = geom2d::resample_closed(outline, PATH_RESOLUTION);
    let first = (0..ring.len())
        .min_by(|&a, &b| geom2d::dist(ring[a], start).total_cmp(&geom2d::dist(ring[b], start)))
        .unwrap_or(0);
    (0..=ring.len()).map(|k| ring[(first + k) % ring.len()]).collect()
}

/// Boustrophedon lines from the top (+y) of the outline to its bottom, the first line starting
/// at the end nearer `start`. Returns the waypoints and the indices of the line ends.
fn raster_waypoints(outline: &[P2], start: P2) -> (Vec<P2>, Vec<usize>) {
    let (lo, hi) = geom2d::bounds(outline);
    let lines = ((hi[1] - lo[1]) / LINE_SPACING).ceil().max(1.0) as usize;
    let spacing = (hi[1] - lo[1]) / lines as f64;
    let mut waypoints = Vec::new();
    let mut left_to_right = None;
    for k in 0..lines {
        let y = hi[1] - spacing * (k as f64 + 0.5);
        let xs = geom2d::crossings_at_y(outline, y);
        let (Some(&x0), Some(&x1)) = (xs.first(), xs.last()) else { continue };
        let forward = *left_to_right.get_or_insert((start[0] - x0).abs() <= (start[0] - x1).abs());
        let (a, b) = if forward == (waypoints.len() % 4 == 0) { (x0, x1) } else { (x1, x0) };
        waypoints.push([a, y]);
        waypoints.push([b, y]);
    }
    let corners = (0..waypoints.len()).collect();
    (waypoints, corners)
}
