//! Workflow files: the TOML schema, and its validation into an immutable DAG.

pub mod source;
