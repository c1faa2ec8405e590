//! What a dataset holds: recorded frames and episodes, the recording settings, and the episode
//! table's rows.

/// One recorded step: the observation before the action, the action, what followed.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Wrist RGB as PNG.
    pub rgb_png: Vec<u8>,
    /// Wrist depth as 16-bit greyscale PNG, millimetres (0 = invalid).
    pub depth_png: Vec<u8>,
    /// Tip position (m).
    pub state: [f32; 3],
    /// The action to imitate (m): the commanded next tip position of a demonstration; the
    /// expert's first target of an interactive-imitation frame (see [`Frame::label`]).
    pub action: [f32; 3],
    /// Reward of the step.
    pub reward: f64,
    /// The step ended the episode by termination.
    pub terminated: bool,
    /// The step ended the episode by truncation.
    pub truncated: bool,
    /// Interactive imitation: the expert's chunk label at this state and who acted (datasets
    /// recorded with `chunk > 0`; `None` in demonstrations).
    pub label: Option<ChunkLabel>,
}

/// The expert's answer at a state someone else may have driven to (DAgger's labels).
#[derive(Clone, Debug, PartialEq)]
pub struct ChunkLabel {
    /// The expert's next targets from this state if it took over (m), `chunk` of them.
    pub chunk: Vec<[f32; 3]>,
    /// What was commanded (the policy's or the expert's action).
    pub executed: [f32; 3],
    /// The expert acted at this step (the beta-mixture drew it).
    pub expert_acted: bool,
    /// The DAgger round that recorded it.
    pub round: u32,
}

/// One recorded episode.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    /// Episode index in the dataset.
    pub index: usize,
    /// Seed it was reset with.
    pub seed: u64,
    /// Tissue model.
    pub tissue: String,
    /// Final score, coverage and penalty.
    pub score: f64,
    /// Final coverage (percent).
    pub coverage: f64,
    /// Final penalty.
    pub penalty: f64,
    /// The frames, in order.
    pub frames: Vec<Frame>,
}

/// What a dataset records (stored in `info.json`); a resumed collection must match it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Recording {
    /// Task name.
    pub task: String,
    /// Tissue name or "all".
    pub tissue: String,
    /// Dynamic episodes.
    pub dynamic: bool,
    /// Wrist image side.
    pub image_size: u32,
    /// Steps per episode.
    pub episode_steps: u32,
    /// Seed of episode 0 (episode i uses seed + i).
    pub seed: u64,
    /// Expert targets labelled per frame (interactive imitation; 0: demonstrations, whose
    /// chunks are the actions that follow).
    #[serde(default, alias = "chunk", skip_serializing_if = "is_zero")]
    pub chunk: u32,
    /// Standard deviation (m) of the Gaussian noise added to each axis of every executed expert
    /// action, the recorded action staying the expert's (DART): the demonstrations then show how
    /// the expert recovers from small errors, which a policy makes. 0: none.
    #[serde(default, skip_serializing_if = "is_no_noise")]
    pub action_noise: f32,
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}

fn is_no_noise(sigma: &f32) -> bool {
    *sigma == 0.0
}

/// Summary row of a finished episode.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeSummary {
    /// Episode index.
    pub index: usize,
    /// Frames.
    pub length: usize,
    /// Reset seed.
    pub seed: u64,
    /// Tissue model.
    pub tissue: String,
    /// Final score.
    pub score: f64,
    /// Final coverage.
    pub coverage: f64,
    /// Final penalty.
    pub penalty: f64,
}
