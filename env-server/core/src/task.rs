//! What an episode asks for: the scan ([`Task`]) and the tissue ([`TissueChoice`]), their names
//! on the wire and the command line, and the sizes that follow from them (episode length, the
//! expert's step budget, the target region's size).

use crate::error::EnvError;
use crate::region::RegionSize;
use crate::tissue::TISSUE_NAMES;
use std::str::FromStr;

/// Which scan the episode asks for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Task {
    /// Trace the boundary of the target region.
    Contour,
    /// Sweep parallel lines across the whole region.
    Raster,
}

impl Task {
    /// Wire / CLI name.
    pub fn name(self) -> &'static str {
        match self {
            Task::Contour => "contour",
            Task::Raster => "raster",
        }
    }

    /// The paper's episode lengths: 100 steps (contour), 150 (raster).
    pub fn default_max_episode_steps(self) -> u32 {
        match self {
            Task::Contour => 100,
            Task::Raster => 150,
        }
    }

    /// Steps the expert's plan may take, so it finishes inside the default episode with a margin
    /// (a dynamic episode also reserves steps for the return after the shift).
    pub(crate) fn expert_budget(self, dynamic: bool) -> usize {
        let steps = self.default_max_episode_steps() as usize * 9 / 10;
        if dynamic { steps - 15 } else { steps }
    }

    /// Region size bounds in plan view.
    pub(crate) fn region_size(self, dynamic: bool) -> RegionSize {
        match (self, dynamic) {
            (Task::Contour, false) => RegionSize::Perimeter(0.15, 0.28),
            (Task::Contour, true) => RegionSize::Perimeter(0.15, 0.25),
            (Task::Raster, false) => RegionSize::Area(0.0012, 0.0028),
            (Task::Raster, true) => RegionSize::Area(0.0012, 0.0024),
        }
    }
}

impl FromStr for Task {
    type Err = EnvError;
    fn from_str(s: &str) -> Result<Self, EnvError> {
        match s {
            "contour" => Ok(Task::Contour),
            "raster" => Ok(Task::Raster),
            _ => Err(EnvError::option("task", format!("unknown task {s:?} (expected \"contour\" or \"raster\")"))),
        }
    }
}

/// Which tissue an episode uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum TissueChoice {
    /// One model, by index into [`TISSUE_NAMES`].
    Named(usize),
    /// One of the five drawn per episode.
    All,
}

impl TissueChoice {
    /// Wire / CLI name.
    pub fn name(self) -> &'static str {
        match self {
            TissueChoice::Named(i) => TISSUE_NAMES[i],
            TissueChoice::All => "all",
        }
    }
}

impl FromStr for TissueChoice {
    type Err = EnvError;
    fn from_str(s: &str) -> Result<Self, EnvError> {
        if s == "all" {
            return Ok(TissueChoice::All);
        }
        TISSUE_NAMES.iter().position(|n| *n == s).map(TissueChoice::Named).ok_or_else(|| {
            EnvError::option(
                "tissue",
                format!("unknown tissue {s:?} (expected one of {} or \"all\")", TISSUE_NAMES.join(", ")),
            )
        })
    }
}
