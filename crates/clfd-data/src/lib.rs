//! The MCAP demonstration store.
//!
//! Not built yet: see the store issue.
