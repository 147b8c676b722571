//! The scheduler: items x stages in DAG order, in parallel, with failure isolation and progress.

pub mod process;
