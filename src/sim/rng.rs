//! Deterministic random numbers for the simulator: ChaCha streams derived from (seed, purpose, index), and a
//! counter-based hash for per-ray noise so that parallel ray casting gives the same bytes in any order.
//!
//! Nothing here may depend on thread scheduling, wall-clock time or hash-map iteration order.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// SplitMix64 finaliser: a fast, well-mixed 64-bit hash.
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Hash of several words (order matters).
pub fn hash_words(words: &[u64]) -> u64 {
    words
        .iter()
        .fold(0x51_7CC1_B727_220A_u64, |h, &w| mix64(h ^ mix64(w)))
}

/// Uniform in [0, 1) from a hash value (24 random bits, exact in f32).
pub fn unit_f32(h: u64) -> f32 {
    (h >> 40) as f32 / (1u64 << 24) as f32
}

/// A standard-normal sample from a hash value (Box–Muller on two derived uniforms).
pub fn normal_f32(h: u64) -> f32 {
    let u1 = ((mix64(h) >> 11) as f64 + 1.0) / (1u64 << 53) as f64;
    let u2 = (mix64(h ^ 0xA5A5_A5A5) >> 11) as f64 / (1u64 << 53) as f64;
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

/// An approximately standard-normal sample (Irwin–Hall sum of four 16-bit uniforms, σ = 1): cheap enough for
/// every ray; tails are cut at ±3.46.
pub fn approx_normal_f32(h: u64) -> f32 {
    let s: u32 = (0..4).map(|k| ((h >> (16 * k)) & 0xFFFF) as u32).sum();
    (s as f32 / 65536.0 - 2.0) * 3f32.sqrt()
}

/// Named purposes of RNG streams, so that adding a stream never shifts another one.
#[derive(Debug, Clone, Copy)]
#[repr(u64)]
pub enum Stream {
    /// World layout (network, buildings, furniture).
    World = 1,
    /// Per-drive variable objects (parked cars, pedestrians).
    Variant = 2,
    /// Per-drive route and speed profile.
    Route = 3,
    /// Per-drive odometry errors.
    Odometry = 4,
    /// Per-scan sensor noise.
    Scan = 5,
}

/// A ChaCha RNG for `(seed, stream, index)`.
pub fn stream(seed: u64, s: Stream, index: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(hash_words(&[seed, s as u64, index]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uniform_and_normal_are_sane() {
        let n = 20000u64;
        let (mut s, mut s2, mut su) = (0.0f64, 0.0f64, 0.0f64);
        for i in 0..n {
            let h = hash_words(&[7, i]);
            let u = unit_f32(h) as f64;
            assert!((0.0..1.0).contains(&u));
            su += u;
            let g = normal_f32(h) as f64;
            s += g;
            s2 += g * g;
        }
        let nf = n as f64;
        assert!((su / nf - 0.5).abs() < 0.01);
        assert!((s / nf).abs() < 0.03);
        assert!((s2 / nf - 1.0).abs() < 0.05);
        assert_ne!(hash_words(&[1, 2]), hash_words(&[2, 1]));
    }
}
