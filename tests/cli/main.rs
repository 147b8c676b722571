//! Integration tests: one binary that drives the real `texpro-flow` CLI, so a
//! test reads like a transcript of what a user types and sees.

mod bad_inputs;
mod export;
mod report;
mod runner;
mod slurm;
mod support;
