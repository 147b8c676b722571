//! Losses, Adam and schedules for fitting materials and lights, and the fit
//! itself: [`loss`] is the paper's objective (eq. 2-6), [`adam`] and
//! [`schedule`] the optimiser, [`prior`] the weak priors that decide what
//! the images cannot, [`balance`] the references' white balance, [`placement`] the trial search of pattern offsets, [`visibility`] which
//! parameters a view can show, and [`fit`] the two-stage optimisation of
//! section 3.5 over the scene renderer of [`crate::render`].

pub mod adam;
pub mod balance;
pub mod bench;
pub mod fit;
pub mod loss;
pub mod placement;
pub mod prior;
pub mod schedule;
pub mod uv_scale;
pub mod visibility;
