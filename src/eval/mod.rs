//! Evaluations of finished runs: [`table`] scores a run with synthetic
//! references against their hidden ground truth (`texpro-flow eval run`).

pub mod table;
