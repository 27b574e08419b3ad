//! Random streams. Every draw comes from a ChaCha8 generator seeded by the job seed, on a
//! stream that names its purpose (and guess), so draws never depend on the order work is done
//! in, on threads or on workers.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Stream of the target noise.
pub const NOISE: u64 = 1;
/// Streams of initial guesses: `GUESS + g`.
pub const GUESS: u64 = 1 << 32;
/// Streams of PSI blocks: `PSI + (g << 20) + iteration`.
pub const PSI: u64 = 2 << 32;
/// Streams of the EnKF: `ENKF + (g << 20) + step`.
pub const ENKF: u64 = 3 << 32;

/// The generator of `stream` under `seed`.
pub fn rng(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(stream);
    r
}
/// Streams of synthetic patients: `PATIENT + seed`.
pub const PATIENT: u64 = 4 << 32;
