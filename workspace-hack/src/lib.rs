//! No code: a dependency of `mact` whose only job is the features in its `Cargo.toml`.
