//! The simulated arm behaves as a dVRK arm does: operating-state rules, velocity-limited
//! tracking, clipping, tracking-error faults, command latency, determinism, and readings whose
//! nominal FK misses the true tip.

use devices::{wait_while_busy, Arm, Clock, CrtkState, DeviceError};
use geometry::Pose;
use kinematics::{calibration_sweep_ranges, ArmKind};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim::robot::{SimArm, SimArmConfig, SimClock};

const TICK_S: f64 = 0.001;

/// An enabled, homed arm at `q` (moved there with `move_jp`).
fn ready_arm(config: SimArmConfig, q: &[f64]) -> (SimArm, SimClock) {
    let clock = SimClock::new();
    let mut arm = SimArm::new(config, clock.clone()).unwrap();
    arm.enable().unwrap();
    arm.home().unwrap();
    wait_while_busy(&mut arm, &clock, TICK_S, 30.0).unwrap();
    arm.move_jp(q).unwrap();
    wait_while_busy(&mut arm, &clock, TICK_S, 30.0).unwrap();
    settle(&mut arm, &clock, 0.3);
    (arm, clock)
}

fn settle(arm: &mut SimArm, clock: &SimClock, duration_s: f64) {
    clock.advance(duration_s);
    arm.update();
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

#[test]
fn no_motion_before_enable_and_home() {
    let clock = SimClock::new();
    let mut config = SimArmConfig::psm("PSM1", 1);
    config.initial_q = vec![0.3, -0.2, 0.05, 0.5, 0.2, -0.1];
    let mut arm = SimArm::new(config.clone(), clock.clone()).unwrap();
    let goal = [0.1, 0.1, 0.1, 0.0, 0.0, 0.0];

    let state = arm.operating_state().unwrap();
    assert_eq!(state.state, CrtkState::Disabled);
    assert!(!state.is_homed && !state.is_busy);
    assert!(matches!(arm.servo_jp(&goal), Err(DeviceError::NotEnabled { .. })));
    assert!(matches!(arm.move_jp(&goal), Err(DeviceError::NotEnabled { .. })));
    assert!(matches!(arm.home(), Err(DeviceError::NotEnabled { .. })));
    assert!(matches!(arm.hold(), Err(DeviceError::NotEnabled { .. })));
    settle(&mut arm, &clock, 1.0);
    assert_eq!(arm.measured_js().unwrap().position, config.initial_q);

    arm.enable().unwrap();
    assert!(matches!(arm.servo_jp(&goal), Err(DeviceError::NotHomed { .. })));
    assert!(matches!(arm.move_jp(&goal), Err(DeviceError::NotHomed { .. })));
    settle(&mut arm, &clock, 1.0);
    assert_eq!(arm.measured_js().unwrap().position, config.initial_q);

    arm.home().unwrap();
    let state = arm.operating_state().unwrap();
    assert!(state.is_busy && !state.is_homed);
    let state = wait_while_busy(&mut arm, &clock, 0.01, 10.0).unwrap();
    assert!(state.is_homed && state.accepts_motion());
    settle(&mut arm, &clock, 0.3);
    assert!(max_abs_diff(&arm.measured_js().unwrap().position, &config.home_q) < 1e-6);

    arm.move_jp(&goal).unwrap();
    assert!(
        arm.operating_state().unwrap().is_busy,
        "busy while the command is in flight"
    );
    wait_while_busy(&mut arm, &clock, 0.01, 10.0).unwrap();
    settle(&mut arm, &clock, 0.3);
    assert!(max_abs_diff(&arm.measured_js().unwrap().position, &goal) < 1e-6);

    arm.disable().unwrap();
    assert!(matches!(arm.servo_jp(&goal), Err(DeviceError::NotEnabled { .. })));
    assert!(matches!(
        arm.servo_jp(&[0.0; 5]),
        Err(DeviceError::JointCount {
            expected: 6,
            got: 5,
            ..
        })
    ));
    match arm.servo_jp(&[0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0]) {
        Err(DeviceError::BadCommand { joint, joint_name, .. }) => {
            assert_eq!((joint, joint_name.as_str()), (2, "insertion"))
        }
        other => panic!("expected a bad command, got {other:?}"),
    }
}

/// Steps `arm` tick by tick until every joint is within `tol` of `goal`; returns the time
/// taken and the peak |velocity| of each joint on the way.
fn time_to_reach(arm: &mut SimArm, clock: &SimClock, goal: &[f64], tol: f64) -> (f64, Vec<f64>) {
    let start_s = clock.now_s();
    let mut peak = vec![0.0f64; goal.len()];
    loop {
        clock.advance(TICK_S);
        let js = arm.measured_js().unwrap();
        for (p, v) in peak.iter_mut().zip(&js.velocity) {
            *p = p.max(v.abs());
        }
        if max_abs_diff(&js.position, goal) < tol {
            return (clock.now_s() - start_s, peak);
        }
        assert!(clock.now_s() - start_s < 60.0, "never reached {goal:?}");
    }
}

#[test]
fn tracking_reaches_goals_no_faster_than_the_velocity_limits() {
    // PSM move: yaw 1.2 rad at 90 deg/s is the slowest joint (0.76 s at full speed).
    let config = SimArmConfig::psm("PSM1", 2);
    let v_max = config.velocity_limits.clone();
    let (mut arm, clock) = ready_arm(config, &[-0.6, 0.0, 0.05, 0.0, 0.0, 0.0]);
    let goal = [0.6, 0.3, 0.15, 2.0, 0.5, -0.5];
    arm.move_jp(&goal).unwrap();
    let (t, peak) = time_to_reach(&mut arm, &clock, &goal, 1e-3);
    let bound = 1.2 / v_max[0];
    assert!(t >= bound, "{t} s < {bound} s at the velocity limit");
    // a quintic needs 1.875x the bound; lag and latency add a little
    assert!(t <= 1.875 * bound + 0.15, "{t} s");
    for i in 0..6 {
        assert!(
            peak[i] <= v_max[i] * (1.0 + 1e-9),
            "joint {i}: {} > {}",
            peak[i],
            v_max[i]
        );
    }
    assert!(peak[0] > 0.9 * v_max[0], "yaw is limited by its velocity: {}", peak[0]);

    // servo_jp of 0.3 rad (below the 0.5 rad fault threshold) is velocity-limited too.
    let mut goal2 = goal;
    goal2[0] -= 0.3;
    arm.servo_jp(&goal2).unwrap();
    let (t, peak) = time_to_reach(&mut arm, &clock, &goal2, 1e-4);
    assert!(t >= 0.3 / v_max[0] + 0.01, "{t}");
    assert!(t < 0.3 / v_max[0] + 0.2, "{t}");
    assert!((peak[0] - v_max[0]).abs() < 1e-9, "servo jump saturates: {}", peak[0]);
    assert_eq!(arm.operating_state().unwrap().state, CrtkState::Enabled);

    // ECM insertion 0.15 m at 60 mm/s.
    let config = SimArmConfig::ecm("ECM", 2);
    let v_ins = config.velocity_limits[2];
    let (mut arm, clock) = ready_arm(config, &[0.0, 0.0, 0.05, 0.0]);
    let goal = [0.1, -0.1, 0.2, 0.2];
    arm.move_jp(&goal).unwrap();
    let (t, peak) = time_to_reach(&mut arm, &clock, &goal, 1e-4);
    assert!(t >= 0.15 / v_ins && t <= 1.875 * 0.15 / v_ins + 0.15, "{t}");
    assert!(peak[2] <= v_ins * (1.0 + 1e-9));
}

#[test]
fn goals_are_clipped_to_the_joint_limits() {
    let config = SimArmConfig::psm("PSM1", 3);
    let limits = config.true_model().limits;
    let (mut arm, clock) = ready_arm(config, &[0.0, 0.0, 0.1, 0.0, 0.0, 0.0]);
    arm.move_jp(&[3.0, -2.0, 0.5, 9.0, -9.0, 9.0]).unwrap();
    wait_while_busy(&mut arm, &clock, 0.01, 20.0).unwrap();
    let expected = [
        limits.upper[0],
        limits.lower[1],
        limits.upper[2],
        limits.upper[3],
        limits.lower[4],
        limits.upper[5],
    ];
    assert_eq!(arm.setpoint_js().unwrap().position, expected);
    settle(&mut arm, &clock, 0.5);
    assert!(max_abs_diff(&arm.measured_js().unwrap().position, &expected) < 1e-9);
    // servo_jp near a limit: the overshoot is clipped, so no fault.
    let mut goal = expected;
    goal[0] += 0.4;
    goal[2] = 0.3;
    goal[4] -= 0.5;
    arm.servo_jp(&goal).unwrap();
    settle(&mut arm, &clock, 0.1);
    let sp = arm.setpoint_js().unwrap().position;
    assert_eq!(sp, expected);
    assert_eq!(arm.operating_state().unwrap().state, CrtkState::Enabled);
}

#[test]
fn tracking_error_faults_power_off_and_refuse_commands() {
    // A servo jump beyond the 0.5 rad yaw threshold faults within a tick of arriving.
    let config = SimArmConfig::psm("PSM1", 4);
    let latency_s = config.latency_s;
    let q0 = [0.0, 0.0, 0.1, 0.0, 0.0, 0.0];
    let (mut arm, clock) = ready_arm(config.clone(), &q0);
    let t0 = clock.now_s();
    arm.servo_jp(&[0.8, 0.0, 0.1, 0.0, 0.0, 0.0]).unwrap();
    let mut fault_s = None;
    for _ in 0..100 {
        clock.advance(TICK_S);
        if arm.operating_state().unwrap().state == CrtkState::Fault {
            fault_s = Some(clock.now_s() - t0);
            break;
        }
    }
    let fault_s = fault_s.expect("no tracking-error fault");
    assert!((latency_s..latency_s + 0.003).contains(&fault_s), "{fault_s}");
    assert!(arm.fault_reason().unwrap().contains("yaw"));
    assert!(matches!(arm.servo_jp(&q0), Err(DeviceError::Fault { .. })));
    assert!(matches!(arm.move_jp(&q0), Err(DeviceError::Fault { .. })));
    let frozen = arm.measured_js().unwrap().position;
    settle(&mut arm, &clock, 1.0);
    let js = arm.measured_js().unwrap();
    assert_eq!(js.position, frozen, "a faulted arm stops following");
    assert!(js.velocity.iter().all(|v| *v == 0.0));
    // Enabling again recovers, holding where it stopped.
    arm.enable().unwrap();
    assert_eq!(arm.setpoint_js().unwrap().position, frozen);
    arm.servo_jp(&frozen).unwrap();

    // A blocked insertion joint faults once the setpoint runs 50 mm ahead of it.
    let (mut arm, clock) = ready_arm(config, &q0);
    arm.block_joint(2, true);
    arm.move_jp(&[0.0, 0.0, 0.2, 0.0, 0.0, 0.0]).unwrap();
    let mut faulted = false;
    for _ in 0..3000 {
        clock.advance(TICK_S);
        let sp = arm.setpoint_js().unwrap().position[2];
        if arm.operating_state().unwrap().state == CrtkState::Fault {
            let q = arm.measured_js().unwrap().position[2];
            assert!((q - 0.1).abs() < 1e-9, "the blocked joint moved to {q}");
            assert!((sp - q - 0.05).abs() < 2e-3, "fault at an error of {}", sp - q);
            faulted = true;
            break;
        }
        assert!(sp - 0.1 <= 0.05, "no fault at an error of {}", sp - 0.1);
    }
    assert!(faulted);
    assert!(arm.fault_reason().unwrap().contains("insertion"));
}

/// Time from a small servo step until the measured yaw first moves.
fn response_delay_s(latency_s: f64) -> f64 {
    let mut config = SimArmConfig::psm("PSM1", 5);
    config.latency_s = latency_s;
    let q0 = [0.0, 0.0, 0.1, 0.0, 0.0, 0.0];
    let (mut arm, clock) = ready_arm(config, &q0);
    clock.advance(0.0004); // commands arrive between ticks too
    let t0 = clock.now_s();
    let yaw0 = arm.measured_js().unwrap().position[0];
    arm.servo_jp(&[0.05, 0.0, 0.1, 0.0, 0.0, 0.0]).unwrap();
    for _ in 0..1000 {
        clock.advance(TICK_S / 4.0);
        let js = arm.measured_js().unwrap();
        if js.position[0] != yaw0 {
            return js.stamp_s - t0;
        }
    }
    panic!("no response");
}

#[test]
fn latency_delays_the_response_by_the_configured_time() {
    for latency_s in [0.0, 0.01, 0.05] {
        let delay = response_delay_s(latency_s);
        assert!(
            delay >= latency_s && delay <= latency_s + TICK_S + 1e-9,
            "latency {latency_s}: moved after {delay} s"
        );
    }
}

/// Measured readings of a fixed command sequence, queried every `query_every` ticks.
fn run(seed: u64, query_every: usize) -> (Vec<f64>, Pose) {
    let clock = SimClock::new();
    let mut arm = SimArm::new(SimArmConfig::psm("PSM1", seed), clock.clone()).unwrap();
    arm.enable().unwrap();
    arm.home().unwrap();
    wait_while_busy(&mut arm, &clock, 0.01, 10.0).unwrap();
    arm.move_jp(&[0.4, -0.3, 0.12, 1.0, 0.3, -0.4]).unwrap();
    let mut log = vec![];
    for k in 0..1500 {
        clock.advance(TICK_S);
        if k == 700 {
            arm.servo_jp(&[0.3, -0.2, 0.13, 0.9, 0.2, -0.3]).unwrap();
        }
        if k % query_every == 0 {
            log.extend(arm.measured_js().unwrap().position);
        }
    }
    (log, arm.true_tip_pose())
}

#[test]
fn the_same_seed_gives_the_same_arm_bit_for_bit() {
    let a = SimArmConfig::psm("PSM1", 11).true_model();
    assert_eq!(a, SimArmConfig::psm("PSM1", 11).true_model());
    assert_ne!(a, SimArmConfig::psm("PSM1", 12).true_model());
    let (log_a, tip_a) = run(11, 1);
    let (log_b, tip_b) = run(11, 1);
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&log_a), bits(&log_b));
    assert_eq!(tip_a, tip_b);
    // Querying less often changes nothing: the arm integrates on its own tick grid.
    let (_, tip_sparse) = run(11, 500);
    assert_eq!(tip_a, tip_sparse);
    let (_, tip_other) = run(12, 1);
    assert_ne!(tip_a, tip_other);
}

/// Mean distance between nominal FK of the readings and the true tip over random readings.
fn mean_nominal_error_m(config: &SimArmConfig, samples: usize, rng: &mut ChaCha8Rng) -> f64 {
    let (nominal, truth) = (config.nominal_model(), config.true_model());
    let ranges = calibration_sweep_ranges(config.kind);
    let total: f64 = (0..samples)
        .map(|_| {
            let q: Vec<f64> = ranges.iter().map(|(lo, hi)| rng.random_range(*lo..=*hi)).collect();
            (nominal.fk(&q).translation - truth.fk(&q).translation).norm()
        })
        .sum();
    total / samples as f64
}

#[test]
fn nominal_fk_of_the_readings_misses_the_true_tip_realistically() {
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    for seed in 0..5 {
        for config in [SimArmConfig::psm("PSM1", seed), SimArmConfig::ecm("ECM", seed)] {
            let mean_m = mean_nominal_error_m(&config, 200, &mut rng);
            println!("{:?} seed {seed}: mean error {:.1} mm", config.kind, mean_m * 1e3);
            assert!(
                (0.003..0.08).contains(&mean_m),
                "{:?} seed {seed}: mean error {:.1} mm",
                config.kind,
                mean_m * 1e3
            );
        }
    }

    // On the arm itself: what it reports, through the nominal model, is off by millimetres;
    // through the true model, it is exact; the readings invert the true scale and offset.
    let config = SimArmConfig::psm("PSM1", 21);
    let nominal = config.nominal_model();
    let ranges = calibration_sweep_ranges(ArmKind::Psm);
    let (mut arm, clock) = ready_arm(config, &[0.0, 0.0, 0.1, 0.0, 0.0, 0.0]);
    let mut errors = vec![];
    for _ in 0..4 {
        let goal: Vec<f64> = ranges.iter().map(|(lo, hi)| rng.random_range(*lo..=*hi)).collect();
        arm.move_jp(&goal).unwrap();
        wait_while_busy(&mut arm, &clock, 0.01, 20.0).unwrap();
        settle(&mut arm, &clock, 0.2);
        let q = arm.measured_js().unwrap().position;
        let g_rt = arm.true_tip_pose();
        let model = arm.true_model().clone();
        assert_eq!(model.fk(&q), g_rt);
        let theta = arm.true_joint_angles();
        for i in 0..6 {
            let reading = (theta[i] - model.beta[i]) / model.alpha[i];
            assert!((reading - q[i]).abs() < 1e-12, "joint {i}");
            assert!((theta[i] - q[i]).abs() > 1e-6, "joint {i} reads its true angle");
        }
        errors.push((nominal.fk(&q).translation - g_rt.translation).norm());
    }
    let mean_m = errors.iter().sum::<f64>() / errors.len() as f64;
    println!("on the arm: {errors:?}");
    assert!((0.002..0.08).contains(&mean_m), "{errors:?}");
}

#[test]
fn hold_freezes_the_setpoint_where_the_arm_is() {
    let config = SimArmConfig::psm("PSM1", 6);
    let (v_max, latency_s) = (config.velocity_limits.clone(), config.latency_s);
    let q0 = [-0.5, 0.0, 0.05, 0.0, 0.0, 0.0];
    let goal = [0.7, 0.4, 0.2, 1.0, 0.0, 0.0];
    let (mut arm, clock) = ready_arm(config, &q0);
    arm.move_jp(&goal).unwrap();
    clock.advance(0.4);
    let at_call = arm.measured_js().unwrap().position;
    arm.hold().unwrap();
    clock.advance(latency_s + 0.005);
    let state = arm.operating_state().unwrap();
    assert!(!state.is_busy, "hold ends the trajectory");
    let held = arm.setpoint_js().unwrap().position;
    for i in 0..6 {
        let drift = (held[i] - at_call[i]).abs();
        assert!(drift <= v_max[i] * (latency_s + 0.002), "joint {i} drifted {drift}");
    }
    assert!(
        held[0] > q0[0] + 0.05 && held[0] < goal[0] - 0.3,
        "stopped mid-way: {held:?}"
    );
    settle(&mut arm, &clock, 1.0);
    assert_eq!(arm.setpoint_js().unwrap().position, held);
    assert!(max_abs_diff(&arm.measured_js().unwrap().position, &held) < 1e-6);
}

#[test]
fn true_joint_twists_are_the_current_axes() {
    // Turning joint i by d moves the tip as exp(xi_i' d) with xi_i' the reported current twist.
    let config = SimArmConfig::psm("PSM1", 8);
    let q = [0.3, -0.2, 0.12, 0.5, 0.2, -0.3];
    let (mut arm, _clock) = ready_arm(config, &q);
    let q = arm.measured_js().unwrap().position;
    let twists = arm.true_joint_twists();
    let model = arm.true_model().clone();
    let g = model.fk(&q);
    for (i, xi) in twists.iter().enumerate() {
        let d = 1e-3;
        let mut q2 = q.clone();
        q2[i] += d / model.alpha[i];
        let moved = model.fk(&q2);
        let predicted = xi.exp(d) * g;
        assert!((moved.translation - predicted.translation).norm() < 1e-12, "joint {i}");
        assert!((moved.rotation - predicted.rotation).norm() < 1e-12, "joint {i}");
    }
    // the first axis does not depend on the configuration
    assert_eq!(twists[0], model.twists[0]);
}
