//! Deterministic procedural noise: hashed lattice value noise and fractal sums of it.
//!
//! Every pattern is a pure function of position and seed, so a scene renders the same bytes on
//! every machine and every run.

/// A 64-bit integer hash (SplitMix64 finaliser): good avalanche, no state.
#[inline]
pub fn hash64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// Uniform value in `[0, 1)` for a lattice point (one multiply-xorshift mix: the texture
/// needs decorrelated lattice values, not cryptographic ones).
#[inline]
fn lattice(ix: i64, iy: i64, seed: u64) -> f32 {
    let mut h =
        seed ^ (ix as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (iy as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    h = (h ^ (h >> 32)).wrapping_mul(0xD6E8_FEB8_6659_FD93);
    h ^= h >> 29;
    (h >> 40) as f32 / (1u64 << 24) as f32
}

/// `floor` without a libm call (x86-64's baseline has no rounding instruction, and this runs
/// per texture sample and per triangle).
#[inline]
pub fn fast_floor(x: f32) -> i64 {
    let i = x as i64;
    if (i as f32) > x {
        i - 1
    } else {
        i
    }
}

#[inline]
fn fade(t: f32) -> f32 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// Smooth value noise in `[0, 1)` with unit lattice spacing.
#[inline]
pub fn value_noise(x: f32, y: f32, seed: u64) -> f32 {
    let (ix, iy) = (fast_floor(x), fast_floor(y));
    let (tx, ty) = (fade(x - ix as f32), fade(y - iy as f32));
    let a = lattice(ix, iy, seed);
    let b = lattice(ix + 1, iy, seed);
    let c = lattice(ix, iy + 1, seed);
    let d = lattice(ix + 1, iy + 1, seed);
    let top = a + (b - a) * tx;
    let bottom = c + (d - c) * tx;
    top + (bottom - top) * ty
}

/// Fractal sum of `octaves` value noises, normalised to `[0, 1)`.
pub fn fbm(x: f32, y: f32, octaves: u32, seed: u64) -> f32 {
    let (mut sum, mut amp, mut freq, mut norm) = (0.0, 1.0, 1.0, 0.0);
    for o in 0..octaves {
        sum += amp * value_noise(x * freq, y * freq, seed.wrapping_add(o as u64 * 7919));
        norm += amp;
        amp *= 0.5;
        freq *= 2.03;
    }
    sum / norm
}

/// Thin network of lines (vessels, fibres): near 1 on the zero set of a noise field, 0
/// elsewhere; `sharpness` (an integer power) thins the lines.
pub fn ridges(x: f32, y: f32, sharpness: i32, seed: u64) -> f32 {
    let n = fbm(x, y, 3, seed);
    let r = 1.0 - (2.0 * n - 1.0).abs();
    r.powi(sharpness)
}

/// A fast stream of approximately Gaussian numbers (Irwin-Hall of 4 uniforms) for sensor
/// noise, deterministic in its seed.
pub struct NoiseStream {
    state: u64,
}

impl NoiseStream {
    pub fn new(seed: u64) -> Self {
        Self {
            state: hash64(seed) | 1,
        }
    }

    /// Zero mean, unit variance.
    #[inline]
    pub fn gaussian(&mut self) -> f32 {
        // xorshift64*
        self.state ^= self.state >> 12;
        self.state ^= self.state << 25;
        self.state ^= self.state >> 27;
        let r = self.state.wrapping_mul(0x2545_F491_4F6C_DD1D);
        let s = (r & 0xFFFF) + ((r >> 16) & 0xFFFF) + ((r >> 32) & 0xFFFF) + (r >> 48);
        // sum of 4 U(0, 65535): mean 131070, variance 4 * 65536^2 / 12
        (s as f32 - 131_070.0) / 37_837.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_deterministic_bounded_and_seed_dependent() {
        let a = fbm(3.7, -1.2, 4, 5);
        assert_eq!(a, fbm(3.7, -1.2, 4, 5));
        assert_ne!(a, fbm(3.7, -1.2, 4, 6));
        for i in 0..1000 {
            let v = value_noise(i as f32 * 0.37, i as f32 * -0.11, 9);
            assert!((0.0..1.0).contains(&v));
        }
    }

    #[test]
    fn gaussian_stream_has_unit_variance() {
        let mut s = NoiseStream::new(3);
        let xs: Vec<f32> = (0..100_000).map(|_| s.gaussian()).collect();
        let mean = xs.iter().sum::<f32>() / xs.len() as f32;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / xs.len() as f32;
        assert!(mean.abs() < 0.02 && (var - 1.0).abs() < 0.03, "{mean} {var}");
    }
}
