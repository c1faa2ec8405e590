//! Demonstrations: [`collect`] records scripted-expert episodes through a TissueScan server into
//! a [`dataset`] (LeRobot v3 layout, see `docs/dataset.md`).

pub mod collect;
pub mod dataset;
