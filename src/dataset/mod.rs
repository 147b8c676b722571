//! Dataset adapters: turn a dataset description into items with stable ids.
