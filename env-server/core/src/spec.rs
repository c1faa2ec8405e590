//! What an environment's observations and action look like: names, element types, shapes and
//! bounds of every field ([`EnvSpec`]), as a server publishes them and a client reads them.

use crate::camera::OVERVIEW_SIZE;
use crate::env::{EnvConfig, Workspace};
use crate::observation::DepthDtype;

/// Observation field name of the wrist RGB image.
pub const RGB: &str = "rgb";
/// Observation field name of the wrist depth image.
pub const DEPTH: &str = "depth";
/// Observation field name of the probe tip position.
pub const POSITION: &str = "position";
/// The overview camera's frame rate for `render_fps` (the paper recorded at 4 Hz).
pub const RENDER_FPS: f64 = 4.0;

/// Element type of a tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Dtype {
    /// Unsigned bytes (images).
    Uint8,
    /// Unsigned 16-bit integers (depth in millimetres, where asked for).
    Uint16,
    /// 32-bit floats.
    Float32,
    /// 64-bit floats.
    Float64,
}

/// One observation field or the action: name, element type, shape and bounds.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorSpec {
    /// Field name.
    pub name: String,
    /// Element type.
    pub dtype: Dtype,
    /// Shape, outermost first.
    pub shape: Vec<i64>,
    /// Lower bound: one value for all elements, or one per element.
    pub low: Vec<f64>,
    /// Upper bound, like `low`.
    pub high: Vec<f64>,
    /// What the field is.
    pub description: String,
}

impl TensorSpec {
    fn new(name: &str, dtype: Dtype, shape: &[i64], low: Vec<f64>, high: Vec<f64>, description: &str) -> Self {
        TensorSpec { name: name.into(), dtype, shape: shape.to_vec(), low, high, description: description.into() }
    }
}

/// Everything a client needs to build its observation and action spaces.
#[derive(Clone, Debug, PartialEq)]
pub struct EnvSpec {
    /// The effective configuration (every default filled in).
    pub config: EnvConfig,
    /// Observation fields, in a fixed order: rgb, depth (if on), position.
    pub observations: Vec<TensorSpec>,
    /// The action: the next tip position.
    pub action: TensorSpec,
    /// Truncation length.
    pub max_episode_steps: u32,
    /// Frame rate of the overview rendering.
    pub render_fps: f64,
    /// Overview image width.
    pub render_width: u32,
    /// Overview image height.
    pub render_height: u32,
}

impl EnvSpec {
    /// The spec of an environment with `config` whose tip is kept in `workspace`.
    pub fn new(config: &EnvConfig, workspace: &Workspace) -> Self {
        let n = config.image_size as i64;
        let (lo, hi) =
            (workspace.min.to_array().map(f64::from).to_vec(), workspace.max.to_array().map(f64::from).to_vec());
        let mut observations =
            vec![TensorSpec::new(RGB, Dtype::Uint8, &[n, n, 3], vec![0.0], vec![255.0], "wrist camera RGB")];
        if config.depth {
            // 0 or within the sensor's range: the tightest true bound.
            let far = f64::from(crate::camera::DEPTH_RANGE.1);
            let (dtype, high, about) = match config.depth_dtype {
                DepthDtype::Float32 => {
                    (Dtype::Float32, far, "wrist depth along the optical axis (m); 0 = no surface or outside 7-30 cm")
                }
                DepthDtype::Uint16 => (
                    Dtype::Uint16,
                    (far * 1000.0).round(),
                    "wrist depth along the optical axis (mm, rounded); 0 = no surface or outside 70-300 mm",
                ),
            };
            observations.push(TensorSpec::new(DEPTH, dtype, &[n, n, 1], vec![0.0], vec![high], about));
        }
        observations.push(TensorSpec::new(
            POSITION,
            Dtype::Float32,
            &[3],
            lo.clone(),
            hi.clone(),
            "probe tip (m, world frame)",
        ));
        let mut config = config.clone();
        config.max_episode_steps = Some(config.episode_steps());
        EnvSpec {
            max_episode_steps: config.episode_steps(),
            config,
            observations,
            action: TensorSpec::new("action", Dtype::Float32, &[3], lo, hi, "next tip position (m, world frame)"),
            render_fps: RENDER_FPS,
            render_width: OVERVIEW_SIZE.0,
            render_height: OVERVIEW_SIZE.1,
        }
    }
}
