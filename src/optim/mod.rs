//! Losses, Adam and schedules for fitting materials and lights.
