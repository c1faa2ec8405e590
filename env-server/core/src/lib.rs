//! TissueScan simulation core: the tissue-scanning task of the MACT paper as a plain library.
//!
//! The main type is [`TissueScanEnv`]: `reset(seed, options)` draws a tissue, a start pose and a
//! target region; `step(action)` moves the probe tip and returns an [`Observation`] and a
//! [`StepInfo`] with the paper's metric (eq. 1). [`TissueLibrary`] loads the five generated tissue
//! models from `assets/`, [`PinholeCamera`] is the wrist-camera model shared with the renderer,
//! [`TargetRegion`] is the drawn-then-ray-cast target patch, and [`ScriptedExpert`] produces the
//! demonstrations. Nothing here knows about gRPC or the agent.
#![warn(missing_docs)]

pub mod augment;
pub mod camera;
pub mod env;
pub mod error;
pub mod expert;
pub mod geom2d;
pub mod metric;
pub mod plot;
pub mod region;
pub mod render;
pub mod rng;
pub mod scene;
pub mod tissue;

pub use camera::PinholeCamera;
pub use env::{EnvConfig, Observation, ResetOptions, StepInfo, StepResult, Task, TissueChoice, TissueScanEnv};
pub use error::EnvError;
pub use expert::ScriptedExpert;
pub use region::TargetRegion;
pub use render::{GpuContext, WristImages};
pub use tissue::{TISSUE_NAMES, TissueLibrary, TissueMesh};

/// Re-exported vector type used across the API (metres, world frame, z up).
pub use rapier3d::math::Vec3;
