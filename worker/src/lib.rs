//! The worker (filled in with the farm).
