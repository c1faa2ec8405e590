//! Evaluation: the trained [`policy`] (history buffer, chunks, execution modes, temporal
//! ensemble), one episode through the client ([`rollout`]), a job's episodes over many servers
//! ([`jobs`], on the [`servers`] given or started, producing a [`part`]), its [`report`] and
//! [`pictures`]; the [`queue`] of episodes workers share.

pub mod jobs;
pub mod part;
pub mod pictures;
pub mod policy;
pub mod queue;
pub mod report;
pub mod rollout;
pub mod servers;
pub mod validation;
