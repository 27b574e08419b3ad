//! The fetalfarm coordinator (the durable job store, the scheduler, the job drivers and the
//! gRPC services), its web page and metrics, and the client side of the researcher's CLI.

pub mod client;
pub mod farm;
pub mod server;
pub mod web;
