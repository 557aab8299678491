//! `DvrkArm` driving the simulator's arm, served by `dvrk::serve::ArmServer`, over real DDS.
//!
//! DDS discovery multicasts on every interface, so the test re-executes itself inside a new
//! network namespace that has only loopback (`unshare --net`, needs root); where that is not
//! allowed it says so and skips without touching the network.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use devices::{wait_while_busy, Arm, CrtkState, DeviceError, SimClock, SystemClock};
use dvrk::msg;
use dvrk::serve::ArmServer;
use dvrk::wire::Participant;
use dvrk::{DvrkArm, DvrkArmConfig};
use sim::robot::{SimArm, SimArmConfig};

mod common;
use common::{assert_only_loopback, run_in_loopback_namespace, wait_for};

const DOMAIN_ID: u16 = 17;

fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

/// The simulated PSM served on `/PSM1/...`; sim time moves 5 ms per step, roughly real time.
fn serve(
    stop: Arc<AtomicBool>,
    paused: Arc<AtomicBool>,
    invalid: Arc<AtomicBool>,
    initial_q: Vec<f64>,
) -> std::thread::JoinHandle<Vec<String>> {
    std::thread::spawn(move || {
        let clock = SimClock::new();
        let mut config = SimArmConfig::psm("PSM1", 7);
        config.initial_q = initial_q;
        let arm = SimArm::new(config, clock.clone()).expect("sim arm");
        let node_config = DvrkArmConfig {
            domain_id: DOMAIN_ID,
            ..DvrkArmConfig::psm("PSM1")
        };
        let mut node = ArmServer::new(arm, node_config).expect("fake dVRK node");
        while !stop.load(Ordering::Relaxed) {
            if !paused.load(Ordering::Relaxed) {
                node.set_stamps_invalid(invalid.load(Ordering::Relaxed));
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
    assert_only_loopback();

    let initial_q = vec![0.3, -0.2, 0.05, 0.1, 0.0, 0.0];
    let stop = Arc::new(AtomicBool::new(false));
    let paused = Arc::new(AtomicBool::new(false));
    let invalid = Arc::new(AtomicBool::new(false));
    let server = serve(stop.clone(), paused.clone(), invalid.clone(), initial_q.clone());

    let mut arm = DvrkArm::new(DvrkArmConfig {
        domain_id: DOMAIN_ID,
        // Generous for a loaded CI machine; the staleness check below pauses for longer.
        state_timeout_s: 0.5,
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

    // The dead-man: the publisher stops, and within the timeout reads fail naming the topic
    // and the age, and servo goals are no longer sent.
    paused.store(true, Ordering::Relaxed);
    let err = wait_for("stale measured_js", 10.0, || arm.measured_js().err());
    println!("publisher paused: {err}");
    let text = err.to_string();
    assert!(
        text.contains("/PSM1/measured_js: stale: no valid sample for") && text.contains("state_timeout_s 0.500"),
        "{text}"
    );
    let refused = arm.servo_jp(&goal).expect_err("no servo_jp without a heartbeat");
    assert!(refused.to_string().contains("servo_jp refused (dead-man)"), "{refused}");
    assert!(arm.move_jp(&goal).is_err());
    paused.store(false, Ordering::Relaxed);
    wait_for("fresh measured_js again", 10.0, || arm.measured_js().ok());
    arm.servo_jp(&goal).expect("servo_jp with the heartbeat back");

    // Zero header stamps (dVRK's "invalid") keep arriving: never a reading, never a heartbeat.
    invalid.store(true, Ordering::Relaxed);
    let err = wait_for("the zero-stamped samples refused", 10.0, || {
        arm.measured_js()
            .err()
            .filter(|e| e.to_string().contains("zero header stamp"))
    });
    println!("zero stamps: {err}");
    let refused = arm.servo_jp(&goal).expect_err("no servo_jp on invalid state");
    assert!(refused.to_string().contains("dead-man"), "{refused}");
    invalid.store(false, Ordering::Relaxed);
    wait_for("valid measured_js again", 10.0, || arm.measured_js().ok());

    // A zero-stamped sample from another writer hides the valid ones too.
    let other = Participant::new("other", DOMAIN_ID).expect("participant");
    let writer = other.writer::<msg::JointState>("/PSM1/measured_js", 1).expect("writer");
    paused.store(true, Ordering::Relaxed);
    wait_for("the other writer's zero-stamped sample refused", 10.0, || {
        let invalid = msg::JointState {
            position: vec![0.0; 6],
            ..Default::default()
        };
        writer.write(invalid, None).expect("write");
        arm.measured_js()
            .err()
            .filter(|e| e.to_string().contains("zero header stamp"))
    });
    drop(writer);
    paused.store(false, Ordering::Relaxed);
    wait_for("valid measured_js again", 10.0, || arm.measured_js().ok());

    // A jump the arm cannot track faults it. FAULT is terminal for the connection: motion
    // stays refused even after the arm is enabled again.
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
    let now = wait_for("measured_js", 10.0, || arm.measured_js().ok()).position;
    let refused = arm.servo_jp(&now).expect_err("FAULT is terminal for this connection");
    assert!(
        matches!(&refused, DeviceError::Fault { reason, .. } if reason.contains("reconnect")),
        "{refused}"
    );
    assert!(arm.move_jp(&now).is_err());
    assert!(arm.fault_latched_s().is_some());
    println!("after FAULT and enable: {refused}");
    assert_eq!(arm.decode_errors().0, 0);
    drop(arm);

    // A reconnect (a new client) may move the re-enabled arm again.
    let mut arm = DvrkArm::new(DvrkArmConfig {
        domain_id: DOMAIN_ID,
        state_timeout_s: 0.5,
        ..DvrkArmConfig::psm("PSM1")
    })
    .expect("client");
    wait_for("ENABLED on reconnecting", 30.0, || {
        arm.operating_state().ok().filter(|s| s.state == CrtkState::Enabled)
    });
    let now = wait_for("measured_js", 10.0, || arm.measured_js().ok()).position;
    arm.servo_jp(&now).expect("motion accepted after the reconnect");
    assert_eq!(arm.fault_latched_s(), None);

    assert_eq!(arm.decode_errors().0, 0);
    stop.store(true, Ordering::Relaxed);
    let errors = server.join().expect("server thread");
    assert!(errors.is_empty(), "the node refused commands: {errors:?}");
}
