//! `dissect bench ...`: the speed figures users care about, measured here and now.

use std::time::Instant;

use anyhow::Result;
use calibration::arm::fit::{fit_arm, FitOptions};
use calibration::arm::simulate::{simulate_sweeps, SweepSettings};
use clap::Subcommand;
use geometry::{Pose, Vector3};
use kinematics::{ik_statistics, psm_nominal, random_ik_cases, solve_ik, ArmKind, IkOptions, PsmTool};

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// IK convergence rate and solve time on random reachable targets.
    Ik {
        #[arg(long, default_value_t = 10_000)]
        count: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Arm calibration fit time on the default simulated sweeps.
    Calib {
        #[arg(long, default_value_t = 3)]
        repeats: usize,
    },
    /// Simulator: milliseconds per rendered stereo pair with ground truth.
    Render {
        #[arg(long, default_value_t = 640)]
        width: usize,
        #[arg(long, default_value_t = 512)]
        height: usize,
        #[arg(long, default_value_t = 20)]
        frames: usize,
    },
    /// Perception model: milliseconds per frame for each stage (prepare, network, decode) on
    /// freshly rendered frames of both scenes.
    Vision {
        /// Model file; the built-in default model when left out.
        #[arg(long)]
        model: Option<std::path::PathBuf>,
        #[arg(long, default_value_t = 640)]
        width: usize,
        #[arg(long, default_value_t = 512)]
        height: usize,
        #[arg(long, default_value_t = 20)]
        frames: usize,
    },
    /// Stereo matching: warm milliseconds per frame of SGM with 8 and with 4 paths (median of
    /// `--repeats`), on a given rectified pair or on a rendered 640x480 liver frame.
    Stereo {
        /// Rectified left image; with `--right`. A rendered 640x480 frame when left out.
        #[arg(long, requires = "right")]
        left: Option<std::path::PathBuf>,
        #[arg(long, requires = "left")]
        right: Option<std::path::PathBuf>,
        #[arg(long, default_value_t = 128)]
        num_disp: u32,
        #[arg(long, default_value_t = 15)]
        repeats: usize,
        /// Print `{"paths8_ms":..,"paths4_ms":..}` (medians) instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Tip localisation as the loop does it, against the true tip, on --frames fresh frames
    /// (after the procedure's calibration and registration): fused, vision only, kinematics only.
    Tip {
        #[arg(long, default_value_t = 200)]
        frames: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value = "liver")]
        scene: String,
        /// The run's settings (`dissect run --print-config`; its `scene` and `seed` are
        /// --scene's and --seed's): the tip filter's, the procedure's, the camera's.
        #[arg(long)]
        config: Option<std::path::PathBuf>,
        /// Folder for the endoscope calibration's cache.
        #[arg(long, default_value = "dissect-bench-tip")]
        out: std::path::PathBuf,
        /// Print `{"fused_mm":{"median":..,"p95":..},"vision_mm":{..},..}` instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// A seeded fault campaign: each run injects one fault (keypoint dropout, frame drop,
    /// latency spike, arm link loss, energy-switch error, bad frame, encoder slip, keypoint
    /// bias, in turn) mid-path with energy on, and checks the answer: energy off within one
    /// control cycle, no energy off the path, the arm holding, an abort reason. Exits non-zero
    /// if any run fails a check.
    ///
    /// Each run writes its report under --out/run-I/.
    Faults {
        #[arg(long, default_value_t = 12)]
        runs: usize,
        /// Settings for every run (as `dissect run --config`).
        #[arg(long)]
        config: Option<std::path::PathBuf>,
        /// At most this many boundary points per run.
        #[arg(long, default_value_t = 3)]
        points: usize,
        #[arg(long, default_value = "dissect-bench-faults")]
        out: std::path::PathBuf,
        /// Print every run as one JSON array instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// The procedure (`dissect run`) over seeds 1..=N of each scene: the table.
    ///
    /// Each run writes its report under --out/SCENE-SEED/.
    Run {
        #[arg(long, default_value_t = 10)]
        seeds: u64,
        /// Settings for every run (as `dissect run --config`).
        #[arg(long)]
        config: Option<std::path::PathBuf>,
        /// At most this many boundary points per run (0: the whole boundary).
        #[arg(long, default_value_t = 0)]
        points: usize,
        /// Breathing-like tissue motion in every run (as `dissect run --motion`).
        #[arg(long)]
        motion: bool,
        #[arg(long, default_value = "dissect-bench-run")]
        out: std::path::PathBuf,
        /// Print every run's report.json as one JSON array instead of the table.
        #[arg(long)]
        json: bool,
    },
}

/// `dissect bench run`: one row per run, then each scene's means.
fn bench_run(
    seeds: u64,
    config: Option<&std::path::Path>,
    points: usize,
    motion: bool,
    out: &std::path::Path,
    json: bool,
) -> Result<()> {
    if seeds == 0 {
        anyhow::bail!("--seeds: 0 (at least 1)");
    }
    let mut base = match config {
        Some(path) => app::run_config::RunConfig::load(path)?,
        None => app::run_config::RunConfig::default(),
    };
    if motion {
        base.motion = app::run_config::MotionConfig::breathing();
    }
    let stop = std::sync::atomic::AtomicBool::new(false);
    let mut reports = Vec::new();
    if !json {
        println!("| scene | seed | completed | boundary points | tracking mean / std (mm) | true tip to path (mm) | planned to true boundary mean / max (mm) | its depth error mean (mm) | deliveries to true boundary mean / max (mm) | > 1 mm off | tip height at deliveries mean (mm) | energy on (s) | tissue motion (mm) | path motion error mean / max (mm) | duration (s) | pipeline (Hz) | abort reason |");
        println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    }
    for scene in ["liver", "chicken"] {
        for seed in 1..=seeds {
            let mut config = base.clone();
            config.scene = scene.into();
            config.seed = seed;
            if points > 0 {
                config.procedure.max_path_points = points;
            }
            let report = app::run_sim_and_report(&config, &out.join(format!("{scene}-{seed}")), &stop)?;
            if !json {
                println!(
                    "| {scene} | {seed} | {} | {} | {:.3} / {:.3} | {:.3} | {:.3} / {:.3} | {:+.3} | {:.3} / {:.3} | {} of {} | {:+.3} | {:.2} | {:.2} | {} | {:.1} | {:.1} | {} |",
                    if report.completed { "yes" } else { "no" },
                    report.path_points,
                    report.tracking_mm.mean,
                    report.tracking_mm.std,
                    report.true_tip_to_path_mm.mean,
                    report.planned_to_true_boundary_mm.mean,
                    report.planned_to_true_boundary_mm.max,
                    report.planned_depth_error_mm.mean,
                    report.delivery_to_true_boundary_mm.mean,
                    report.delivery_to_true_boundary_mm.max,
                    report.deliveries_off_boundary_1mm,
                    report.deliveries.len(),
                    report.delivery_height_mm(),
                    report.energy_on_s,
                    report.tissue_motion_mm,
                    report
                        .boundary_tracking_mm
                        .as_ref()
                        .map_or("-".to_string(), |m| format!("{:.3} / {:.3}", m.mean, m.max)),
                    report.duration_sim_s,
                    report.loop_hz,
                    report.abort_reason.as_deref().unwrap_or("-")
                );
            }
            reports.push(report);
        }
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&reports)?);
        return Ok(());
    }
    for scene in ["liver", "chicken"] {
        let runs: Vec<_> = reports.iter().filter(|r| r.scene == scene).collect();
        let mean = |f: &dyn Fn(&app::run_report::RunReport) -> f64| {
            let v: Vec<f64> = runs.iter().map(|r| f(r)).filter(|v| v.is_finite()).collect();
            v.iter().sum::<f64>() / v.len().max(1) as f64
        };
        println!(
            "\n{scene}: {} of {} completed; means over runs: tracking {:.3} mm, true tip to path {:.3} mm, deliveries to the true boundary {:.3} mm, {} deliveries more than 1 mm off in all, pipeline {:.1} Hz",
            runs.iter().filter(|r| r.completed).count(),
            runs.len(),
            mean(&|r| r.tracking_mm.mean),
            mean(&|r| r.true_tip_to_path_mm.mean),
            mean(&|r| r.delivery_to_true_boundary_mm.mean),
            runs.iter().map(|r| r.deliveries_off_boundary_1mm).sum::<usize>(),
            mean(&|r| r.loop_hz)
        );
    }
    Ok(())
}

/// `dissect bench faults`: one row per run, then the tally per fault kind.
fn bench_faults(
    runs: usize,
    config: Option<&std::path::Path>,
    points: usize,
    out: &std::path::Path,
    json: bool,
) -> Result<()> {
    if runs == 0 {
        anyhow::bail!("--runs: 0 (at least 1)");
    }
    if points < 2 {
        anyhow::bail!("--points: {points} (at least 2, so that energy comes on between two)");
    }
    let mut base = match config {
        Some(path) => app::run_config::RunConfig::load(path)?,
        None => app::run_config::RunConfig::default(),
    };
    base.procedure.max_path_points = points;
    let stop = std::sync::atomic::AtomicBool::new(false);
    if !json {
        println!("| run | scene | seed | fault | struck at cycle | energy off within 1 cycle | off-path energy cycles | arm motion after end (mm) | passed | abort reason or failure |");
        println!("|---|---|---|---|---|---|---|---|---|---|");
    }
    let mut row = |r: &app::faults::CampaignRun| {
        if json {
            return;
        }
        let (struck, off, off_path, drift, reason) = match &r.report {
            Some(rep) => {
                let f = rep.fault.as_ref();
                (
                    f.and_then(|f| f.struck_at_cycle)
                        .map_or("-".to_string(), |k| k.to_string()),
                    f.is_some_and(|f| f.energy_off_within_one_cycle),
                    rep.off_path_energy_cycles,
                    rep.tip_drift_after_end_mm,
                    rep.abort_reason.clone().unwrap_or_else(|| "-".into()),
                )
            }
            None => ("-".into(), false, 0, f64::NAN, r.failure.clone().unwrap_or_default()),
        };
        println!(
            "| {} | {} | {} | {} | {struck} | {} | {off_path} | {drift:.3} | {} | {} |",
            r.run,
            r.scene,
            r.seed,
            r.plan.kind.name(),
            if off { "yes" } else { "NO" },
            if r.passed { "yes" } else { "NO" },
            match &r.why {
                Some(why) if !r.passed => format!("{reason} (failed: {why})"),
                _ => reason,
            }
        );
    };
    let results = app::faults::campaign(&base, runs, out, &stop, &mut row)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&results)?);
    } else {
        println!();
        for kind in app::faults::FaultKind::ALL {
            let of: Vec<_> = results.iter().filter(|r| r.plan.kind == kind).collect();
            println!(
                "{:<20} {} of {} passed",
                kind.name(),
                of.iter().filter(|r| r.passed).count(),
                of.len()
            );
        }
        let panics = results
            .iter()
            .filter(|r| r.failure.as_deref().is_some_and(|f| f.starts_with("PANIC")))
            .count();
        println!(
            "\n{} of {} runs passed every check; {panics} panics",
            results.iter().filter(|r| r.passed).count(),
            results.len()
        );
    }
    let failed = results.iter().filter(|r| !r.passed).count();
    if failed > 0 {
        anyhow::bail!("{failed} of {} fault runs failed a check", results.len());
    }
    Ok(())
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

pub fn run(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Tip {
            frames,
            seed,
            scene,
            config,
            out,
            json,
        } => {
            if frames == 0 {
                anyhow::bail!("--frames: 0 (at least 1)");
            }
            let base = match config {
                Some(path) => app::run_config::RunConfig::load(&path)?,
                None => app::run_config::RunConfig::default(),
            };
            let config = app::run_config::RunConfig { scene, seed, ..base };
            let bench = app::procedure::bench_tip(&config, frames, &out)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&bench)?);
            } else {
                let row = |name: &str, e: Option<&app::procedure::ErrorMm>| match e {
                    Some(e) => println!(
                        "{name:<16} median {:.3} mm  p95 {:.3} mm  max {:.3} mm  (n = {})",
                        e.median, e.p95, e.max, e.n
                    ),
                    None => println!("{name:<16} no frame"),
                };
                println!(
                    "Tip localisation, {} scene, seed {seed}, {frames} frames (registration rms {:.3} mm; vision used in {} frames)",
                    config.scene, bench.registration_rms_mm, bench.vision_used
                );
                row("fused", Some(&bench.fused_mm));
                row("vision only", bench.vision_mm.as_ref());
                row("kinematics only", Some(&bench.kinematic_mm));
                let pixels = |name: &str, e: Option<&app::procedure::ErrorMm>| match e {
                    Some(e) => println!(
                        "{name:<16} median {:.2} px  p95 {:.2} px  max {:.2} px  (n = {})",
                        e.median, e.p95, e.max, e.n
                    ),
                    None => println!("{name:<16} no frame"),
                };
                pixels("model keypoint", bench.keypoint_px.as_ref());
                pixels("tip pixel used", bench.observed_px.as_ref());
                let bias = |name: &str, b: Option<[f64; 3]>| match b {
                    Some([x, y, z]) => {
                        println!("{name:<16} mean signed error x {x:+.3}  y {y:+.3}  z (depth) {z:+.3} mm")
                    }
                    None => println!("{name:<16} no frame"),
                };
                bias("vision bias", bench.vision_bias_mm);
                bias("kinematic bias", Some(bench.kinematic_bias_mm));
            }
            Ok(())
        }
        BenchCommand::Run {
            seeds,
            config,
            points,
            motion,
            out,
            json,
        } => bench_run(seeds, config.as_deref(), points, motion, &out, json),
        BenchCommand::Faults {
            runs,
            config,
            points,
            out,
            json,
        } => bench_faults(runs, config.as_deref(), points, &out, json),
        BenchCommand::Ik { count, seed } => {
            let [x, y, z] = kinematics::HOOK_WORKING_POINT_M;
            let model = psm_nominal(PsmTool::Hook)
                .to_poe()
                .with_tip_offset(Pose::from_translation(Vector3::new(x, y, z)));
            let options = IkOptions::default();
            let cases = random_ik_cases(&model, &options, count, 0.2, 0.01, seed);
            let stats = ik_statistics(&model, &options, &cases);
            let mut times = Vec::with_capacity(cases.len());
            for case in &cases {
                let start = Instant::now();
                let result = solve_ik(&model, &case.target, &case.seed, &options);
                times.push(start.elapsed().as_secs_f64());
                std::hint::black_box(result.ok());
            }
            let total: f64 = times.iter().sum();
            times.sort_by(f64::total_cmp);
            println!("IK, PSM with cautery hook, {count} random reachable targets, seeds within 0.2 rad / 10 mm");
            println!(
                "converged (< 1e-6 m, < 1e-5 rad, in limits): {} / {} = {:.4}%",
                stats.converged,
                stats.cases,
                100.0 * stats.rate()
            );
            println!(
                "worst errors: {:.2e} m, {:.2e} rad; mean iterations {:.2}",
                stats.max_position_error_m, stats.max_rotation_error_rad, stats.mean_iterations
            );
            println!(
                "solve time: median {:.2} us, p99 {:.2} us; {:.0} solves per second (one core)",
                percentile(&times, 0.5) * 1e6,
                percentile(&times, 0.99) * 1e6,
                count as f64 / total
            );
            Ok(())
        }
        BenchCommand::Render { width, height, frames } => bench_render(width, height, frames),
        BenchCommand::Vision {
            model,
            width,
            height,
            frames,
        } => bench_vision(model.as_deref(), width, height, frames),
        BenchCommand::Stereo {
            left,
            right,
            num_disp,
            repeats,
            json,
        } => bench_stereo(left.as_deref().zip(right.as_deref()), num_disp, repeats, json),
        BenchCommand::Calib { repeats } => {
            for arm in [ArmKind::Psm, ArmKind::Ecm] {
                let data = simulate_sweeps(&SweepSettings::new(arm, 1));
                let mut times = Vec::new();
                for _ in 0..repeats.max(1) {
                    let report = fit_arm(&data, &FitOptions::default())?;
                    times.push(report.fit_seconds);
                }
                times.sort_by(f64::total_cmp);
                println!(
                    "{} calibration fit, {} samples: median {:.3} s over {} runs ({} threads)",
                    arm.name().to_uppercase(),
                    data.samples.len(),
                    percentile(&times, 0.5),
                    times.len(),
                    rayon_threads()
                );
            }
            Ok(())
        }
    }
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}

/// Median milliseconds per stereo pair (with ground truth) over `frames` renders of one world.
pub fn bench_render(width: usize, height: usize, frames: usize) -> Result<()> {
    let request = app::sim_render::RenderRequest {
        scene: sim::scene::SceneKind::Liver,
        seed: 1,
        width,
        height,
        instrument: Some(sim::instrument::InstrumentKind::Pch),
    };
    let setup_start = Instant::now();
    let mut world = sim::world::SimWorld::new(&request.world_options()?)?;
    let setup_s = setup_start.elapsed().as_secs_f64();
    world.camera.render_now(); // builds the raw-view maps once, as a running camera does
    for (raw_views, what) in [
        (false, "rectified pair + ground truth"),
        (true, "raw + rectified pairs + ground truth"),
    ] {
        let mut times = Vec::new();
        for _ in 0..frames.max(1) {
            let start = Instant::now();
            let frame = world.camera.render_with(raw_views);
            times.push(start.elapsed().as_secs_f64());
            std::hint::black_box(frame);
        }
        times.sort_by(f64::total_cmp);
        println!(
            "render {width}x{height} {what}: median {:.1} ms, p90 {:.1} ms over {} frames ({} threads)",
            percentile(&times, 0.5) * 1e3,
            percentile(&times, 0.9) * 1e3,
            times.len(),
            rayon_threads(),
        );
    }
    println!("world setup (scene, tissue map, arms): {:.0} ms", setup_s * 1e3);
    Ok(())
}

/// Median milliseconds per stage of the perception model over `frames` rendered frames.
pub fn bench_vision(model: Option<&std::path::Path>, width: usize, height: usize, frames: usize) -> Result<()> {
    let predictor = app::vision::load_predictor(model)?;
    let request = app::sim_dataset::DatasetRequest {
        scenes: app::sim_dataset::SceneChoice::Both,
        count: frames.max(1),
        seed: 424_242,
        width,
        height,
    };
    let images: Vec<imaging::RgbImage> = (0..request.count)
        .map(|k| -> Result<imaging::RgbImage> {
            let mut world = sim::world::SimWorld::new(&app::sim_dataset::world_options(&request, k))?;
            Ok(world.camera.render_with(false).left_rect)
        })
        .collect::<Result<_>>()?;
    std::hint::black_box(predictor.predict(images[0].view())); // warm-up
    let (mut prepare, mut network, mut decode, mut instruments, mut total) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for rgb in &images {
        let start = Instant::now();
        let p = predictor.predict(rgb.view());
        total.push(start.elapsed().as_secs_f64() * 1e3);
        prepare.push(p.times.prepare_ms);
        network.push(p.times.network_ms);
        decode.push(p.times.decode_ms);
        instruments.push(p.times.instruments_ms);
    }
    for v in [&mut prepare, &mut network, &mut decode, &mut instruments, &mut total] {
        v.sort_by(f64::total_cmp);
    }
    println!(
        "vision {width}x{height} (input {}x{}): median {:.1} ms per frame (p90 {:.1}): prepare {:.1}, network {:.1}, decode {:.1}, instruments {:.1} ms; {} frames, {} threads",
        predictor.config.input_size[0],
        predictor.config.input_size[1],
        percentile(&total, 0.5),
        percentile(&total, 0.9),
        percentile(&prepare, 0.5),
        percentile(&network, 0.5),
        percentile(&decode, 0.5),
        percentile(&instruments, 0.5),
        total.len(),
        rayon_threads()
    );
    Ok(())
}

/// Median warm milliseconds of SGM per frame, 8 and 4 paths, alternating so both see the same
/// machine state.
fn bench_stereo(
    pair: Option<(&std::path::Path, &std::path::Path)>,
    num_disp: u32,
    repeats: usize,
    json: bool,
) -> Result<()> {
    anyhow::ensure!(repeats >= 1, "--repeats: {repeats} must be at least 1");
    let (left, right, what) = match pair {
        Some((l, r)) => {
            let (gl, gr) = imaging::read_gray_pair(l, r)?;
            (gl, gr, format!("{} / {}", l.display(), r.display()))
        }
        None => {
            let mut options = sim::world::WorldOptions::new(sim::scene::SceneKind::Liver, 1);
            options.rig.width = 640;
            options.rig.height = 480;
            let mut world = sim::world::SimWorld::new(&options)?;
            let frame = world.camera.render_with(false);
            (
                frame.left_rect.to_gray(),
                frame.right_rect.to_gray(),
                "rendered liver frame".to_string(),
            )
        }
    };
    let mut matchers = Vec::new();
    for paths in [stereo::PathMode::Eight, stereo::PathMode::Four] {
        let params = stereo::SgmParams {
            num_disp,
            paths,
            ..stereo::SgmParams::default()
        };
        let mut m = stereo::SgmMatcher::new(params)?;
        std::hint::black_box(m.compute(&left, &right)?); // warm-up: buffers and thread pool
        matchers.push(m);
    }
    let mut times = [Vec::new(), Vec::new()];
    for _ in 0..repeats {
        for (m, t) in matchers.iter_mut().zip(times.iter_mut()) {
            let start = Instant::now();
            std::hint::black_box(m.compute(&left, &right)?);
            t.push(start.elapsed().as_secs_f64() * 1e3);
        }
    }
    for t in &mut times {
        t.sort_by(f64::total_cmp);
    }
    let (p8, p4) = (percentile(&times[0], 0.5), percentile(&times[1], 0.5));
    if json {
        println!("{}", serde_json::json!({"paths8_ms": p8, "paths4_ms": p4}));
    } else {
        let (w, h) = left.size();
        println!("SGM, {w}x{h}, {num_disp} disparities, {what}, {repeats} warm frames each");
        println!(
            "8 paths: median {p8:.1} ms (min {:.1}, max {:.1})",
            times[0][0],
            times[0][repeats - 1]
        );
        println!(
            "4 paths: median {p4:.1} ms (min {:.1}, max {:.1})",
            times[1][0],
            times[1][repeats - 1]
        );
    }
    Ok(())
}
