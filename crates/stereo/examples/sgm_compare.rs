//! Benchmark and accuracy of our SGM on Middlebury Aloe.
//!
//! ```text
//! cargo run -p dissect-stereo --example sgm_compare -- [--size 640x480|half] [--runs N]
//!     [--dump DIR] [--p1 N] [--p2 N] [--gamma G|none] [--num-disp N] [--min-disp N] [--uniq N] [--lr N|none] [--speckle N] [--speckle-range PX] [--no-median] [--no-smoothing]
//!     [--prefilter | --bilateral R,SIGMA_SPACE,SIGMA_RANGE] [--fill | --fill-too] [--kernel auto|avx2|portable] [--only 8|4]
//! ```
//! Prints, per path mode, the median wall time per frame over `--runs` runs, the stage times of
//! the last run, and the share of ground-truth pixels missing or off by more than 2 px.
//! `--dump DIR` writes the resized inputs (`left.png`, `right.png`, and colour
//! `left_rgb.png`, `right_rgb.png`) and ground truth
//! (`gt.pfm`) plus our disparities (`sgm8.pfm`, `sgm4.pfm`) so that `bench/compare_sgm.sh` can
//! run OpenCV on exactly the same pixels.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;
use stereo::{evaluate, load_middlebury_gt, write_pfm, BilateralParams, Kernel, PathMode, SgmMatcher, SgmParams};

struct Args {
    size: (usize, usize),
    runs: usize,
    dump: Option<PathBuf>,
    params: SgmParams,
    data: PathBuf,
    kernel: Kernel,
    modes: Vec<(&'static str, PathMode)>,
    fill_too: bool,
}

fn parse() -> Result<Args, String> {
    let mut a = Args {
        size: (640, 480),
        runs: 7,
        dump: None,
        params: SgmParams::default(),
        data: PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/middlebury_aloe"),
        kernel: Kernel::Auto,
        modes: vec![("sgm8", PathMode::Eight), ("sgm4", PathMode::Four)],
        fill_too: false,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut val = || it.next().ok_or_else(|| format!("{flag} needs a value"));
        let num = |s: String| s.parse::<f64>().map_err(|e| format!("{flag}: {e}"));
        match flag.as_str() {
            "--size" => {
                let v = val()?;
                a.size = if v == "half" {
                    (641, 555)
                } else {
                    let (w, h) = v.split_once('x').ok_or("--size wants WxH or half")?;
                    (
                        w.parse().map_err(|_| "bad width")?,
                        h.parse().map_err(|_| "bad height")?,
                    )
                };
            }
            "--runs" => a.runs = num(val()?)?.max(1.0) as usize,
            "--dump" => a.dump = Some(PathBuf::from(val()?)),
            "--data" => a.data = PathBuf::from(val()?),
            "--p1" => a.params.p1 = num(val()?)? as u16,
            "--p2" => a.params.p2 = num(val()?)? as u16,
            "--gamma" => {
                let v = val()?;
                a.params.p2_intensity_scale = if v == "none" { None } else { Some(num(v)? as f32) };
            }
            "--uniq" => a.params.uniqueness_ratio = num(val()?)? as u8,
            "--num-disp" => a.params.num_disp = num(val()?)? as u32,
            "--min-disp" => a.params.min_disp = num(val()?)? as i32,
            "--lr" => {
                let v = val()?;
                a.params.lr_max_diff_px = if v == "none" { None } else { Some(num(v)? as u32) };
            }
            "--speckle" => a.params.speckle_window_px = num(val()?)? as usize,
            "--speckle-range" => a.params.speckle_range_px = num(val()?)? as f32,
            "--no-median" => a.params.median = false,
            "--no-smoothing" => a.params.census_smoothing = false,
            "--prefilter" => a.params.prefilter = Some(BilateralParams::default()),
            "--bilateral" => {
                // radius,sigma_space,sigma_range
                let v = val()?;
                let f: Vec<f64> = v
                    .split(',')
                    .map(|x| x.parse::<f64>().map_err(|e| format!("--bilateral: {e}")))
                    .collect::<Result<_, _>>()?;
                if f.len() != 3 {
                    return Err("--bilateral wants radius,sigma_space,sigma_range".into());
                }
                a.params.prefilter = Some(BilateralParams {
                    radius_px: f[0] as usize,
                    sigma_space_px: f[1] as f32,
                    sigma_range: f[2] as f32,
                });
            }
            "--fill" => a.params.fill_invalid = true,
            "--fill-too" => a.fill_too = true,
            "--only" => {
                a.modes = match val()?.as_str() {
                    "8" => vec![("sgm8", PathMode::Eight)],
                    "4" => vec![("sgm4", PathMode::Four)],
                    other => return Err(format!("--only: 8 or 4, not {other}")),
                }
            }
            "--kernel" => {
                a.kernel = match val()?.as_str() {
                    "auto" => Kernel::Auto,
                    "avx2" => Kernel::Avx2,
                    "portable" => Kernel::Portable,
                    other => return Err(format!("--kernel: auto|avx2|portable, not {other}")),
                }
            }
            other => return Err(format!("unknown argument {other}")),
        }
    }
    Ok(a)
}

fn run(a: &Args) -> Result<(), Box<dyn std::error::Error>> {
    let (w, h) = a.size;
    let left = imaging::read_gray(a.data.join("aloeL.jpg"))?.resize_area(w, h)?;
    let right = imaging::read_gray(a.data.join("aloeR.jpg"))?.resize_area(w, h)?;
    let gt = load_middlebury_gt(a.data.join("aloeGT.png"), w, h)?;
    if let Some(dir) = &a.dump {
        std::fs::create_dir_all(dir)?;
        imaging::write_png(dir.join("left.png"), &left)?;
        imaging::write_png(dir.join("right.png"), &right)?;
        // Colour views too: OpenCV's reference settings (P1 = 8*3*25) are for 3 channels.
        for (side, file) in [("left", "aloeL.jpg"), ("right", "aloeR.jpg")] {
            let rgb = imaging::read_rgb(a.data.join(file))?.resize_area(w, h)?;
            imaging::write_png(dir.join(format!("{side}_rgb.png")), &rgb)?;
        }
        write_pfm(dir.join("gt.pfm"), &gt)?;
    }
    println!(
        "Aloe {w}x{h}, disparities {}..{}, {} runs, threads {}",
        a.params.min_disp,
        a.params.min_disp + a.params.num_disp as i32,
        a.runs,
        rayon::current_num_threads()
    );
    let mut variants: Vec<(String, PathMode, bool)> = a
        .modes
        .iter()
        .map(|&(name, mode)| (name.to_string(), mode, a.params.fill_invalid))
        .collect();
    if a.fill_too && !a.params.fill_invalid {
        variants.extend(a.modes.iter().map(|&(name, mode)| (format!("{name}_fill"), mode, true)));
    }
    for (name, mode, fill_invalid) in variants {
        let mut matcher = SgmMatcher::new(SgmParams {
            paths: mode,
            fill_invalid,
            ..a.params.clone()
        })?;
        matcher.set_kernel(a.kernel);
        let mut times = Vec::with_capacity(a.runs);
        let cpu0 = process_cpu_s();
        let mut disp = matcher.compute(&left, &right)?; // warm-up: buffers, page faults
        for _ in 0..a.runs {
            let t = Instant::now();
            disp = matcher.compute(&left, &right)?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let cpu_ms = cpu0
            .zip(process_cpu_s())
            .map(|(a0, a1)| (a1 - a0) * 1e3 / a.runs as f64);
        times.sort_by(f64::total_cmp);
        let median_ms = times[times.len() / 2];
        let min_ms = times[0];
        let acc = evaluate(&disp, &gt, 2.0)?;
        let st = matcher.last_stage_times();
        println!(
            "RESULT {name} ms_per_frame {median_ms:.1} min_ms {min_ms:.1} bad2_percent {:.2} density_percent {:.2} bad2_filled_percent {:.2}",
            100.0 * acc.bad_fraction,
            100.0 * acc.density,
            100.0 * acc.bad_fraction_of_filled
        );
        // Where the misses are: pixels the right view cannot see (occluded, from the ground
        // truth) versus the rest.
        let occluded = stereo::occlusion_mask(&gt);
        let visible: Vec<bool> = occluded.iter().map(|o| !o).collect();
        let nonocc = stereo::evaluate_where(&disp, &gt, &visible, 2.0)?;
        let occ = stereo::evaluate_where(&disp, &gt, &occluded, 2.0)?;
        println!(
            "  occluded {:.2}% of gt pixels ({:.1}% of them invalid); non-occluded: bad2 {:.2}% at density {:.2}% ({:.2}% bad among filled)",
            100.0 * occ.gt_pixels as f64 / acc.gt_pixels as f64,
            100.0 * (1.0 - occ.density),
            100.0 * nonocc.bad_fraction,
            100.0 * nonocc.density,
            100.0 * nonocc.bad_fraction_of_filled
        );
        if let Some(cpu) = cpu_ms {
            println!("  cpu ms per frame (all threads): {cpu:.1}");
        }
        println!(
            "  stages ms: prefilter {:.1} census {:.1} aggregation+wta {:.1} post {:.1} (median {:.1})",
            st.prefilter.as_secs_f64() * 1e3,
            st.census.as_secs_f64() * 1e3,
            st.aggregation.as_secs_f64() * 1e3,
            st.post_filter.as_secs_f64() * 1e3,
            st.median.as_secs_f64() * 1e3
        );
        if let Some(dir) = &a.dump {
            write_pfm(dir.join(format!("{name}.pfm")), &disp)?;
        }
    }
    Ok(())
}

/// CPU seconds spent by all threads of this process so far (Linux schedstat, ns resolution):
/// less disturbed than wall time when other jobs share the cores. Idle rayon workers spin for
/// a while, so with several threads this overstates the work; run with RAYON_NUM_THREADS=1
/// to compare code versions.
fn process_cpu_s() -> Option<f64> {
    let mut ns = 0u64;
    for task in std::fs::read_dir("/proc/self/task").ok()? {
        let stat = std::fs::read_to_string(task.ok()?.path().join("schedstat")).ok()?;
        ns += stat.split_whitespace().next()?.parse::<u64>().ok()?;
    }
    Some(ns as f64 * 1e-9)
}

fn main() -> ExitCode {
    let args = match parse() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("sgm_compare: {e}");
            return ExitCode::from(2);
        }
    };
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sgm_compare: {e}");
            ExitCode::FAILURE
        }
    }
}
