//! Renderers: the exemplar render, the differentiable scene renderer, relighting.
//!
//! The scene renderer of the optimisation is split by when its work happens:
//! [`scene`] describes the adaptive room and its lights, [`prepare`] casts
//! every ray once per scene and view, [`texture`] packs a part's maps into a
//! mip pyramid, and [`shade`] shades and differentiates every iteration.
//! [`relight`] renders a fitted model under new lighting (environment maps,
//! point lights) for the preview and for relit scores.

pub mod exemplar;
pub mod prepare;
pub mod relight;
pub mod scene;
pub mod scene_renderer;
pub mod shade;
pub mod texture;
