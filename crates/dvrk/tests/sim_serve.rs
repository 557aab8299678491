//! The simulator's ROS 2 graph (`dvrk::serve::SimServer`: PSM1, ECM and the stereo endoscope
//! of a `sim::world::SimWorld`, in real time) driven by our own clients over real DDS, inside
//! a loopback-only network namespace (see `common`): `DvrkArm` enables, homes and servoes the
//! simulated PSM; `DvrkStereoCamera` receives the simulated camera's pairs and camera_info.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use devices::{wait_while_busy, Arm, CrtkState, StereoCamera, SystemClock};
use dvrk::msg::{self, CameraInfo, PoseStamped};
use dvrk::serve::{ArmServer, ServeRates, SimServer, StereoServer};
use dvrk::wire::Participant;
use dvrk::{DvrkArm, DvrkArmConfig, DvrkStereoCamera, DvrkStereoConfig};
use sim::camera::StereoRig;
use sim::scene::SceneKind;
use sim::world::{SimCamera, SimWorld, WorldOptions};

mod common;
use common::{assert_only_loopback, run_in_loopback_namespace, wait_for};

const DOMAIN_ID: u16 = 19;
const W: usize = 160;
const H: usize = 128;

/// Left and right camera_info of the simulated rig (raw intrinsics and distortion, the
/// rectifying rotation, the rectified projection); the same glue as `dissect sim serve`.
fn camera_infos(rig: &StereoRig) -> (CameraInfo, CameraInfo) {
    let rectified = [rig.rectified.fx, rig.rectified.fy, rig.rectified.cx, rig.rectified.cy];
    let side = |raw: &sim::camera::RawCamera, x_m: f64, frame: &str| {
        let k = raw.intrinsics;
        let r = raw.r_rect_raw;
        let mut info = CameraInfo::plumb_bob(
            rig.width as u32,
            rig.height as u32,
            [k.fx, k.fy, k.cx, k.cy],
            raw.distortion.coefficients(),
            [
                r[(0, 0)],
                r[(0, 1)],
                r[(0, 2)],
                r[(1, 0)],
                r[(1, 1)],
                r[(1, 2)],
                r[(2, 0)],
                r[(2, 1)],
                r[(2, 2)],
            ],
            rectified,
            x_m,
        );
        info.header.frame_id = frame.into();
        info
    };
    (
        side(&rig.left, 0.0, "ecm_left"),
        side(&rig.right, rig.baseline_m, "ecm_right"),
    )
}

fn to_msg_pose(pose: &geometry::Pose) -> msg::Pose {
    let q = geometry::quaternion_from_rotation(&pose.rotation);
    let t = pose.translation;
    msg::Pose {
        position: msg::Point { x: t.x, y: t.y, z: t.z },
        orientation: msg::Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        },
    }
}

fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

#[test]
fn clients_drive_the_served_simulator_over_loopback_dds() {
    if run_in_loopback_namespace("clients_drive_the_served_simulator_over_loopback_dds").is_some() {
        return;
    }
    assert_only_loopback();

    let mut options = WorldOptions::new(SceneKind::Liver, 3);
    options.rig.width = W;
    options.rig.height = H;
    let world = SimWorld::new(&options).expect("world");
    let psm = world.psm.clone().expect("the world has a PSM");
    let psm_nominal = psm.with(|a| a.config().nominal_model());
    let ecm_home = world.ecm.with(|a| a.config().home_q.clone());
    let rig = world.camera.rig().clone();
    let (left_info, right_info) = camera_infos(&rig);

    let mut server: SimServer<SimCamera> = SimServer::new(world.clock.clone(), ServeRates::default()).expect("rates");
    let arm_config = |c: DvrkArmConfig| DvrkArmConfig {
        domain_id: DOMAIN_ID,
        ..c
    };
    let fk = psm_nominal.clone();
    let psm_server = ArmServer::new(psm.clone(), arm_config(DvrkArmConfig::psm("PSM1")))
        .expect("PSM1 server")
        .with_measured_cp("PSM1_base", move |q| Some(to_msg_pose(&fk.fk(q))))
        .expect("measured_cp");
    server.add_arm(psm_server);
    server.add_arm(ArmServer::new(world.ecm.clone(), arm_config(DvrkArmConfig::ecm("ECM"))).expect("ECM server"));
    let stereo_config = DvrkStereoConfig {
        domain_id: DOMAIN_ID,
        timeout_s: 2.0,
        ..DvrkStereoConfig::rig("/ecm")
    };
    server.set_stereo(
        StereoServer::new(
            world.camera,
            stereo_config.clone(),
            left_info.clone(),
            right_info.clone(),
        )
        .expect("stereo server"),
    );
    let topics = server.topics();
    for topic in [
        "/PSM1/measured_js",
        "/PSM1/measured_cp",
        "/PSM1/servo_jp",
        "/ECM/operating_state",
        "/ecm/left/image_raw",
        "/ecm/right/camera_info",
    ] {
        assert!(topics.iter().any(|t| t == topic), "{topic} not in {topics:?}");
    }

    let stop = Arc::new(AtomicBool::new(false));
    let refused = Arc::new(Mutex::new(Vec::<String>::new()));
    let handle = {
        let (stop, refused) = (stop.clone(), refused.clone());
        std::thread::spawn(move || server.run(&stop, |line: &str| refused.lock().expect("log").push(line.to_string())))
    };

    // The PSM: dVRK's start state, then enable, home, servo.
    let mut arm = DvrkArm::new(DvrkArmConfig {
        state_timeout_s: 1.0,
        ..arm_config(DvrkArmConfig::psm("PSM1"))
    })
    .expect("PSM1 client");
    let state = wait_for("PSM1 operating_state", 30.0, || arm.operating_state().ok());
    assert_eq!(state.state, CrtkState::Disabled);
    let start = wait_for("PSM1 measured_js", 10.0, || arm.measured_js().ok());
    assert!(start.stamp_s > 1.7e9, "stamped on the Unix epoch: {}", start.stamp_s);
    arm.enable().expect("enable");
    wait_for("ENABLED", 10.0, || {
        arm.operating_state().ok().filter(|s| s.state == CrtkState::Enabled)
    });
    arm.home().expect("home");
    let homed = wait_while_busy(&mut arm, &SystemClock::new(), 0.01, 30.0).expect("homing");
    assert!(homed.is_homed, "{homed:?}");
    let home = wait_for("measured_js after homing", 10.0, || arm.measured_js().ok()).position;
    let goal: Vec<f64> = home
        .iter()
        .zip([0.02, -0.02, 0.005, 0.05, 0.03, -0.03])
        .map(|(q, d)| q + d)
        .collect();
    // Servo in small steps towards the goal, as a controller would (one jump would fault).
    for k in 1..=20 {
        let f = f64::from(k) / 20.0;
        let step: Vec<f64> = home.iter().zip(&goal).map(|(h, g)| h + (g - h) * f).collect();
        arm.servo_jp(&step).expect("servo_jp");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let reached = wait_for("measured_js at the servo goal", 10.0, || {
        arm.measured_js().ok().filter(|js| close(&js.position, &goal, 1e-4))
    });
    let moved = reached
        .position
        .iter()
        .zip(&start.position)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    println!(
        "PSM1 start {:?} -> {:?} (largest move {moved:.4})",
        start.position, reached.position
    );
    assert!(moved > 0.004, "the joints moved: {moved}");

    // measured_cp is the nominal forward kinematics of measured_js.
    let node = Participant::new("cp reader", DOMAIN_ID).expect("participant");
    let mut cp = node.reader::<PoseStamped>("/PSM1/measured_cp", 1).expect("reader");
    let pose = wait_for("a measured_cp", 10.0, || dvrk::wire::drain(&mut cp).0.pop());
    assert_eq!(pose.header.frame_id, "PSM1_base");
    let expected = psm_nominal.fk(&goal).translation;
    let p = pose.pose.position;
    let error_m = ((p.x - expected.x).powi(2) + (p.y - expected.y).powi(2) + (p.z - expected.z).powi(2)).sqrt();
    println!("measured_cp {p:?}, nominal fk at the goal {expected:?}: {error_m:.2e} m apart");
    assert!(error_m < 1e-4, "{error_m}");

    // The ECM is served too, at its (drawn) home.
    let mut ecm = DvrkArm::new(arm_config(DvrkArmConfig::ecm("ECM"))).expect("ECM client");
    let ecm_js = wait_for("ECM measured_js", 30.0, || ecm.measured_js().ok());
    assert!(close(&ecm_js.position, &ecm_home, 1e-9), "{:?}", ecm_js.position);

    // The endoscope: paired frames of the rig's size, camera_info of the rig.
    let mut camera = DvrkStereoCamera::new(stereo_config).expect("stereo client");
    let frame = wait_for("a stereo pair", 60.0, || camera.capture().ok());
    let next = camera.capture().expect("a second pair");
    println!(
        "pairs at {:.3} and {:.3} s, {} x {}",
        frame.stamp_s,
        next.stamp_s,
        frame.left.width(),
        frame.left.height()
    );
    assert!(next.stamp_s > frame.stamp_s);
    assert!(frame.stamp_s > 1.7e9, "on the Unix epoch: {}", frame.stamp_s);
    for image in [&frame.left, &frame.right] {
        assert_eq!((image.width(), image.height()), (W, H));
    }
    assert_ne!(frame.left, frame.right, "two views, not one image twice");
    let mean = frame.left.data().iter().map(|&v| f64::from(v)).sum::<f64>() / (W * H * 3) as f64;
    assert!(mean > 10.0, "a rendered scene, not a black image: mean {mean:.1}");
    let (left, right) = wait_for("both camera_info", 10.0, || match camera.camera_info() {
        (Some(l), Some(r)) => Some((l, r)),
        _ => None,
    });
    assert_eq!((left.width, left.height), (W as u32, H as u32));
    assert_eq!(
        (left.k, left.d.clone(), left.r),
        (left_info.k, left_info.d.clone(), left_info.r)
    );
    assert_eq!((right.k, right.p), (right_info.k, right_info.p));
    assert_eq!(left.header.frame_id, "ecm_left");
    assert!((right.p[3] + rig.rectified.fx * rig.baseline_m).abs() < 1e-12);
    assert_eq!(left.distortion_model, "plumb_bob");
    assert!(left.d[0] < -0.1, "the raw views' barrel distortion: k1 = {}", left.d[0]);

    stop.store(true, Ordering::SeqCst);
    let summary = handle.join().expect("server thread").expect("served without failure");
    println!(
        "served {:.1} s: {} arm cycles, {} pairs",
        summary.served_s, summary.arm_cycles, summary.frames
    );
    assert!(summary.frames >= 2 && summary.arm_cycles > 10 && summary.served_s > 0.0);
    assert!(summary.refused.is_empty(), "refused: {:?}", summary.refused);
    assert!(refused.lock().expect("log").is_empty());
    let (zero, decode_errors, _) = camera.dropped();
    assert_eq!((zero, decode_errors), (0, 0));
}
