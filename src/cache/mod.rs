//! The content-addressed store: blobs, action entries, keys, locks, the run ledger, gc and verify.
