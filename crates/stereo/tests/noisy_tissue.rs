//! The default SGM on a noisy, low-texture surface (issue 24: in-vivo tissue came out 0.41-0.62
//! dense with salt-and-pepper holes where OpenCV StereoSGBM gave 0.69-0.81). The pair is
//! generated here from a seed: a slanted plane (disparity 8 to 15.6 px) carrying a faint
//! texture (sinusoids of 9-40 px wavelength, about +-12 grey levels) with independent Gaussian
//! sensor noise of 5 grey levels in each view, like a real endoscope on tissue.

use stereo::{compute_disparity, GrayImage, SgmParams};

const W: usize = 256;
const H: usize = 192;

/// Disparity of the plane at left column `x`.
fn plane(x: f64) -> f64 {
    8.0 + 0.03 * x
}

/// Deterministic standard normal samples (LCG + Box-Muller): the test needs no `rand`.
struct Normal(u64);

impl Normal {
    fn uniform(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    fn sample(&mut self) -> f64 {
        let (u, v) = (self.uniform(), self.uniform());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

/// Left and right views and the true left-view disparity.
fn noisy_low_texture_pair(seed: u64, noise_levels: f64) -> (GrayImage, GrayImage, Vec<f32>) {
    let mut rng = Normal(seed);
    // (amplitude, wavelength x, wavelength y, phase)
    let waves: Vec<(f64, f64, f64, f64)> = (0..6)
        .map(|_| {
            let amp = 1.5 + 2.5 * rng.uniform();
            let lx = 9.0 + 31.0 * rng.uniform();
            let ly = 9.0 + 31.0 * rng.uniform();
            (amp, lx, ly, std::f64::consts::TAU * rng.uniform())
        })
        .collect();
    let texture = |u: f64, y: f64| {
        120.0
            + waves
                .iter()
                .map(|&(a, lx, ly, p)| a * (std::f64::consts::TAU * (u / lx + y / ly) + p).sin())
                .sum::<f64>()
    };
    let grey = |v: f64| v.round().clamp(0.0, 255.0) as u8;
    let mut left = Vec::with_capacity(W * H);
    let mut right = Vec::with_capacity(W * H);
    let mut truth = Vec::with_capacity(W * H);
    for y in 0..H {
        for x in 0..W {
            let (xf, yf) = (x as f64, y as f64);
            left.push(grey(texture(xf, yf) + noise_levels * rng.sample()));
            // Right column xr sees the left column xl with xl - plane(xl) = xr.
            let xl = (xf + 8.0) / (1.0 - 0.03);
            right.push(grey(texture(xl, yf) + noise_levels * rng.sample()));
            // The left border band has no match in the right view.
            truth.push(if xf - plane(xf) >= 0.0 {
                plane(xf) as f32
            } else {
                f32::INFINITY
            });
        }
    }
    (
        GrayImage::new(W, H, left).unwrap(),
        GrayImage::new(W, H, right).unwrap(),
        truth,
    )
}

/// (density among truth pixels, share of the valid ones off by more than 2 px).
fn score(params: &SgmParams, seed: u64) -> (f64, f64) {
    let (l, r, truth) = noisy_low_texture_pair(seed, 5.0);
    let disp = compute_disparity(&l, &r, params).unwrap();
    let (mut known, mut valid, mut bad) = (0usize, 0usize, 0usize);
    for (d, t) in disp.data().iter().zip(&truth) {
        if t.is_finite() {
            known += 1;
            if d.is_finite() {
                valid += 1;
                bad += usize::from((d - t).abs() > 2.0);
            }
        }
    }
    (valid as f64 / known as f64, bad as f64 / valid.max(1) as f64)
}

fn range() -> SgmParams {
    SgmParams {
        num_disp: 32,
        ..SgmParams::default()
    }
}

/// The default before issue 24's fix: census on the raw views, p1/p2 10/120.
fn previous_default() -> SgmParams {
    SgmParams {
        census_smoothing: false,
        p1: 10,
        p2: 120,
        ..range()
    }
}

// Measured: density 0.934 / 0.886 / 0.823 at 0.3 / 1.0 / 5.5 % bad for seeds 1-3; the
// previous default 0.648 / 0.573 / 0.391 at 2.8 / 3.9 / 10.1 %.
const MIN_DENSITY: f64 = 0.80;
const MAX_BAD: f64 = 0.06;

#[test]
fn default_is_dense_and_right_on_noisy_low_texture() {
    for seed in [1, 2, 3] {
        let (density, bad) = score(&range(), seed);
        let (old_density, old_bad) = score(&previous_default(), seed);
        eprintln!(
            "seed {seed}: density {density:.3}, bad2 among valid {bad:.4} \
             (previous default {old_density:.3}, {old_bad:.4})"
        );
        assert!(density >= MIN_DENSITY, "seed {seed}: density {density}");
        assert!(bad <= MAX_BAD, "seed {seed}: bad {bad}");
        // The bounds mean something: the previous default misses them on the same pair.
        assert!(old_density < MIN_DENSITY, "seed {seed}: previous default {old_density}");
    }
}
