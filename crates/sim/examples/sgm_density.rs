//! Density and bad pixels of the default SGM on the simulator's noisiest tissue pairs, against
//! the renderer's true disparity (issue 24: on in-vivo pairs ours was 0.41-0.62 dense where
//! OpenCV StereoSGBM is 0.69-0.81).
//!
//! ```text
//! cargo run --release -p dissect-sim --example sgm_density -- [--size WxH] [--seeds 1,2,3]
//!     [--noise 2,5,8] [--exposure E] [--instrument] [--dump DIR]
//!     [--uniq N] [--lr N|none] [--speckle N] [--speckle-range PX] [--no-median] [--no-smoothing] [--paths 8|4]
//!     [--p1 N] [--p2 N] [--gamma G|none] [--prefilter]
//! ```
//! Scenes: liver and chicken, tissue alone (no instrument unless `--instrument`), each seed and
//! sensor-noise level (standard deviation in grey levels; the default render uses 2). The
//! disparity range is the loop's (`app::procedure::sgm_params_for` over 4-16 cm). Per pair it
//! prints one `RESULT` line: density (valid share of the pixels the truth sees in both views),
//! bad1/bad2 (share of the valid pixels off by more than 1 / 2 px) and bad2_all (valid and off
//! by more than 2 px, as a share of all truth pixels). `--dump DIR` writes, per pair,
//! `DIR/<name>/{left,right}.png` (grey, what SGM matches), `{left,right}_rgb.png`, `gt.pfm`
//! (+inf where not visible in both views), `ours.pfm` and `range.txt` (`min_disp num_disp`),
//! which `bench/compare_sgm_density.sh` feeds to OpenCV.

use sim::camera::RigOptions;
use sim::scene::SceneKind;
use sim::world::{SimWorld, WorldOptions};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;
use stereo::{write_pfm, Disparity, PathMode, SgmMatcher, SgmParams};

struct Args {
    size: (usize, usize),
    seeds: Vec<u64>,
    noise: Vec<f32>,
    exposure: Option<f32>,
    instrument: bool,
    dump: Option<PathBuf>,
    params: SgmParams,
}

fn list<T: std::str::FromStr>(flag: &str, v: &str) -> Result<Vec<T>, String> {
    v.split(',')
        .map(|s| s.trim().parse::<T>().map_err(|_| format!("{flag}: bad value {s:?}")))
        .collect()
}

fn parse() -> Result<Args, String> {
    let mut a = Args {
        size: (640, 512),
        seeds: vec![1, 2, 3],
        noise: vec![2.0, 5.0, 8.0],
        exposure: None,
        instrument: false,
        dump: None,
        params: SgmParams::default(),
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut val = || it.next().ok_or_else(|| format!("{flag} needs a value"));
        let num = |s: String| s.parse::<f64>().map_err(|e| format!("{flag}: {e}"));
        match flag.as_str() {
            "--size" => {
                let v = val()?;
                let (w, h) = v.split_once('x').ok_or("--size wants WxH")?;
                a.size = (
                    w.parse().map_err(|_| "--size: bad width")?,
                    h.parse().map_err(|_| "--size: bad height")?,
                );
            }
            "--seeds" => a.seeds = list(&flag, &val()?)?,
            "--noise" => a.noise = list(&flag, &val()?)?,
            "--exposure" => a.exposure = Some(num(val()?)? as f32),
            "--instrument" => a.instrument = true,
            "--dump" => a.dump = Some(PathBuf::from(val()?)),
            "--uniq" => a.params.uniqueness_ratio = num(val()?)? as u8,
            "--lr" => {
                let v = val()?;
                a.params.lr_max_diff_px = if v == "none" { None } else { Some(num(v)? as u32) };
            }
            "--speckle" => a.params.speckle_window_px = num(val()?)? as usize,
            "--speckle-range" => a.params.speckle_range_px = num(val()?)? as f32,
            "--no-median" => a.params.median = false,
            "--no-smoothing" => a.params.census_smoothing = false,
            "--gamma" => {
                let v = val()?;
                a.params.p2_intensity_scale = if v == "none" { None } else { Some(num(v)? as f32) };
            }
            "--prefilter" => a.params.prefilter = Some(stereo::BilateralParams::default()),
            "--p1" => a.params.p1 = num(val()?)? as u16,
            "--p2" => a.params.p2 = num(val()?)? as u16,
            "--paths" => {
                a.params.paths = match val()?.as_str() {
                    "8" => PathMode::Eight,
                    "4" => PathMode::Four,
                    other => return Err(format!("--paths: want 8 or 4, got {other}")),
                }
            }
            other => return Err(format!("unknown flag {other}")),
        }
    }
    Ok(a)
}

/// The loop's disparity range for depths 4-16 cm (as `app::procedure::sgm_params_for`).
fn loop_range(fx_px: f64, baseline_m: f64) -> (i32, u32) {
    let d = |z: f64| fx_px * baseline_m / z;
    let (d_near, d_far) = (d(0.04), d(0.16));
    let min_disp = (d_far.floor() as i32 - 2).max(0);
    let num_disp = (((d_near.ceil() as i32 + 2 - min_disp).max(16) as u32).div_ceil(16)) * 16;
    (min_disp, num_disp)
}

fn run(a: &Args) -> Result<(), Box<dyn std::error::Error>> {
    let (w, h) = a.size;
    println!(
        "{w}x{h}, tissue{} , SGM {:?} uniq {} lr {:?} median {} speckle {}/{} px",
        if a.instrument { " and instrument" } else { " alone" },
        a.params.paths,
        a.params.uniqueness_ratio,
        a.params.lr_max_diff_px,
        a.params.median,
        a.params.speckle_window_px,
        a.params.speckle_range_px
    );
    for kind in [SceneKind::Liver, SceneKind::Chicken] {
        for &seed in &a.seeds {
            for &noise in &a.noise {
                let mut options = WorldOptions::new(kind, seed);
                if !a.instrument {
                    options.instrument = None;
                }
                options.rig = RigOptions {
                    width: w,
                    height: h,
                    ..RigOptions::default()
                };
                options.render.noise_levels = noise;
                if let Some(e) = a.exposure {
                    options.render.exposure = e;
                }
                let mut world = SimWorld::new(&options)?;
                let (fx, baseline) = (world.camera.rig().rectified.fx, world.camera.rig().baseline_m);
                let frame = world.camera.render_with(false);
                let (left, right) = (frame.left_rect.to_gray(), frame.right_rect.to_gray());
                let (min_disp, num_disp) = loop_range(fx, baseline);
                let mut matcher = SgmMatcher::new(SgmParams {
                    min_disp,
                    num_disp,
                    ..a.params.clone()
                })?;
                matcher.compute(&left, &right)?; // warm-up
                let t = Instant::now();
                let disp = matcher.compute(&left, &right)?;
                let ms = t.elapsed().as_secs_f64() * 1e3;
                let m = measure(disp.data(), &frame.disparity_px);
                let name = format!("{}_s{seed}_n{noise}", format!("{kind:?}").to_lowercase());
                println!(
                    "RESULT {name} ours density {:.4} bad1 {:.4} bad2 {:.4} bad2_all {:.4} ms {ms:.1} range {min_disp}+{num_disp}",
                    m.density, m.bad1, m.bad2, m.bad2_all
                );
                if let Some(dir) = &a.dump {
                    let dir = dir.join(&name);
                    std::fs::create_dir_all(&dir)?;
                    imaging::write_png(dir.join("left.png"), &left)?;
                    imaging::write_png(dir.join("right.png"), &right)?;
                    imaging::write_png(dir.join("left_rgb.png"), &frame.left_rect)?;
                    imaging::write_png(dir.join("right_rgb.png"), &frame.right_rect)?;
                    write_pfm(dir.join("gt.pfm"), &Disparity::new(w, h, frame.disparity_px.clone())?)?;
                    write_pfm(dir.join("ours.pfm"), &disp)?;
                    std::fs::write(dir.join("range.txt"), format!("{min_disp} {num_disp}\n"))?;
                }
            }
        }
    }
    Ok(())
}

struct Measure {
    density: f64,
    bad1: f64,
    bad2: f64,
    bad2_all: f64,
}

fn measure(estimate: &[f32], truth: &[f32]) -> Measure {
    let (mut gt, mut valid, mut bad1, mut bad2) = (0usize, 0usize, 0usize, 0usize);
    for (d, t) in estimate.iter().zip(truth) {
        if !t.is_finite() {
            continue;
        }
        gt += 1;
        if d.is_finite() {
            valid += 1;
            bad1 += usize::from((d - t).abs() > 1.0);
            bad2 += usize::from((d - t).abs() > 2.0);
        }
    }
    let share = |n: usize, of: usize| n as f64 / of.max(1) as f64;
    Measure {
        density: share(valid, gt),
        bad1: share(bad1, valid),
        bad2: share(bad2, valid),
        bad2_all: share(bad2, gt),
    }
}

fn main() -> ExitCode {
    match parse().map_err(Into::into).and_then(|a| run(&a)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sgm_density: {e}");
            ExitCode::FAILURE
        }
    }
}
