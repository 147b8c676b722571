//! Adapters to the external AI services and their labelled offline backends.
