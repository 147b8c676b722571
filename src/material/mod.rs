//! Procedural material graphs: ops with forward and adjoint, graph files, the
//! embedded library.
//!
//! A material is a DAG of image ops evaluated on the tileable unit square at
//! any resolution (see [`image`] for the pixel convention). Every op has a
//! forward kernel and a hand-written adjoint (vector-Jacobian product) next to
//! it ([`ops`]); the graph runs the adjoints in reverse topological order over
//! a tape of the forward's images. We wrote this small tape rather than using
//! a general autodiff framework (candle): the graph is a handful of coarse
//! image ops, so a per-op VJP is simpler, faster on CPU (one rayon loop per op,
//! no per-element graph), and each op can be checked against finite
//! differences on its own.

pub mod commands;
pub mod embedded;
pub mod fit;
pub mod graph;
pub mod image;
pub mod library;
pub mod ops;
pub mod png;
#[cfg(test)]
mod tests;
