//! Evaluations of the method that need no AI service: [`recover`] renders
//! known materials with the fit's own renderer and measures how well the fit
//! finds them again (`texpro-flow eval recover`, run by [`command`]).

pub mod command;
pub mod recover;
