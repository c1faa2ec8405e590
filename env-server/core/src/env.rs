//! [`TissueScanEnv`]: the scanning task with the gymnasium contract, as a library.

use crate::augment::augment;
use crate::camera::PinholeCamera;
use crate::error::EnvError;
use crate::expert::{Progress, ScriptedExpert};
use crate::image_io::RgbImage;
use crate::metric::EpisodeMetric;
use crate::observation::{DepthDtype, Observation, StepInfo, StepResult};
use crate::region::{RegionSize, TargetRegion};
use crate::render::EnvRenderer;
#[cfg(feature = "render")]
use crate::render::GpuContext;
use crate::rng::Rng;
use crate::scene::Scene;
use crate::task::{Task, TissueChoice};
use crate::tissue::{TISSUE_NAMES, Tissue, TissueLibrary};
use rapier3d::math::{Pose3, Rot3, Vec3};
use std::sync::Arc;

/// Default per-step motion limit (metres).
pub const DEFAULT_MAX_STEP: f32 = 0.010;
/// Largest supported image side (pixels).
pub const MAX_IMAGE_SIZE: u32 = 1024;
/// Most expert targets one query may ask for (a chunk label; episodes are shorter).
pub const MAX_EXPERT_STEPS: usize = 1000;
/// Start height of the tip above the surface (metres).
const START_HEIGHT: (f64, f64) = (0.02, 0.05);
/// Margin of the workspace box around the tissue in plan view, room for dynamic shifts (metres).
const WORKSPACE_MARGIN: f32 = 0.06;
/// Height of the workspace box above the tissue's top (metres).
const WORKSPACE_HEADROOM: f32 = 0.08;
/// Dynamic shift: largest translation (metres) and rotation (degrees) in the plane.
const SHIFT_MAX: (f64, f64) = (0.03, 20.0);
/// Distance at which the tip counts as in contact (mm).
const CONTACT_MM: f64 = 1.0;
/// Attempts at a start pose from which a region can be drawn.
const START_ATTEMPTS: usize = 20;

/// Everything fixed when an environment is created.
#[derive(Clone, Debug, PartialEq)]
pub struct EnvConfig {
    /// Contour or raster scanning.
    pub task: Task,
    /// Tissue model, or all five.
    pub tissue: TissueChoice,
    /// Shift and rotate the tissue once per episode at a random step.
    pub dynamic: bool,
    /// Truncation length; `None` takes the task's default (100 / 150).
    pub max_episode_steps: Option<u32>,
    /// Largest tip motion per step (metres).
    pub max_step: f32,
    /// Wrist image side in pixels (square).
    pub image_size: u32,
    /// Whether observations carry depth.
    pub depth: bool,
    /// How depth goes to remote clients (float32 metres or uint16 millimetres).
    pub depth_dtype: DepthDtype,
    /// Seed of the first episode when `reset` is given none; later unseeded resets continue
    /// from it. `None` seeds from 0.
    pub seed: Option<u64>,
    /// Strength of the training image augmentations of the wrist RGB, 0 (off) to 1.
    pub augmentation: f32,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            task: Task::Contour,
            tissue: TissueChoice::Named(0),
            dynamic: false,
            max_episode_steps: None,
            max_step: DEFAULT_MAX_STEP,
            image_size: 240,
            depth: true,
            depth_dtype: DepthDtype::Float32,
            seed: None,
            augmentation: 0.0,
        }
    }
}

impl EnvConfig {
    /// Checks every field, naming the first bad one.
    pub fn validate(&self) -> Result<(), EnvError> {
        if !(1..=MAX_IMAGE_SIZE).contains(&self.image_size) {
            return Err(EnvError::option("image_size", format!("{} is outside 1..={MAX_IMAGE_SIZE}", self.image_size)));
        }
        if !(self.max_step.is_finite() && self.max_step > 0.0 && self.max_step <= 0.1) {
            return Err(EnvError::option("max_step", format!("{} m is outside (0, 0.1]", self.max_step)));
        }
        if !(0.0..=1.0).contains(&self.augmentation) {
            return Err(EnvError::option("augmentation", format!("strength {} is outside [0, 1]", self.augmentation)));
        }
        if self.max_episode_steps == Some(0) {
            return Err(EnvError::option("max_episode_steps", "must be at least 1"));
        }
        Ok(())
    }

    /// Effective truncation length.
    pub fn episode_steps(&self) -> u32 {
        self.max_episode_steps.unwrap_or(self.task.default_max_episode_steps())
    }
}

/// Per-reset overrides.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ResetOptions {
    /// Use this tissue for this episode instead of the configured one.
    pub tissue: Option<TissueChoice>,
}

/// Axis-aligned box the tip is kept in (world frame).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Workspace {
    /// Lower corner.
    pub min: Vec3,
    /// Upper corner.
    pub max: Vec3,
}

impl Workspace {
    /// The box around all five tissues with room for dynamic shifts, from the table (z = 0)
    /// to well above the highest tissue.
    pub fn around(library: &TissueLibrary) -> Self {
        let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
        for i in 0..TISSUE_NAMES.len() {
            let (a, b) = library.by_index(i).mesh.bounds();
            (lo, hi) = (lo.min(Vec3::from_array(a)), hi.max(Vec3::from_array(b)));
        }
        Workspace {
            min: Vec3::new(lo.x - WORKSPACE_MARGIN, lo.y - WORKSPACE_MARGIN, 0.0),
            max: Vec3::new(hi.x + WORKSPACE_MARGIN, hi.y + WORKSPACE_MARGIN, hi.z + WORKSPACE_HEADROOM),
        }
    }
}

struct Episode {
    seed: u64,
    tissue_index: usize,
    scene: Scene,
    region: TargetRegion,
    metric: EpisodeMetric,
    tip: Vec3,
    path: Vec<Vec3>,
    steps: u32,
    ended: bool,
    shift: Option<(u32, Pose3)>,
    expert: ScriptedExpert,
    /// The expert's last answer: its first target and the progress once the tip gets there.
    /// A step to exactly that target is the expert's own and moves it along its plan; any other
    /// step is tracked as someone else's.
    proposal: Option<(Vec3, Progress)>,
}

/// The tissue-scanning environment. See the crate docs and the README for the task.
pub struct TissueScanEnv {
    config: EnvConfig,
    library: Arc<TissueLibrary>,
    camera: PinholeCamera,
    seeds: Rng,
    workspace: Workspace,
    episode: Option<Episode>,
    renderer: Option<EnvRenderer>,
}

impl TissueScanEnv {
    /// An environment over the loaded `library`; fails on an invalid `config`.
    pub fn new(config: EnvConfig, library: Arc<TissueLibrary>) -> Result<Self, EnvError> {
        config.validate()?;
        let seeds = Rng::new(config.seed.unwrap_or(0));
        let workspace = Workspace::around(&library);
        Ok(TissueScanEnv {
            config,
            library,
            camera: PinholeCamera::default(),
            seeds,
            workspace,
            episode: None,
            renderer: None,
        })
    }

    #[cfg(feature = "render")]
    /// Adds wrist images to every observation and enables [`TissueScanEnv::render_overview`],
    /// drawing on the shared `gpu`.
    pub fn with_renderer(mut self, gpu: Arc<GpuContext>) -> Self {
        self.renderer = Some(EnvRenderer::new(gpu, self.camera, self.config.image_size));
        self
    }

    /// The configuration.
    pub fn config(&self) -> &EnvConfig {
        &self.config
    }

    /// The wrist camera model.
    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }

    /// Starts an episode. The same `seed` and options always give the same episode.
    pub fn reset(&mut self, seed: Option<u64>, options: &ResetOptions) -> Result<(Observation, StepInfo), EnvError> {
        // 63-bit, so that the seed fits a signed 64-bit integer in any client.
        let seed = seed.unwrap_or_else(|| self.seeds.next_u64() >> 1);
        let mut rng = Rng::new(seed);
        let tissue_index = match options.tissue.unwrap_or(self.config.tissue) {
            TissueChoice::Named(i) => i,
            TissueChoice::All => rng.below(TISSUE_NAMES.len()),
        };
        let tissue = self.library.by_index(tissue_index).clone();
        let mut scene = Scene::new(&tissue);
        let size = self.config.task.region_size(self.config.dynamic);
        let (tip, region, expert) = self.draw_start(&scene, &tissue, size, &mut rng)?;
        let points = match self.config.task {
            Task::Contour => region.contour_points(&scene),
            Task::Raster => region.area_points(&scene),
        };
        let horizon = self.config.episode_steps();
        let shift = self.config.dynamic.then(|| {
            let step = (horizon as f64 * rng.uniform(0.25, 0.6)) as u32;
            let (heading, distance) = (rng.uniform(0.0, std::f64::consts::TAU), rng.uniform(0.3, 1.0) * SHIFT_MAX.0);
            let angle = rng.uniform(-1.0, 1.0) * SHIFT_MAX.1.to_radians();
            let translation = Vec3::new((distance * heading.cos()) as f32, (distance * heading.sin()) as f32, 0.0);
            (step.max(1), Pose3::from_parts(translation, Rot3::from_rotation_z(angle as f32)))
        });
        scene.set_probe(tip);
        if let Some(renderer) = &mut self.renderer {
            renderer.begin_episode(tissue_index, scene.pose(), &region);
        }
        self.episode = Some(Episode {
            seed,
            tissue_index,
            scene,
            region,
            metric: EpisodeMetric::new(points),
            tip,
            path: vec![tip],
            steps: 0,
            ended: false,
            shift,
            expert,
            proposal: None,
        });
        let episode = self.episode.as_ref().unwrap();
        let observation = observe(episode, self.renderer.as_mut(), &self.config)?;
        Ok((observation, episode.info(false, false, None, (0.0, 0.0))))
    }

    /// A random start above the tissue from which a region can be drawn that the expert scans
    /// within its step budget; returns the start tip, the region and the expert's plan.
    fn draw_start(
        &self,
        scene: &Scene,
        tissue: &Tissue,
        size: RegionSize,
        rng: &mut Rng,
    ) -> Result<(Vec3, TargetRegion, ScriptedExpert), EnvError> {
        let (task, budget) = (self.config.task, self.config.task.expert_budget(self.config.dynamic));
        let (lo, hi) = tissue.mesh.bounds();
        let mut last_error = EnvError::RegionGeneration(0);
        for _ in 0..START_ATTEMPTS {
            // Aim the view centre at the inner half of the tissue; the tip sits behind it.
            let view = [
                rng.uniform(0.25, 0.75) * (hi[0] - lo[0]) as f64 + lo[0] as f64,
                rng.uniform(0.25, 0.75) * (hi[1] - lo[1]) as f64 + lo[1] as f64,
            ];
            let Some(centre) = scene.surface_local(view[0] as f32, view[1] as f32) else { continue };
            let (x, y) = (centre.x, centre.y - 0.035);
            let below = scene.surface_local(x, y).map_or(0.0, |s| s.z);
            let z = below.max(centre.z) + rng.uniform(START_HEIGHT.0, START_HEIGHT.1) as f32;
            let tip = Vec3::new(x, y, z);
            match TargetRegion::draw(scene, &self.camera, tip, size, rng) {
                Ok(region) => {
                    let expert = ScriptedExpert::plan(task, scene, &region, tip);
                    if expert.planned_steps(scene, tip) <= budget {
                        return Ok((tip, region, expert));
                    }
                    last_error = EnvError::RegionGeneration(START_ATTEMPTS);
                }
                Err(e) => last_error = e,
            }
        }
        Err(last_error)
    }

    /// Moves the probe towards `action` (the next tip position, metres, world frame).
    pub fn step(&mut self, action: &[f32]) -> Result<StepResult, EnvError> {
        let max_step = self.config.max_step;
        let horizon = self.config.episode_steps();
        let episode = self.episode.as_mut().ok_or(EnvError::NotReset)?;
        if episode.ended {
            return Err(EnvError::EpisodeEnded);
        }
        let target = parse_action(action)?;
        let (tip, clamped) = clamp_motion(episode.tip, target, max_step, &self.workspace);
        match episode.proposal.take() {
            Some((proposed, progress)) if proposed == target => episode.expert.advance(progress),
            _ => episode.expert.track(&episode.scene, episode.tip, tip),
        }
        episode.tip = tip;
        episode.scene.set_probe(tip);
        episode.path.push(tip);
        episode.steps += 1;

        let before = (episode.metric.coverage(), episode.metric.penalty());
        let signed_mm = episode.scene.signed_distance(tip) as f64 * 1000.0;
        let e_mm = signed_mm.abs();
        episode.metric.record(episode.scene.to_local(tip), e_mm);
        let terms = (episode.metric.coverage() - before.0, before.1 - episode.metric.penalty());

        // The dynamic shift happens after this step's measurement: the next observation shows it.
        let shifted = match episode.shift {
            Some((step, pose)) if step == episode.steps => {
                episode.scene.set_pose(pose);
                if let Some(renderer) = &mut self.renderer {
                    renderer.set_tissue_pose(pose);
                }
                true
            }
            _ => false,
        };
        // Episodes have the paper's fixed length: no terminal state, truncation at the horizon.
        let (terminated, truncated) = (false, episode.steps >= horizon);
        episode.ended = truncated;
        let info = episode.info(clamped, shifted, Some(signed_mm), terms);
        let observation = observe(episode, self.renderer.as_mut(), &self.config)?;
        Ok(StepResult { observation, reward: terms.0 + terms.1, terminated, truncated, info })
    }

    /// The overview (third-person) camera's RGB image of the current state, with the probe's path
    /// drawn over the surface (`OVERVIEW_SIZE`).
    pub fn render_overview(&mut self) -> Result<RgbImage, EnvError> {
        let episode = self.episode.as_ref().ok_or(EnvError::NotReset)?;
        let renderer =
            self.renderer.as_mut().ok_or_else(|| EnvError::Render("this environment has no renderer".into()))?;
        renderer.overview(episode.tip, &episode.path)
    }

    /// The scripted expert's next action for the current state. Changes nothing: stepping with
    /// exactly this action moves the expert along its plan, any other action is tracked.
    pub fn expert_action(&mut self) -> Result<[f32; 3], EnvError> {
        Ok(self.expert_targets(1)?[0])
    }

    /// The expert's next `steps` targets (world, metres) from the current state if it took
    /// over now, the environment held still (no dynamic shift); changes nothing, like
    /// [`TissueScanEnv::expert_action`], which is its first target.
    pub fn expert_targets(&mut self, steps: usize) -> Result<Vec<[f32; 3]>, EnvError> {
        if !(1..=MAX_EXPERT_STEPS).contains(&steps) {
            return Err(EnvError::option(
                "steps",
                format!("{steps} expert steps asked; 1 to {MAX_EXPERT_STEPS} allowed"),
            ));
        }
        let (max_step, workspace) = (self.config.max_step, self.workspace);
        let episode = self.episode.as_mut().ok_or(EnvError::NotReset)?;
        let now = episode.expert.progress();
        let expert = &mut episode.expert;
        let mut tip = episode.tip;
        let mut targets = Vec::with_capacity(steps);
        for k in 0..steps {
            let (target, progress) = expert.next(&episode.scene, tip);
            if k == 0 {
                episode.proposal = Some((target, progress));
            }
            expert.advance(progress);
            tip = clamp_motion(tip, target, max_step, &workspace).0;
            targets.push(target.to_array());
        }
        // Where it was: the query moved nothing.
        expert.advance(now);
        Ok(targets)
    }

    fn current(&self) -> Result<&Episode, EnvError> {
        self.episode.as_ref().ok_or(EnvError::NotReset)
    }

    /// Seed of the current episode.
    pub fn episode_seed(&self) -> Result<u64, EnvError> {
        Ok(self.current()?.seed)
    }

    /// The current episode's tissue (mesh and collider shape).
    pub fn tissue(&self) -> Result<&Tissue, EnvError> {
        Ok(self.library.by_index(self.current()?.tissue_index))
    }

    /// The current scene (tissue collider and its pose).
    pub fn scene(&self) -> Result<&Scene, EnvError> {
        Ok(&self.current()?.scene)
    }

    /// The current target region (tissue frame).
    pub fn region(&self) -> Result<&TargetRegion, EnvError> {
        Ok(&self.current()?.region)
    }

    /// The current metric state, including coverage points and which are covered.
    pub fn metric(&self) -> Result<&EpisodeMetric, EnvError> {
        Ok(&self.current()?.metric)
    }

    /// Tip positions so far (world frame), starting with the start position.
    pub fn path(&self) -> Result<&[Vec3], EnvError> {
        Ok(&self.current()?.path)
    }

    /// The box the tip is kept in: the same for every episode and tissue, so that an action
    /// space can be built once.
    pub fn workspace(&self) -> Workspace {
        self.workspace
    }
}

impl Episode {
    /// `signed_mm`: this step's signed tip-to-surface distance (none before the first step).
    fn info(&self, clamped: bool, tissue_shifted: bool, signed_mm: Option<f64>, terms: (f64, f64)) -> StepInfo {
        let m = &self.metric;
        let (covered_points, total_points) = m.counts();
        StepInfo {
            step: self.steps,
            tissue: TISSUE_NAMES[self.tissue_index],
            coverage: m.coverage(),
            penalty: m.penalty(),
            score: m.score(),
            e_mm: signed_mm.map_or(0.0, f64::abs),
            mean_e_mm: m.mean_error_mm(),
            covered_points,
            total_points,
            is_success: m.coverage() >= 90.0 && m.mean_error_mm() < 5.0,
            clamped,
            in_contact: signed_mm.is_some_and(|d| d <= CONTACT_MM),
            tissue_shifted,
            reward_coverage: terms.0,
            reward_penalty: terms.1,
        }
    }
}

/// The observation of `episode`'s current state, rendered if there is a renderer.
fn observe(episode: &Episode, renderer: Option<&mut EnvRenderer>, config: &EnvConfig) -> Result<Observation, EnvError> {
    let mut images = renderer.map(|r| r.wrist(episode.tip, config.depth)).transpose()?;
    if let Some(img) = images.as_mut().filter(|_| config.augmentation > 0.0) {
        // Seeded by episode and step: the same episode is augmented the same way.
        let mut rng = Rng::new(episode.seed ^ (episode.steps as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        augment(&mut img.rgb, img.size as usize, config.augmentation, &mut rng);
    }
    Ok(Observation { position: episode.tip.to_array(), images })
}

/// A three-element, finite action.
pub(crate) fn parse_action(action: &[f32]) -> Result<Vec3, EnvError> {
    if action.len() != 3 {
        return Err(EnvError::InvalidAction(format!("expected 3 values (x, y, z in metres), got {}", action.len())));
    }
    if let Some(i) = action.iter().position(|v| !v.is_finite()) {
        return Err(EnvError::InvalidAction(format!("component {i} is {}", action[i])));
    }
    Ok(Vec3::from_slice(action))
}

/// Limits the move from `tip` towards `target` to `max_step`, then to the workspace box.
/// Returns the new tip and whether anything was limited.
pub fn clamp_motion(tip: Vec3, target: Vec3, max_step: f32, workspace: &Workspace) -> (Vec3, bool) {
    let delta = target - tip;
    let length = delta.length();
    let stepped = if length > max_step { tip + delta * (max_step / length) } else { target };
    let boxed = stepped.clamp(workspace.min, workspace.max);
    (boxed, length > max_step || boxed != stepped)
}
