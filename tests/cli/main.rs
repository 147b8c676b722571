//! Integration tests: one binary that drives the real `texpro-flow` CLI, so a
//! test reads like a transcript of what a user types and sees.

mod bad_inputs;
mod concurrency;
mod corpus;
mod datasets;
mod demo;
mod determinism;
mod disk;
mod eval;
mod export;
mod fake_a1111;
mod fuzz;
mod harness;
mod kill;
mod matcher_server;
mod matching;
mod optimize;
mod real_protocols;
mod report;
mod runner;
mod security;
mod services;
mod slurm;
mod support;
