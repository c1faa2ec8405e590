//! What `reset` and `step` hand back: the [`Observation`] (tip position and wrist images), the
//! [`StepInfo`] with the paper's metric, the gymnasium-style [`StepResult`], and how depth is
//! encoded for remote clients ([`DepthDtype`]). Plain data; it uses only `error`.

/// Wrist camera images of one step.
#[derive(Clone, Debug, PartialEq)]
pub struct WristImages {
    /// Image side (pixels).
    pub size: u32,
    /// RGB, row-major, `size * size * 3` bytes, top row first.
    pub rgb: Vec<u8>,
    /// Depth along the optical axis in metres, `size * size`; 0 where there is no surface or
    /// outside the sensor's 7-30 cm. `None` when depth is off.
    pub depth: Option<Vec<f32>>,
}

/// What the agent observes.
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    /// Probe tip position (metres, world frame).
    pub position: [f32; 3],
    /// Wrist camera RGB (and depth unless switched off); `None` for an environment made
    /// without a renderer.
    pub images: Option<WristImages>,
}

/// Metric and diagnostics after a reset or step.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct StepInfo {
    /// Steps taken in this episode.
    pub step: u32,
    /// Tissue model of this episode.
    pub tissue: &'static str,
    /// Coverage in percent.
    pub coverage: f64,
    /// Penalty `0.5 * mean e`.
    pub penalty: f64,
    /// Score `coverage - penalty`.
    pub score: f64,
    /// Tip-to-surface distance after this step (mm).
    pub e_mm: f64,
    /// Mean of `e_mm` over the episode so far.
    pub mean_e_mm: f64,
    /// Covered coverage points.
    pub covered_points: usize,
    /// All coverage points.
    pub total_points: usize,
    /// Coverage >= 90 and mean e < 5 mm.
    pub is_success: bool,
    /// The action was limited by the step size or the workspace box.
    pub clamped: bool,
    /// The tip touches or penetrates the surface (within 1 mm).
    pub in_contact: bool,
    /// The tissue was shifted at the end of this step (dynamic episodes).
    pub tissue_shifted: bool,
    /// Reward term: change of coverage this step.
    pub reward_coverage: f64,
    /// Reward term: minus the change of penalty this step.
    pub reward_penalty: f64,
}

/// Result of one step, as gymnasium returns it.
#[derive(Clone, Debug, PartialEq)]
pub struct StepResult {
    /// Observation after the step.
    pub observation: Observation,
    /// Increment of the score; an episode's rewards sum to its final score.
    pub reward: f64,
    /// Always false: episodes have the paper's fixed length (100 / 150 steps) and end by
    /// truncation; the field is kept for the gymnasium contract.
    pub terminated: bool,
    /// The step limit was reached.
    pub truncated: bool,
    /// Metric and diagnostics.
    pub info: StepInfo,
}

/// How depth images are sent to remote clients. In process they are always float32 metres.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum DepthDtype {
    /// float32 metres (the default).
    #[default]
    Float32,
    /// uint16 millimetres, rounded (1 mm steps, within 0.5 mm): half the bytes; 0 still means no depth.
    Uint16,
}

impl DepthDtype {
    /// Depth in metres as uint16 millimetres, rounded: depth is 0 or 0.07-0.3 m, so millimetres
    /// fit with room to spare.
    pub fn millimetres(depth: &[f32]) -> Vec<u16> {
        depth.iter().map(|m| (m * 1000.0).round() as u16).collect()
    }

    /// Wire / CLI name.
    pub fn name(self) -> &'static str {
        match self {
            DepthDtype::Float32 => "float32",
            DepthDtype::Uint16 => "uint16",
        }
    }
}

impl std::str::FromStr for DepthDtype {
    type Err = crate::error::EnvError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "float32" => Ok(DepthDtype::Float32),
            "uint16" => Ok(DepthDtype::Uint16),
            _ => Err(crate::error::EnvError::option(
                "depth_dtype",
                format!("unknown depth dtype {s:?} (expected \"float32\" metres or \"uint16\" millimetres)"),
            )),
        }
    }
}
