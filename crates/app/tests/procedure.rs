//! The procedure end to end on a small simulated endoscope (CI-sized): it completes, delivers
//! energy along the true boundary and writes its report; the same seed gives the same run.

use std::sync::atomic::AtomicBool;

use app::run_config::RunConfig;

/// A short run: four boundary points at the default 640x512 (at 320x256 one pixel of
/// disparity is 5 mm of depth), eight registration poses of one frame each, a third of the
/// calibration sweeps.
fn small_config(scene: &str, seed: u64) -> RunConfig {
    let mut config = RunConfig {
        scene: scene.into(),
        seed,
        ..RunConfig::default()
    };
    config.procedure.max_path_points = 4;
    config.procedure.registration_poses = 8;
    // The simulated scene holds still: the frames at one pose differ by sensor noise only.
    config.procedure.frames_per_pose = 1;
    // A third of the paper's sweep stops, fewer frames each: the fit stays within 0.2 mm.
    config.arm_calibration = app::arm_calibration::RecordSettings {
        samples: 600,
        frames_averaged: 5,
        heldout: 30,
        ..Default::default()
    };
    config
}

fn vector(v: &serde_json::Value) -> nalgebra::Vector3<f64> {
    nalgebra::Vector3::new(v[0].as_f64().unwrap(), v[1].as_f64().unwrap(), v[2].as_f64().unwrap())
}

fn scratch(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("dissect-procedure-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// Liver seed 1 with the calibrated PSM: it completes, ends with energy off and its report,
/// plans the boundary within 1 mm of the true one, delivers near it, and energy was on only on
/// the boundary's segments with the measured tip within the supervisor's tolerance of them.
/// Issue 25 tracks the loop's targets over many seeds (`dissect bench run`); some seeds still
/// abort (the model loses the hook).
#[test]
fn a_short_run_delivers_along_the_true_boundary_and_writes_its_report() {
    let dir = scratch("short");
    let config = small_config("liver", 1);
    let stop = AtomicBool::new(false);
    let report = app::run_sim_and_report(&config, &dir, &stop).unwrap();
    println!("{}", report.markdown());
    assert!(report.energy_off_at_end);
    assert!(report.completed, "{:?}", report.abort_reason);
    assert!(
        report.delivery_to_true_boundary_mm.mean < 1.0 && report.delivery_to_true_boundary_mm.max < 1.5,
        "{:?}",
        report.delivery_to_true_boundary_mm
    );
    assert_eq!(report.path_points, 4);
    assert!(report.cycles > 20, "it servoed: {} cycles", report.cycles);
    assert_eq!(report.registration_poses, [8, 0]);
    assert_eq!(report.start_roll_rad, 0.0, "the camera saw the tip at the start");
    assert!(
        report.planned_to_true_boundary_mm.mean < 1.0,
        "{:?}",
        report.planned_to_true_boundary_mm
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap();
    for key in [
        "scene",
        "seed",
        "completed",
        "abort_reason",
        "tracking_mm",
        "true_tip_to_path_mm",
        "delivery_to_true_boundary_mm",
        "deliveries_off_boundary_1mm",
        "energy_on_s",
        "duration_sim_s",
        "wall_s",
        "loop_hz",
        "sim_render_ms",
        "path_points",
        "deliveries",
    ] {
        assert!(json.get(key).is_some(), "report.json lacks {key}");
    }
    assert_eq!(json["scene"], "liver");
    if let Some(first) = json["deliveries"].as_array().unwrap().first() {
        assert_eq!(first["xyz_c"].as_array().unwrap().len(), 3);
    }
    // Where the mark is on the tissue, seen from above it, is never further from the boundary
    // than the tip itself was (the height left out).
    for d in &report.deliveries {
        assert!(
            d.on_tissue_to_boundary_mm.is_finite() && d.on_tissue_to_boundary_mm <= d.to_boundary_mm + 1e-9,
            "{d:?}"
        );
        // The simulator delivers only with the tip within its contact distance of the surface
        // (or in it).
        let contact_mm = 1e3 * sim::robot::SimEnergyConfig::default().contact_distance_m;
        assert!(d.height_above_tissue_mm <= contact_mm + 1e-9, "{d:?}");
    }
    // Each goal's error, split along and across its line of sight, adds up to the whole.
    assert_eq!(report.planned_points.len(), report.path_points);
    for p in &report.planned_points {
        let whole = p.depth_mm.hypot(p.across_view_mm);
        assert!((whole - p.to_true_boundary_mm).abs() < 1e-9, "{p:?}");
    }
    let mean =
        report.planned_points.iter().map(|p| p.to_true_boundary_mm).sum::<f64>() / report.planned_points.len() as f64;
    assert!((mean - report.planned_to_true_boundary_mm.mean).abs() < 1e-12);
    assert!(std::fs::read_to_string(dir.join("report.md"))
        .unwrap()
        .contains("planned path"));
    // The page and its pictures: the overlay decodes, the charts are inline SVG.
    let html = std::fs::read_to_string(dir.join("report.html")).unwrap();
    assert_eq!(html.matches("<svg").count(), 3, "three charts");
    assert!(html.contains("overlay.png") && !html.contains("<script"));
    let overlay = imaging::read_rgb(dir.join("overlay.png")).unwrap();
    assert_eq!(overlay.size(), (640, 512));
    let trace: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("trace.json")).unwrap()).unwrap();
    let cycles = trace["cycles"].as_array().unwrap();
    assert_eq!(cycles.len(), report.cycles);
    // Camera and arm agree on this run: the tip filter's offset stays well inside the limit
    // that would end it (0.4-0.8 mm at most on the validation seeds).
    for c in cycles {
        let offset = vector(&c["tip_offset_c"]).norm();
        assert!(
            offset < 0.5 * config.procedure.max_tip_offset_m,
            "offset {offset} at {}",
            c["t_s"]
        );
    }
    // Most frames placed the boundary again (still tissue, the hook beside it).
    let placed = cycles.iter().filter(|c| c["boundary_shift_c"].is_array()).count();
    assert!(
        2 * placed > cycles.len(),
        "{placed} of {} frames placed the boundary",
        cycles.len()
    );
    let path = &trace["path"];
    // Re-planning registers each frame's boundary to its own window's extraction on the plan's
    // frame: the same boundary as the plan's whole-frame extraction, point for point within
    // half a millimetre.
    let planned: Vec<nalgebra::Vector3<f64>> = path["tracked_c"].as_array().unwrap().iter().map(vector).collect();
    let reference = path["shift_reference_c"].as_array().unwrap();
    assert!(
        reference.len() >= planned.len() / 2,
        "{} of {}",
        reference.len(),
        planned.len()
    );
    for p in reference {
        let d = control::distance_to_path(&vector(p), &planned);
        assert!(d < 5e-4, "{d} m from the plan's boundary");
    }
    // Energy only on the boundary, with the measured tip within tolerance of the path.
    let (a, b) = (
        path["boundary"][0].as_u64().unwrap() as usize,
        path["boundary"][1].as_u64().unwrap() as usize,
    );
    let boundary: Vec<nalgebra::Vector3<f64>> = (a..=b).map(|k| vector(&path["waypoints_c"][k])).collect();
    // Every goal where the supervisor lets the tip go and the camera sees around it.
    let room_box = config.supervisor.workspace_c.inset(0.001);
    for k in a - 1..=b + 1 {
        let p = vector(&path["waypoints_c"][k]);
        assert!(room_box.contains(&p), "waypoint {k} {p:?} outside the workspace box");
    }
    let margin = config.procedure.goal_margin_px;
    for px in path["goal_pixels"].as_array().unwrap() {
        let (u, v) = (px[0].as_f64().unwrap(), px[1].as_f64().unwrap());
        assert!(
            u >= margin && v >= margin && u <= 639.0 - margin && v <= 511.0 - margin,
            "goal at {u}, {v}"
        );
    }
    let energised: Vec<_> = cycles.iter().filter(|c| c["energy_on"] == true).collect();
    assert!(!energised.is_empty(), "energy was on at some point");
    for c in energised {
        assert_eq!(c["on_boundary"], true);
        // Camera and kinematics agreed (`procedure.energy_max_tip_offset_m`).
        assert!(vector(&c["tip_offset_c"]).norm() <= config.procedure.energy_max_tip_offset_m);
        // The path as the loop had it that cycle: re-planned from the frame, moved.
        let d = control::distance_to_path(&(vector(&c["tip_c"]) - vector(&c["path_offset_c"])), &boundary);
        assert!(d <= config.supervisor.path_tolerance_m, "energy on {d} m off the path");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Breathing moves the tissue (4.6 mm peak to peak, a 4 s breath) while the loop servos: it
/// re-plans from every frame, its path follows the tissue's true motion across the boundary,
/// and it delivers near the boundary where it is on the tissue. Issue 25 tracks the 1 mm
/// delivery target on moving tissue over many seeds (`dissect bench run --motion`).
#[test]
fn on_breathing_tissue_the_path_follows_the_boundary() {
    let dir = scratch("motion");
    let mut config = small_config("liver", 101);
    config.motion = app::run_config::MotionConfig::breathing();
    let stop = AtomicBool::new(false);
    let report = app::run_sim_and_report(&config, &dir, &stop).unwrap();
    println!("{}", report.markdown());
    assert!(report.completed, "{:?}", report.abort_reason);
    assert!(report.energy_off_at_end);
    assert!(
        report.tissue_motion_mm > 1.0,
        "the tissue moved: {} mm",
        report.tissue_motion_mm
    );
    let tracking = report.boundary_tracking_mm.as_ref().unwrap();
    assert!(tracking.mean < 0.5 && tracking.max < 1.5, "{tracking:?}");
    assert!(!report.deliveries.is_empty());
    assert!(
        report.delivery_to_true_boundary_mm.mean < 1.5,
        "{:?}",
        report.delivery_to_true_boundary_mm
    );
    assert_eq!(report.off_path_energy_cycles, 0);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Liver seed 105 starts with the hook turned away from the camera (its working tip hidden
/// behind the shaft: `dissect sim render --scene liver --seed 105` marks it not visible): the
/// procedure turns the hook about its shaft until the camera sees the tip, registers, and
/// does the path with the hook held that way. It registers again with the tip also seen
/// above the path's goal points after the first (`procedure.registration_path_poses`, off by
/// default).
#[test]
fn a_hook_turned_away_from_the_camera_is_turned_into_view() {
    let dir = scratch("turned");
    let mut config = small_config("liver", 105);
    config.procedure.max_path_points = 3;
    config.procedure.registration_path_poses = 2;
    let stop = AtomicBool::new(false);
    let report = app::run_sim_and_report(&config, &dir, &stop).unwrap();
    println!("{}", report.markdown());
    assert!(report.start_roll_rad != 0.0, "the hook was turned");
    assert_eq!(report.registration_poses[0], 8);
    assert!(
        (1..=2).contains(&report.registration_poses[1]),
        "{:?}",
        report.registration_poses
    );
    assert!(report.completed, "{:?}", report.abort_reason);
    assert!(report.energy_off_at_end);
    assert_eq!(report.off_path_energy_cycles, 0);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The loop's tip localisation against the true tip on frames of the hook moving near the
/// tissue (`dissect bench tip`): on liver seed 101 the model's working-tip keypoint stops on
/// the stem of the hook, seen side-on, 10-70 px short for a dozen frames (from about frame 60);
/// the pixel the filter is given (where the wire ends on the model's mask, or the keypoint,
/// whichever lies nearer the estimate) stays within 3 px, and the fused tip within 0.3 mm.
#[test]
fn the_tip_is_found_where_the_hooks_wire_ends_when_its_keypoint_strays() {
    let dir = scratch("tip");
    let config = small_config("liver", 101);
    let bench = app::procedure::bench_tip(&config, 60, &dir).unwrap();
    println!("{}", serde_json::to_string_pretty(&bench).unwrap());
    let used = bench.observed_px.expect("a tip pixel in every frame");
    assert_eq!(used.n, 60);
    assert!(used.median < 1.5 && used.p95 < 3.0, "{used:?}");
    assert!(
        bench.fused_mm.median < 0.3 && bench.fused_mm.p95 < 0.5,
        "{:?}",
        bench.fused_mm
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Liver seed 107: on the approach to the first goal the hook turns behind its own wrist as
/// the camera sees it; the model finds the hook but no trace of its tip, the arm holds with
/// energy off, and the hook is drawn back and turned about its shaft until the camera sees the
/// tip again (`procedure.turn_hidden_tip_after_s`); the path then goes on and completes (it
/// ended on the tip filter's confidence before).
#[test]
fn a_tip_hidden_behind_the_wrist_mid_path_is_turned_into_view() {
    let dir = scratch("hidden");
    let config = small_config("liver", 107);
    let stop = AtomicBool::new(false);
    let report = app::run_sim_and_report(&config, &dir, &stop).unwrap();
    println!("{}", report.markdown());
    assert!(report.hidden_tip_turns >= 1, "the hook was turned mid-path");
    assert!(report.completed, "{:?}", report.abort_reason);
    assert!(report.energy_off_at_end);
    assert_eq!(report.off_path_energy_cycles, 0);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_raised_stop_flag_aborts_with_energy_off_and_a_report() {
    let dir = scratch("stop");
    let config = small_config("chicken", 2);
    let stop = AtomicBool::new(true);
    let report = app::run_sim_and_report(&config, &dir, &stop).unwrap();
    assert!(!report.completed);
    assert!(
        report.abort_reason.as_deref().unwrap().contains("interrupted"),
        "{:?}",
        report.abort_reason
    );
    assert!(report.energy_off_at_end);
    assert!(report.deliveries.is_empty());
    assert!(dir.join("report.json").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A CI-sized fault campaign: each of the eight fault kinds strikes once mid-path with energy on
/// (the campaign's first world, liver seed 101). Every run must end with energy off within one
/// control cycle of the strike, no energy off the path, the arm holding and an abort reason
/// (`app::faults::campaign` judges; `dissect bench faults --runs N` is the full campaign).
#[test]
fn every_fault_kind_ends_the_run_safely() {
    let dir = scratch("faults");
    let mut base = small_config("liver", 101);
    base.procedure.max_path_points = 3;
    let stop = AtomicBool::new(false);
    let mut seen = Vec::new();
    let runs = app::faults::campaign(&base, app::faults::FaultKind::ALL.len(), &dir, &stop, &mut |r| {
        seen.push(r.plan.kind);
        eprintln!(
            "{} {:?}: {:?}",
            r.run,
            r.plan,
            r.report.as_ref().and_then(|x| x.abort_reason.clone())
        );
    })
    .unwrap();
    assert_eq!(seen, app::faults::FaultKind::ALL.to_vec());
    for run in &runs {
        assert!(run.passed, "run {} ({}): {:?}", run.run, run.plan.kind.name(), run.why);
        let report = run.report.as_ref().unwrap();
        assert!(!report.completed);
        assert!(report.energy_off_at_end);
        if run.plan.kind == app::faults::FaultKind::EncoderSlip {
            // The supervisor's jump check: the camera does not see a slip along the shaft
            // when the shaft points along its rays (on this run it never did).
            let reason = report.abort_reason.as_deref().unwrap_or_default();
            assert!(reason.contains("encoder or link fault"), "{reason}");
        }
        if run.plan.kind == app::faults::FaultKind::KeypointBias {
            let reason = report.abort_reason.as_deref().unwrap_or_default();
            assert!(reason.contains("camera and arm disagree"), "{reason}");
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
