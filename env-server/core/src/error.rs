//! The crate's one error type.

/// Everything that can go wrong in the simulation core. Each variant names what was wrong so a
/// service layer can map it to a status code and a message without guessing.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// A configuration or reset option is invalid; `field` is its name.
    #[error("invalid value for `{field}`: {reason}")]
    InvalidOption {
        /// Name of the offending option.
        field: &'static str,
        /// Why it was refused.
        reason: String,
    },
    /// The action is malformed (wrong length, NaN or infinite).
    #[error("invalid `action`: {0}")]
    InvalidAction(String),
    /// `step` (or the expert) was called before the first `reset`.
    #[error("the episode has not started: call reset first")]
    NotReset,
    /// `step` was called after the episode terminated or was truncated.
    #[error("the episode has ended (terminated or truncated): call reset")]
    EpisodeEnded,
    /// A tissue asset is missing or malformed.
    #[error("tissue asset {path}: {reason}")]
    Asset {
        /// File that could not be used.
        path: String,
        /// What was wrong with it.
        reason: String,
    },
    /// The renderer could not start or failed (no adapter, lost device, readback error).
    #[error("renderer: {0}")]
    Render(String),
    /// The environment failed or is gone (a panic inside it, a stopped thread, used after
    /// close).
    #[error("{0}")]
    Failed(String),
    /// No scannable target region could be drawn for this seed (should not happen with the
    /// shipped tissues; reported instead of looping forever).
    #[error("could not draw a target region after {0} attempts")]
    RegionGeneration(usize),
}

/// What a caught panic said (its `&str` or `String` payload).
pub fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    match (panic.downcast_ref::<&str>(), panic.downcast_ref::<String>()) {
        (Some(s), _) => (*s).to_string(),
        (_, Some(s)) => s.clone(),
        _ => "a panic without a message".into(),
    }
}

impl EnvError {
    pub(crate) fn option(field: &'static str, reason: impl Into<String>) -> Self {
        EnvError::InvalidOption { field, reason: reason.into() }
    }
}
