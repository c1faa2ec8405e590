//! `mact reproduce`: the paper's Table I in our simulator. Collects the three demonstration sets,
//! trains every row, evaluates each on held-out seeds and writes the table (ours beside the
//! paper's) to a Markdown file: [`table`] (rows, columns, the paper's figures), [`plan`] (what is
//! selected, budgets, the command line it echoes), [`layout`] (where each part lives, what each
//! cell is), [`run`] (the resumable stages) and [`markdown`] (`docs/RESULTS.md`); and [`ablation`],
//! the table of `scripts/ablate.sh`'s recipe ablations.

pub mod ablation;
pub mod archive;
pub mod layout;
pub mod markdown;
pub mod plan;
pub mod run;
pub mod table;
