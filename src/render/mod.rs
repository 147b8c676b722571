//! Renderers: the exemplar render, the differentiable scene renderer, relighting.

pub mod exemplar;
pub mod relight;
