//! The Stage trait, artefact types and the registry of stage kinds.
