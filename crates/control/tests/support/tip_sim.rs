//! Tip localisation measured on the simulated world (shared by `tests/tip_sim.rs` and
//! `examples/tip_error.rs`; kept out of the library so that `sim` stays a dev-dependency).
//!
//! The PSM of a `SimWorld` moves through registration poses and then along a smooth joint
//! trajectory. The TRUE tip in C (simulator truth) projected to pixels with seeded noise,
//! gross errors and dropouts stands in for the keypoint detector, and the true disparity with
//! noise, gaps and "tissue behind" errors for the tip disparity. The kinematic side uses the
//! NOMINAL arm model and a registration fitted from the seen tips.

#![allow(dead_code)]

use control::{
    register_camera_to_arm, ErrorStats, HookKeypoints, Keypoint, Registration, TipLocaliser, TipObservation, TipParams,
    VisionUse,
};
use devices::{wait_while_busy, Arm};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use stereo::RectifiedStereo;

/// How the stand-in detector and the experiment behave.
#[derive(Clone, Debug)]
pub struct SimTipConfig {
    pub seed: u64,
    /// Fresh frames measured (after the warm-up).
    pub frames: usize,
    /// Frames at the start pose before measuring (the filter settles).
    pub warmup_frames: usize,
    pub registration_poses: usize,
    /// Frames averaged (median) per registration pose.
    pub frames_per_pose: usize,
    pub period_s: f64,
    pub pixel_sd_px: f64,
    pub outlier_rate: f64,
    pub outlier_px: (f64, f64),
    pub dropout_rate: f64,
    /// Share of frames with a tip disparity at all.
    pub disparity_rate: f64,
    pub disparity_sd_px: f64,
    /// Added to every true disparity (a matcher's bias), pixels.
    pub disparity_bias_px: f64,
    /// Share of the disparities that are the tissue behind the hook instead.
    pub tissue_behind_rate: f64,
    /// How far behind, metres.
    pub tissue_behind_m: (f64, f64),
}

impl SimTipConfig {
    pub fn new(seed: u64, frames: usize) -> Self {
        Self {
            seed,
            frames,
            warmup_frames: 30,
            registration_poses: 15,
            frames_per_pose: 20,
            period_s: 0.05,
            pixel_sd_px: 1.0,
            outlier_rate: 0.05,
            outlier_px: (20.0, 60.0),
            dropout_rate: 0.10,
            disparity_rate: 0.6,
            disparity_sd_px: 0.5,
            disparity_bias_px: 0.0,
            tissue_behind_rate: 0.1,
            tissue_behind_m: (0.002, 0.008),
        }
    }
}

/// What a run measured.
#[derive(Clone, Debug)]
pub struct SimTipReport {
    pub registration: Registration,
    /// The nominal model's own error at the registration poses (|nominal FK - true FK| in
    /// the PSM base, rms): what the registration cannot absorb is its residual.
    pub model_error_rms_m: f64,
    pub fused: ErrorStats,
    /// Over the frames that had a vision-only estimate.
    pub vision: Option<ErrorStats>,
    pub kinematic: ErrorStats,
    pub vision_frames: usize,
    pub rejected_frames: usize,
    pub pixel_only_frames: usize,
    pub mean_confidence: f64,
    pub tip_depth_m: (f64, f64),
}

impl SimTipReport {
    pub fn lines(&self) -> String {
        let mm = |s: &ErrorStats| {
            format!(
                "median {:.3} mm  p95 {:.3} mm  max {:.3} mm  (n = {})",
                s.median_m * 1e3,
                s.p95_m * 1e3,
                s.max_m * 1e3,
                s.n
            )
        };
        let mut out = format!(
            "registration: rms {:.3} mm, max {:.3} mm over {} poses (nominal model error there: rms {:.3} mm)\n",
            self.registration.rms_m * 1e3,
            self.registration.max_m * 1e3,
            self.registration.residuals_m.len(),
            self.model_error_rms_m * 1e3
        );
        out += &format!("fused:            {}\n", mm(&self.fused));
        match &self.vision {
            Some(v) => out += &format!("vision only:      {}\n", mm(v)),
            None => out += "vision only:      no frame had a tip disparity\n",
        }
        out += &format!("kinematics only:  {}\n", mm(&self.kinematic));
        out += &format!(
            "vision used in {} frames ({} pixel only), rejected in {}; mean confidence {:.2}; tip depth {:.1}-{:.1} mm",
            self.vision_frames,
            self.pixel_only_frames,
            self.rejected_frames,
            self.mean_confidence,
            self.tip_depth_m.0 * 1e3,
            self.tip_depth_m.1 * 1e3
        );
        out
    }
}

struct Rig {
    camera: RectifiedStereo,
    width: f64,
    height: f64,
}

impl Rig {
    fn project(&self, p: &Vector3<f64>) -> Option<[f64; 2]> {
        let c = &self.camera;
        if p.z < 0.01 {
            return None;
        }
        let [u, v] = c.pixel((*p).into());
        (u >= 0.0 && v >= 0.0 && u < self.width && v < self.height).then_some([u, v])
    }

    fn disparity(&self, p: &Vector3<f64>) -> f64 {
        self.camera.fx_px * self.camera.baseline_m / p.z
    }
}

/// The stand-in detector: what the camera would report for the true tip `tip_c`.
fn observe(rig: &Rig, tip_c: &Vector3<f64>, cfg: &SimTipConfig, rng: &mut ChaCha8Rng, gross: bool) -> TipObservation {
    let Some(px) = rig.project(tip_c) else {
        return TipObservation::default();
    };
    let noise = Normal::new(0.0, cfg.pixel_sd_px).expect("positive sd");
    if rng.random_bool(cfg.dropout_rate) {
        return TipObservation::default();
    }
    let mut px = [px[0] + noise.sample(rng), px[1] + noise.sample(rng)];
    if gross && rng.random_bool(cfg.outlier_rate) {
        let angle = rng.random_range(0.0..std::f64::consts::TAU);
        let r = rng.random_range(cfg.outlier_px.0..cfg.outlier_px.1);
        px = [px[0] + r * angle.cos(), px[1] + r * angle.sin()];
    }
    let tip_disparity_px = rng.random_bool(cfg.disparity_rate).then(|| {
        let d_noise = Normal::new(0.0, cfg.disparity_sd_px).expect("positive sd");
        if gross && rng.random_bool(cfg.tissue_behind_rate) {
            let behind = rng.random_range(cfg.tissue_behind_m.0..cfg.tissue_behind_m.1);
            rig.disparity(&(tip_c * ((tip_c.z + behind) / tip_c.z))) + d_noise.sample(rng)
        } else {
            rig.disparity(tip_c) + cfg.disparity_bias_px + d_noise.sample(rng)
        }
    });
    TipObservation {
        keypoints: HookKeypoints {
            tip_left: Some(Keypoint { px, confidence: 0.9 }),
            ..HookKeypoints::default()
        },
        tip_disparity_px,
    }
}

/// Runs the experiment. Deterministic in `cfg.seed`.
pub fn run(cfg: &SimTipConfig, params: &TipParams) -> Result<SimTipReport, Box<dyn std::error::Error>> {
    let mut world = sim::world::SimWorld::new(&sim::world::WorldOptions::new(sim::scene::SceneKind::Liver, cfg.seed))?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x71B5);
    let r = world.camera.rig();
    let rig = Rig {
        camera: RectifiedStereo {
            fx_px: r.rectified.fx,
            fy_px: r.rectified.fy,
            cx_px: r.rectified.cx,
            cy_px: r.rectified.cy,
            baseline_m: r.baseline_m,
            doffs_px: 0.0,
        },
        width: r.width as f64,
        height: r.height as f64,
    };
    let mut arm = world.psm.clone().ok_or("the world has no PSM")?;
    let clock = world.clock.clone();
    let nominal = arm.with(|a| a.config().nominal_model());
    arm.enable()?;
    arm.home()?;
    wait_while_busy(&mut arm, &clock, 0.01, 10.0)?;
    let q0 = arm.measured_js()?.position;
    // GROUND TRUTH, for the stand-in detector and the errors only.
    let true_tip_c = |world: &mut sim::world::SimWorld| -> Result<Vector3<f64>, Box<dyn std::error::Error>> {
        let tip = world.camera.tip_in_tissue().ok_or("no tip")?;
        Ok(world.camera.g_tissue_c().inverse().transform_point(&tip))
    };

    // Registration: the tip seen (median of triangulated frames) at N poses against nominal FK.
    // The arm holds still at each pose and the tip is matched in both views with care (the
    // keypoint in both images): a disparity every frame, no gross errors.
    let registration_cfg = SimTipConfig {
        disparity_rate: 1.0,
        ..cfg.clone()
    };
    let mut points_c = Vec::new();
    let mut points_r = Vec::new();
    let mut model_error2 = Vec::new();
    let mut tries = 0;
    while points_c.len() < cfg.registration_poses {
        tries += 1;
        if tries > 50 * cfg.registration_poses {
            return Err("could not find registration poses with the tip in view".into());
        }
        // Poses like the ones the procedure works in: the tool's orientation as at the start,
        // the tip spread over +-15 mm (+-8 mm in depth) around where it starts.
        let g0 = nominal.fk(&q0);
        let d = Vector3::new(
            rng.random_range(-0.015..0.015),
            rng.random_range(-0.015..0.015),
            rng.random_range(-0.008..0.008),
        );
        let target = geometry::Pose::new(g0.rotation, g0.translation + d);
        let Ok(solution) = kinematics::solve_ik(&nominal, &target, &q0, &kinematics::IkOptions::default()) else {
            continue;
        };
        let q = solution.q;
        if !nominal.limits.contains(&q, 0.0) {
            continue;
        }
        arm.move_jp(&q)?;
        wait_while_busy(&mut arm, &clock, 0.01, 10.0)?;
        clock.advance(0.1);
        let tip_c = true_tip_c(&mut world)?;
        if rig.project(&tip_c).is_none() {
            continue;
        }
        let mut xs = [Vec::new(), Vec::new(), Vec::new()];
        for _ in 0..cfg.frames_per_pose {
            let obs = observe(&rig, &tip_c, &registration_cfg, &mut rng, false);
            if let (Some(k), Some(d)) = (obs.keypoints.tip_left, obs.tip_disparity_px) {
                if let Some(p) = rig.camera.point(k.px[0], k.px[1], d) {
                    for i in 0..3 {
                        xs[i].push(p[i]);
                    }
                }
            }
        }
        if xs[0].len() < 3 {
            continue;
        }
        let [x, y, z] = xs.map(|mut v| geometry::median(&mut v));
        points_c.push(Vector3::new(x, y, z));
        let q_read = arm.measured_js()?.position;
        points_r.push(nominal.fk(&q_read).translation);
        let true_r = arm.with(|a| a.true_tip_pose().translation);
        model_error2.push((nominal.fk(&q_read).translation - true_r).norm_squared());
    }
    let registration = register_camera_to_arm(&points_c, &points_r)?;

    // Back to the start pose, then warm-up and the fresh frames along a smooth trajectory.
    arm.move_jp(&q0)?;
    wait_while_busy(&mut arm, &clock, 0.01, 10.0)?;
    let mut localiser = TipLocaliser::new(rig.camera, nominal.clone(), registration.g_rc, params.clone())?;
    // The tip moves along a Lissajous figure (8 x 8 x 4 mm, at most ~0.3 mm per axis and
    // frame, like the 0.5 mm PBVS steps) with the tool's orientation held, through the
    // nominal model's IK as the servo would.
    let g0 = nominal.fk(&q0);
    let amplitude = [0.008, 0.008, 0.004];
    let period_frames = [200.0, 160.0, 240.0];
    let phase: Vec<f64> = (0..3).map(|_| rng.random_range(0.0..std::f64::consts::TAU)).collect();
    let ik = kinematics::IkOptions::default();
    let target = |k: f64| {
        let d = Vector3::from_fn(|i, _| amplitude[i] * (std::f64::consts::TAU * k / period_frames[i] + phase[i]).sin());
        geometry::Pose::new(g0.rotation, g0.translation + d)
    };
    let mut fused = Vec::new();
    let mut vision = Vec::new();
    let mut kinematic = Vec::new();
    let (mut vision_frames, mut rejected_frames, mut pixel_only_frames, mut confidence) = (0, 0, 0, 0.0);
    let mut depth = (f64::INFINITY, 0.0f64);
    let mut goal = kinematics::solve_ik(&nominal, &target(0.0), &q0, &ik)?.q;
    arm.move_jp(&goal)?;
    wait_while_busy(&mut arm, &clock, 0.01, 10.0)?;
    for frame in 0..cfg.warmup_frames + cfg.frames {
        let k = frame.saturating_sub(cfg.warmup_frames) as f64;
        if let Ok(solution) = kinematics::solve_ik(&nominal, &target(k), &goal, &ik) {
            goal = solution.q;
        }
        arm.servo_jp(&goal)?;
        clock.advance(cfg.period_s);
        let q = arm.measured_js()?.position;
        let tip_c = true_tip_c(&mut world)?;
        let obs = observe(&rig, &tip_c, cfg, &mut rng, true);
        let estimate = localiser.update(devices::Clock::now_s(&clock), &q, &obs)?;
        if std::env::var_os("TIP_SIM_TRACE").is_some() {
            let b = tip_c - estimate.kinematic_c;
            eprintln!(
                "{frame} true_b {:.3} {:.3} {:.3} est_b {:.3} {:.3} {:.3} kin {:.3} {:.3} {:.3} {:?} sd {:.3}",
                b.x * 1e3,
                b.y * 1e3,
                b.z * 1e3,
                localiser.offset_c().x * 1e3,
                localiser.offset_c().y * 1e3,
                localiser.offset_c().z * 1e3,
                estimate.kinematic_c.x * 1e3,
                estimate.kinematic_c.y * 1e3,
                estimate.kinematic_c.z * 1e3,
                estimate.vision,
                estimate.offset_sd_m * 1e3
            );
        }
        if frame < cfg.warmup_frames {
            continue;
        }
        depth = (depth.0.min(tip_c.z), depth.1.max(tip_c.z));
        fused.push((estimate.tip_c - tip_c).norm());
        kinematic.push((estimate.kinematic_c - tip_c).norm());
        if let Some(v) = estimate.vision_c {
            vision.push((v - tip_c).norm());
        }
        match estimate.vision {
            VisionUse::Pixel => {
                vision_frames += 1;
                pixel_only_frames += 1;
            }
            VisionUse::PixelAndDisparity => vision_frames += 1,
            VisionUse::Rejected { .. } => rejected_frames += 1,
            VisionUse::Missing => {}
        }
        confidence += estimate.confidence;
    }
    Ok(SimTipReport {
        model_error_rms_m: (model_error2.iter().sum::<f64>() / model_error2.len() as f64).sqrt(),
        registration,
        fused: ErrorStats::from_errors(&fused).ok_or("no frames")?,
        vision: ErrorStats::from_errors(&vision),
        kinematic: ErrorStats::from_errors(&kinematic).ok_or("no frames")?,
        vision_frames,
        rejected_frames,
        pixel_only_frames,
        mean_confidence: confidence / cfg.frames.max(1) as f64,
        tip_depth_m: depth,
    })
}
