//! The coordinator: the durable store, the scheduler of tasks and leases, the job drivers
//! that turn methods into tasks, and the gRPC services in front of them.

pub mod auth;
pub mod backup;
pub mod driver;
pub mod lock;
pub mod metrics;
pub mod scheduler;
pub mod service;
pub mod store;

pub use driver::{Farm, FarmConfig};
