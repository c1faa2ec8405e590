//! Demonstrations -> training batches: [`frames`] (decoded once, held in memory), [`pixels`]
//! (resize and input scaling, shared with the policy), [`normalise`] (positions) and
//! [`windows`] (the windows of a batch and their tensors).

pub mod frames;
pub mod normalise;
pub mod pixels;
pub mod windows;
