//! `DvrkArm` driving the simulator's arm, served by `dvrk::fake::FakeArmNode`, over real DDS.
//!
//! DDS discovery multicasts on every interface, so the test re-executes itself inside a new
//! network namespace that has only loopback (`unshare --net`, needs root); where that is not
//! allowed it says so and skips without touching the network.

use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use devices::{wait_while_busy, Arm, CrtkState, DeviceError, SimClock, SystemClock};
use dvrk::fake::FakeArmNode;
use dvrk::msg;
use dvrk::wire::Participant;
use dvrk::{DvrkArm, DvrkArmConfig};
use sim::robot::{SimArm, SimArmConfig};

/// Set in the re-executed test process, inside the namespace.
const INSIDE: &str = "DVRK_TEST_IN_LOOPBACK_NETNS";
const DOMAIN_ID: u16 = 17;

/// Runs the test `name` of this binary in a loopback-only network namespace. `None`: we are
/// the inner process, run the body. `Some(())`: the outer process is done (passed or skipped).
fn run_in_loopback_namespace(name: &str) -> Option<()> {
    if std::env::var_os(INSIDE).is_some() {
        return None;
    }
    let allowed = Command::new("unshare").args(["--net", "--", "true"]).status();
    if !matches!(allowed, Ok(s) if s.success()) {
        eprintln!(
            "SKIPPED {name}: cannot create a network namespace (`unshare --net` needs root); \
             DDS tests never run on real interfaces"
        );
        return Some(());
    }
    let exe = std::env::current_exe().expect("test binary path");
    let status = Command::new("unshare")
        .args([
            "--net",
            "--",
            "sh",
            "-c",
            r#"ip link set lo up && exec "$0" --exact "$1" --nocapture --test-threads 1"#,
        ])
        .arg(exe)
        .arg(name)
        .env(INSIDE, "1")
        .status()
        .expect("run the test inside the namespace");
    assert!(
        status.success(),
        "{name} failed inside the loopback namespace: {status}"
    );
    Some(())
}

/// Polls `f` until it gives a value, for at most `timeout_s` of wall time (a bound on a hung
/// test, not a timing assertion).
fn wait_for<T>(what: &str, timeout_s: f64, mut f: impl FnMut() -> Option<T>) -> T {
    let start = Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(
            start.elapsed().as_secs_f64() < timeout_s,
            "timed out waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

/// The simulated PSM served on `/PSM1/...`; sim time moves 5 ms per step, roughly real time.
fn serve(stop: Arc<AtomicBool>, paused: Arc<AtomicBool>, initial_q: Vec<f64>) -> std::thread::JoinHandle<Vec<String>> {
    std::thread::spawn(move || {
        let clock = SimClock::new();
        let mut config = SimArmConfig::psm("PSM1", 7);
        config.initial_q = initial_q;
        let arm = SimArm::new(config, clock.clone()).expect("sim arm");
        let node_config = DvrkArmConfig {
            domain_id: DOMAIN_ID,
            ..DvrkArmConfig::psm("PSM1")
        };
        let mut node = FakeArmNode::new(arm, node_config).expect("fake dVRK node");
        while !stop.load(Ordering::Relaxed) {
            if !paused.load(Ordering::Relaxed) {
                clock.advance(0.005);
                node.step().expect("publish");
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        node.errors().to_vec()
    })
}

#[test]
fn dvrk_arm_drives_a_simulated_psm_over_loopback_dds() {
    if run_in_loopback_namespace("dvrk_arm_drives_a_simulated_psm_over_loopback_dds").is_some() {
        return;
    }
    // Inside: nothing but loopback, so no DDS traffic can leave this machine.
    // (/proc/net/dev belongs to the namespace; /sys/class/net still shows the host's.)
    let dev = std::fs::read_to_string("/proc/net/dev").expect("/proc/net/dev");
    let interfaces: Vec<String> = dev
        .lines()
        .skip(2)
        .filter_map(|line| line.split(':').next())
        .map(|name| name.trim().to_string())
        .collect();
    assert_eq!(
        interfaces,
        vec!["lo".to_string()],
        "the namespace must hold only loopback"
    );

    let initial_q = vec![0.3, -0.2, 0.05, 0.1, 0.0, 0.0];
    let stop = Arc::new(AtomicBool::new(false));
    let paused = Arc::new(AtomicBool::new(false));
    let server = serve(stop.clone(), paused.clone(), initial_q.clone());

    let mut arm = DvrkArm::new(DvrkArmConfig {
        domain_id: DOMAIN_ID,
        // Generous for a loaded CI machine; the staleness check below pauses for longer.
        max_state_age_s: 0.5,
        ..DvrkArmConfig::psm("PSM1")
    })
    .expect("client");
    assert_eq!((arm.name(), arm.dof()), ("PSM1", 6));

    // Discovery, then the state dVRK starts in.
    let state = wait_for("operating_state", 30.0, || arm.operating_state().ok());
    assert_eq!(state.state, CrtkState::Disabled);
    assert!(!state.is_homed);
    let measured = wait_for("measured_js", 10.0, || arm.measured_js().ok());
    assert!(close(&measured.position, &initial_q, 1e-12), "{:?}", measured.position);
    assert!(
        measured.stamp_s > 1.7e9,
        "stamped with the wall clock, never zero: {}",
        measured.stamp_s
    );
    assert!(matches!(arm.servo_jp(&[0.0; 6]), Err(DeviceError::NotEnabled { .. })));
    assert!(matches!(
        arm.servo_jp(&[0.0; 5]),
        Err(DeviceError::JointCount { got: 5, .. })
    ));

    arm.enable().expect("enable");
    wait_for("ENABLED", 10.0, || {
        arm.operating_state().ok().filter(|s| s.state == CrtkState::Enabled)
    });
    assert!(matches!(arm.servo_jp(&[0.0; 6]), Err(DeviceError::NotHomed { .. })));

    // Homing: wait_while_busy must not return before the arm has even started.
    arm.home().expect("home");
    let homed = wait_while_busy(&mut arm, &SystemClock::new(), 0.01, 30.0).expect("homing");
    assert!(homed.is_homed && homed.state == CrtkState::Enabled, "{homed:?}");
    let home = vec![0.0; 6];
    wait_for("the arm at home", 10.0, || {
        arm.measured_js().ok().filter(|js| close(&js.position, &home, 1e-4))
    });

    // servo_jp: the setpoint becomes the goal, measured_js follows it.
    let goal = [0.02, -0.02, 0.01, 0.05, 0.02, -0.02];
    arm.servo_jp(&goal).expect("servo_jp");
    wait_for("setpoint_js = goal", 10.0, || {
        arm.setpoint_js().ok().filter(|js| close(&js.position, &goal, 1e-12))
    });
    let reached = wait_for("measured_js at the goal", 10.0, || {
        arm.measured_js().ok().filter(|js| close(&js.position, &goal, 1e-4))
    });
    println!("measured_js reached the servo goal: {:?}", reached.position);

    // move_jp: a trajectory; the arm is busy until it arrives.
    let target = [-0.1, 0.1, 0.05, -0.2, 0.1, 0.1];
    arm.move_jp(&target).expect("move_jp");
    let after = wait_while_busy(&mut arm, &SystemClock::new(), 0.01, 30.0).expect("move");
    assert_eq!(after.state, CrtkState::Enabled);
    wait_for("measured_js at the move_jp goal", 10.0, || {
        arm.measured_js().ok().filter(|js| close(&js.position, &target, 1e-4))
    });
    arm.hold().expect("hold");
    arm.servo_jp(&goal).expect("servo_jp back");
    wait_for("measured_js back at the servo goal", 10.0, || {
        arm.measured_js().ok().filter(|js| close(&js.position, &goal, 1e-3))
    });

    // A jump the arm cannot track faults it; FAULT blocks motion until enabled again.
    arm.servo_jp(&[0.9, -0.02, 0.01, 0.05, 0.02, -0.02])
        .expect("servo_jp jump");
    wait_for("FAULT", 10.0, || {
        arm.operating_state().ok().filter(|s| s.state == CrtkState::Fault)
    });
    assert!(matches!(arm.servo_jp(&goal), Err(DeviceError::Fault { .. })));
    arm.enable().expect("enable after fault");
    wait_for("ENABLED after the fault", 10.0, || {
        arm.operating_state().ok().filter(|s| s.state == CrtkState::Enabled)
    });
    let now = arm.measured_js().expect("measured_js").position;
    arm.servo_jp(&now).expect("motion accepted again after enable");

    // The publisher stops: old state is an error, never an old value.
    paused.store(true, Ordering::Relaxed);
    std::thread::sleep(Duration::from_millis(800));
    let err = arm.measured_js().expect_err("stale measured_js must fail");
    assert!(err.to_string().contains("stale"), "{err}");

    // A zero header stamp is dVRK's "invalid": never used as a reading.
    let other = Participant::new("other", DOMAIN_ID).expect("participant");
    let writer = other.writer::<msg::JointState>("/PSM1/measured_js", 1).expect("writer");
    let err = wait_for("the zero-stamped sample refused", 10.0, || {
        let invalid = msg::JointState {
            position: vec![0.0; 6],
            ..Default::default()
        };
        writer.write(invalid, None).expect("write");
        arm.measured_js()
            .err()
            .filter(|e| e.to_string().contains("zero header stamp"))
    });
    println!("{err}");
    drop(writer);

    paused.store(false, Ordering::Relaxed);
    wait_for("fresh measured_js again", 10.0, || arm.measured_js().ok());

    assert_eq!(arm.decode_errors().0, 0);
    stop.store(true, Ordering::Relaxed);
    let errors = server.join().expect("server thread");
    assert!(errors.is_empty(), "the node refused commands: {errors:?}");
}
