//! TissueScan simulation core: the tissue-scanning task of the MACT paper as a plain library.
//!
//! The main type is [`TissueScanEnv`]: `reset(seed, options)` draws a tissue, a start pose and a
//! target region; `step(action)` moves the probe tip and returns an [`Observation`] and a
//! [`StepInfo`] with the paper's metric (eq. 1) ([`observation`]). [`Task`] and [`TissueChoice`]
//! ([`task`]) say what an episode asks for, [`EnvSpec`] ([`spec`]) describes its fields,
//! [`TissueLibrary`] loads the five generated tissue models from `assets/`, [`PinholeCamera`] is
//! the wrist-camera model shared with the renderer, [`TargetRegion`] is the drawn-then-ray-cast
//! target patch, [`ScriptedExpert`] produces the demonstrations and [`rollout`] runs episodes
//! with it. [`image_io`] holds the image type and PNG codec. Nothing here knows about gRPC or the
//! agent.
//!
//! Modules import each other in one direction only (`scripts/check-module-cycles.py` checks it):
//! leaves (`error`, `rng`, `geom2d`, `camera`, `metric`, `image_io`, `observation`, `augment`) <-
//! `tissue` <- `scene` <- `region` <- `task`, `expert`, `render` <- `env` <- `rollout`, `plot`,
//! `spec`, `vector`. This root module only re-exports; no module imports through it.
//!
//! Cargo feature `render` (default): the wgpu renderer ([`GpuContext`],
//! `TissueScanEnv::with_renderer`). Without it the crate has no GPU dependency and environments
//! observe only the tip position.
#![warn(missing_docs)]

pub mod augment;
pub mod camera;
pub mod env;
pub mod error;
pub mod expert;
pub mod geom2d;
pub mod image_io;
pub mod metric;
pub mod observation;
pub mod plot;
pub mod pool;
pub mod region;
#[cfg(feature = "render")]
pub mod render;
#[cfg(not(feature = "render"))]
#[path = "render_off.rs"]
mod render;
pub mod rng;
pub mod rollout;
pub mod scene;
pub mod spec;
pub mod task;
pub mod tissue;
pub mod vector;

pub use camera::PinholeCamera;
pub use env::{EnvConfig, MAX_EXPERT_STEPS, ResetOptions, TissueScanEnv, Workspace};
pub use error::EnvError;
pub use expert::{Progress, ScriptedExpert};
pub use image_io::RgbImage;
pub use observation::{DepthDtype, Observation, StepInfo, StepResult, WristImages};
pub use pool::EnvPool;
pub use region::TargetRegion;
#[cfg(feature = "render")]
pub use render::GpuContext;
pub use spec::{Dtype, EnvSpec, TensorSpec};
pub use task::{Task, TissueChoice};
pub use tissue::{TISSUE_NAMES, TissueLibrary, TissueMesh};
pub use vector::{VectorEnv, VectorStep};

/// Re-exported vector type used across the API (metres, world frame, z up).
pub use rapier3d::math::Vec3;
