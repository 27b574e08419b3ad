//! The wire protocol (filled in with the farm).
