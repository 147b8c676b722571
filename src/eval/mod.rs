//! Evaluations of the method: [`table`] scores a finished run with synthetic
//! references against their hidden ground truth (`texpro-flow eval run`);
//! [`recover`] renders known materials with the fit's own renderer and
//! measures how well the fit finds them again (`texpro-flow eval recover`,
//! run by [`command`]), which needs no AI service.

pub mod command;
pub mod recover;
pub mod table;
