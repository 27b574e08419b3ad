//! The model: its 72 parameters, its 59 tracings, and the kernel that integrates the 29 ODEs
//! and 30 algebraic equations over f64 or SIMD lanes.

pub mod dual;
pub mod fastmath;
mod kernel;
pub mod lanes;
pub mod params;
pub mod simd;
pub mod tracings;
mod wide;

pub use kernel::*;
