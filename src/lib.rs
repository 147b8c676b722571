//! texpro-flow: text-guided PBR texturing with procedural materials (the TexPro
//! method), shaped as a declarative, content-addressed workflow runner.
//!
//! The pipeline (render part masks, select views, generate references, segment
//! them, ask a multimodal LLM for material categories, match procedural
//! materials, fit them and the lighting by differentiable rendering, export) is
//! declared as a TOML DAG of stages (see [`workflow`]). The runner ([`exec`])
//! hashes each stage's inputs into a key of the content-addressed [`cache`], so a
//! run resumes where it stopped and a changed parameter reruns only what depends
//! on it. Stage kinds live in [`stages`], behind the small trait of [`stage`].
//!
//! Native work (meshes and ray casting in [`geometry`], image filters in
//! [`imaging`], procedural materials with adjoints in [`material`], rendering in
//! [`render`], optimisation in [`optim`], export in [`export`]) is plain Rust;
//! large models are reached through the adapters of [`services`], which also
//! hold the labelled offline backends.

/// `println!` for what the commands print on stdout. A closed stdout (as in
/// `texpro-flow show .. | head -1`) ends the process quietly with the status a
/// shell gives a process killed by `SIGPIPE`, as Unix tools do, instead of
/// panicking; any other write error is reported and exits 1.
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        if let Err(err) = writeln!(std::io::stdout().lock(), $($arg)*) {
            $crate::util::stdout_failed(&err);
        }
    }};
}

pub mod agent;
pub mod cache;
pub mod cli;
pub mod dataset;
pub mod demo_bench;
pub mod eval;
pub mod exec;
pub mod export;
pub mod features;
pub mod geometry;
pub mod imaging;
pub mod material;
pub mod optim;
pub mod render;
pub mod report;
pub mod services;
pub mod slurm;
pub mod stage;
pub mod stages;
pub mod util;
pub mod workflow;
