//! Our own CPU kernels for the ops where flex 0.22 falls back to burn's generic decompositions
//! or stays on one thread at our sizes, written as burn backend-extension ops with their own
//! backward. Each has a public entry point that takes the same module burn would and falls back
//! to burn's own op where the kernel does not apply (another backend, groups, dilation, ...), so
//! the model's records and behaviour do not depend on which path ran.

pub mod adamw;
pub mod conv;
pub mod flex;
pub mod layer_norm;
pub mod lerp;
pub mod norm;
pub mod pool;
pub mod softmax;

pub use adamw::TrainingOptimizer;
pub use conv::conv2d;
pub use layer_norm::layer_norm;
pub use lerp::lerp;
pub use norm::batch_norm;
pub use pool::max_pool2d;
pub use softmax::softmax_last;
