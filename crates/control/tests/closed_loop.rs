//! The closed loop on a simulated PSM whose true kinematics differ from the nominal model the
//! controller uses. The simulator's true tip, seen through the true registration with seeded
//! noise, stands in for the camera's tip measurement (the tests may read ground truth; the
//! controller only gets the noisy measurement).

use control::{
    distance_to_path, CycleInputs, Pbvs, PbvsParams, Supervisor, SupervisorParams, TipServo, Verdict, Violation,
};
use devices::{wait_while_busy, Arm, Clock, DeviceError, EnergyMode, EnergySwitch, JointState, OperatingState};
use geometry::{so3_exp, Pose};
use kinematics::{solve_ik, IkOptions};
use nalgebra::{Matrix3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use sim::robot::{SimArm, SimArmConfig, SimClock, SimEnergyConfig, SimEnergySwitch};
use std::cell::RefCell;
use std::rc::Rc;

const PERIOD_S: f64 = 0.05;
const NOISE_M: f64 = 0.00005;
const Q_START: [f64; 6] = [0.1, -0.15, 0.13, 0.3, 0.1, -0.1];

/// A simulated arm the test keeps a handle on (for ground truth) while the supervisor owns
/// the other.
#[derive(Clone)]
struct SharedSimArm(Rc<RefCell<SimArm>>);

impl SharedSimArm {
    fn true_tip_r(&self) -> Vector3<f64> {
        self.0.borrow_mut().true_tip_pose().translation
    }
}

impl Arm for SharedSimArm {
    fn name(&self) -> &str {
        "PSM1"
    }
    fn dof(&self) -> usize {
        6
    }
    fn measured_js(&mut self) -> Result<JointState, DeviceError> {
        self.0.borrow_mut().measured_js()
    }
    fn setpoint_js(&mut self) -> Result<JointState, DeviceError> {
        self.0.borrow_mut().setpoint_js()
    }
    fn servo_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
        self.0.borrow_mut().servo_jp(goal)
    }
    fn move_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
        self.0.borrow_mut().move_jp(goal)
    }
    fn operating_state(&mut self) -> Result<OperatingState, DeviceError> {
        self.0.borrow_mut().operating_state()
    }
    fn enable(&mut self) -> Result<(), DeviceError> {
        self.0.borrow_mut().enable()
    }
    fn disable(&mut self) -> Result<(), DeviceError> {
        self.0.borrow_mut().disable()
    }
    fn home(&mut self) -> Result<(), DeviceError> {
        self.0.borrow_mut().home()
    }
    fn hold(&mut self) -> Result<(), DeviceError> {
        self.0.borrow_mut().hold()
    }
}

/// A simulated world for one test: the arm at `Q_START`, the true registration, the
/// controller's (nominal) model, a path in C and the noise source.
struct Bench {
    clock: SimClock,
    arm: SharedSimArm,
    config: SimArmConfig,
    g_rc_true: Pose,
    path_c: Vec<Vector3<f64>>,
    rng: ChaCha8Rng,
}

impl Bench {
    fn new(seed: u64) -> Bench {
        let clock = SimClock::new();
        let mut config = SimArmConfig::psm("PSM1", seed);
        config.home_q = Q_START.to_vec();
        let mut arm = SimArm::new(config.clone(), clock.clone()).unwrap();
        arm.enable().unwrap();
        arm.home().unwrap();
        wait_while_busy(&mut arm, &clock, 0.01, 20.0).unwrap();
        clock.advance(0.3);
        let tip_r = arm.true_tip_pose().translation;
        // The endoscope 80 mm from the tip, looking at it from above and the side, rolled.
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xC0A7);
        let eye_r = tip_r + Vector3::new(0.02, 0.015, 0.075);
        let z = (tip_r - eye_r).normalize();
        let x = Vector3::y().cross(&z).normalize();
        let y = z.cross(&x);
        let roll = so3_exp(&(z * 0.7));
        let g_rc_true = Pose::new(roll * Matrix3::from_columns(&[x, y, z]), eye_r);
        let tip_c = g_rc_true.inverse().transform_point(&tip_r);
        // Six goals 3 mm apart along a gentle curve, starting 4 mm from the tip.
        let start = tip_c + Vector3::new(0.004, -0.001, 0.001);
        let path_c = (0..6)
            .map(|k| {
                let t = k as f64;
                start + Vector3::new(0.003 * t, 0.002 * (0.8 * t).sin(), 0.0005 * t)
            })
            .collect();
        let _ = &mut rng;
        Bench {
            clock,
            arm: SharedSimArm(Rc::new(RefCell::new(arm))),
            config,
            g_rc_true,
            path_c,
            rng,
        }
    }

    fn true_tip_c(&self) -> Vector3<f64> {
        self.g_rc_true.inverse().transform_point(&self.arm.true_tip_r())
    }

    /// What the camera would report: the true tip plus seeded noise.
    fn measured_tip_c(&mut self) -> Vector3<f64> {
        let noise = Normal::new(0.0, NOISE_M).unwrap();
        let n = Vector3::new(
            noise.sample(&mut self.rng),
            noise.sample(&mut self.rng),
            noise.sample(&mut self.rng),
        );
        self.true_tip_c() + n
    }
}

/// What one servoed run did.
#[derive(Debug)]
struct Run {
    cycles: usize,
    /// True distance of the tip to each goal when the goal counted as reached, metres.
    reach_errors_m: Vec<f64>,
    max_commanded_step_m: f64,
    /// Largest true distance of the tip from the path after the first goal, metres.
    max_off_path_m: f64,
}

/// Servoes through the path with the nominal model and registration `g_rc_used`, straight to
/// the arm (no supervisor).
fn servo_path(bench: &mut Bench, g_rc_used: Pose, max_cycles: usize) -> Run {
    let mut pbvs = Pbvs::new(bench.path_c.clone(), PbvsParams::default()).unwrap();
    let servo = TipServo::new(bench.config.nominal_model(), g_rc_used, IkOptions::default()).unwrap();
    let mut run = Run {
        cycles: 0,
        reach_errors_m: vec![],
        max_commanded_step_m: 0.0,
        max_off_path_m: 0.0,
    };
    for cycle in 0..max_cycles {
        bench.clock.advance(PERIOD_S);
        let tip_c = bench.measured_tip_c();
        let true_tip_c = bench.true_tip_c();
        let before = pbvs.goal_index();
        let step = pbvs.step(&tip_c).unwrap();
        for k in before..step.goal_index {
            run.reach_errors_m.push((true_tip_c - bench.path_c[k]).norm());
        }
        if step.goal_index >= 1 {
            let off = distance_to_path(&true_tip_c, &bench.path_c[step.goal_index - 1..]);
            run.max_off_path_m = run.max_off_path_m.max(off);
        }
        if step.done {
            run.cycles = cycle;
            return run;
        }
        run.max_commanded_step_m = run.max_commanded_step_m.max((step.tip_goal_c - tip_c).norm());
        let q = bench.arm.measured_js().unwrap().position;
        let goal = servo.joint_goal(&q, &tip_c, &step.tip_goal_c).unwrap();
        bench.arm.servo_jp(&goal.q).unwrap();
    }
    panic!(
        "path not done after {max_cycles} cycles: {run:?}, goal {}",
        pbvs.goal_index()
    );
}

/// Where the arm ends up if each goal is sent through the nominal model and registration
/// directly (open loop): the model's error, which the feedback must remove.
fn open_loop_error_m(bench: &Bench) -> f64 {
    let model = bench.config.nominal_model();
    let q = bench.arm.0.borrow_mut().measured_js().unwrap().position;
    let goal_r = bench.g_rc_true.transform_point(&bench.path_c[0]);
    let target = Pose::new(model.fk(&q).rotation, goal_r);
    let q_open = solve_ik(&model, &target, &q, &IkOptions::default()).unwrap().q;
    let truth = bench.config.true_model();
    (truth.fk(&q_open).translation - goal_r).norm()
}

#[test]
fn pbvs_converges_with_the_nominal_arm_model() {
    for seed in [1, 2, 3, 4, 5] {
        let mut bench = Bench::new(seed);
        let open_loop_m = open_loop_error_m(&bench);
        assert!(
            open_loop_m > 0.003,
            "seed {seed}: the nominal model should be mm off, {open_loop_m}"
        );
        let g_rc = bench.g_rc_true;
        let run = servo_path(&mut bench, g_rc, 600);
        let worst = run.reach_errors_m.iter().cloned().fold(0.0, f64::max);
        println!(
            "seed {seed}: {} cycles, open-loop miss {:.2} mm, reach errors (true) {:?} mm, max off path {:.3} mm",
            run.cycles,
            open_loop_m * 1e3,
            run.reach_errors_m
                .iter()
                .map(|e| (e * 1e4).round() / 10.0)
                .collect::<Vec<_>>(),
            run.max_off_path_m * 1e3
        );
        assert_eq!(run.reach_errors_m.len(), 6, "every goal reached in order");
        // The measured tip was within 0.5 mm; the truth within that plus the noise.
        assert!(worst < 0.0005 + 4.0 * NOISE_M, "seed {seed}: {worst}");
        assert!(run.max_commanded_step_m <= 0.0005 + 1e-12);
        assert!(run.max_off_path_m < 0.001, "seed {seed}: {}", run.max_off_path_m);
        // ~19 mm at <= 0.5 mm per cycle is >= 38 cycles; the arm's lag costs some more.
        assert!(
            run.cycles >= 38 && run.cycles < 200,
            "seed {seed}: {} cycles",
            run.cycles
        );
    }
}

#[test]
fn feedback_corrects_a_wrong_registration() {
    let mut bench = Bench::new(7);
    let truth = bench.g_rc_true;
    // 4 mm off in position and 3 degrees off in rotation.
    let wrong = Pose::new(
        so3_exp(&Vector3::new(0.03, -0.04, 0.02).normalize().scale(3f64.to_radians())) * truth.rotation,
        truth.translation + Vector3::new(0.003, -0.002, 0.002),
    );
    let run = servo_path(&mut bench, wrong, 600);
    let worst = run.reach_errors_m.iter().cloned().fold(0.0, f64::max);
    println!(
        "wrong registration: {} cycles, worst true reach error {:.3} mm, max off path {:.3} mm",
        run.cycles,
        worst * 1e3,
        run.max_off_path_m * 1e3
    );
    assert_eq!(run.reach_errors_m.len(), 6);
    assert!(worst < 0.0005 + 4.0 * NOISE_M, "{worst}");
    assert!(run.cycles < 250, "{}", run.cycles);
}

/// The supervised loop: energy along the path, never refused on it, and a blocked joint
/// trips the supervisor in the cycle that sees it, with the arm holding afterwards.
fn supervised_run(
    bench: &mut Bench,
    block_at_goal: Option<usize>,
) -> (Supervisor<SharedSimArm, SimEnergySwitch, SimClock>, usize, f64) {
    let model = bench.config.nominal_model();
    let mut pbvs = Pbvs::new(bench.path_c.clone(), PbvsParams::default()).unwrap();
    let servo = TipServo::new(model.clone(), bench.g_rc_true, IkOptions::default()).unwrap();
    let energy = SimEnergySwitch::new(SimEnergyConfig::default()).unwrap();
    let mut supervisor = Supervisor::new(
        bench.arm.clone(),
        energy,
        bench.clock.clone(),
        model,
        &bench.g_rc_true,
        SupervisorParams::default(),
    )
    .unwrap();
    let mut energised_cycles = 0;
    let mut max_off_path_energised_m: f64 = 0.0;
    for _ in 0..600 {
        bench.clock.advance(PERIOD_S);
        let now = bench.clock.now_s();
        let tip_c = bench.measured_tip_c();
        let step = pbvs.step(&tip_c).unwrap();
        if step.done {
            supervisor.set(None).unwrap();
            return (supervisor, energised_cycles, max_off_path_energised_m);
        }
        if Some(step.goal_index) == block_at_goal {
            bench.arm.0.borrow_mut().block_joint(0, true);
        }
        let inputs = CycleInputs {
            camera_stamp_s: now,
            perception_stamp_s: now,
            perception_confidence: 0.9,
            tip_c,
            tip_confidence: 0.9,
            segment_c: pbvs.active_segment_c(),
        };
        let verdict = supervisor.check(&inputs);
        if supervisor.energy_on().is_some() {
            energised_cycles += 1;
            let off = distance_to_path(&bench.true_tip_c(), &bench.path_c);
            max_off_path_energised_m = max_off_path_energised_m.max(off);
        }
        match verdict {
            Verdict::Abort(_) => return (supervisor, energised_cycles, max_off_path_energised_m),
            Verdict::EnergyRefused(v) => {
                assert_eq!(step.goal_index, 0, "energy refused on the path: {v}");
                assert_eq!(v, Violation::NoPathSegment);
                assert!(supervisor.set(Some(EnergyMode::Monopolar)).is_err());
            }
            Verdict::Clear => {
                assert!(step.goal_index >= 1);
                supervisor.set(Some(EnergyMode::Monopolar)).unwrap();
            }
        }
        let q = supervisor.measured_js().unwrap().position;
        match servo.joint_goal(&q, &tip_c, &step.tip_goal_c) {
            Ok(goal) => supervisor.servo_jp(&goal.q).unwrap(),
            Err(e) => {
                supervisor.abort(e.to_string());
                return (supervisor, energised_cycles, max_off_path_energised_m);
            }
        }
    }
    panic!("the supervised run did not finish");
}

#[test]
fn supervised_pbvs_delivers_energy_along_the_path() {
    let mut bench = Bench::new(11);
    let (mut supervisor, energised, max_off_m) = supervised_run(&mut bench, None);
    println!(
        "supervised: energy on for {energised} cycles, true tip at most {:.3} mm off the path meanwhile",
        max_off_m * 1e3
    );
    assert!(supervisor.latched().is_none(), "{:?}", supervisor.latched());
    assert_eq!(supervisor.trips(), 0);
    assert!(energised > 30, "{energised}");
    assert!(max_off_m < 0.001, "{max_off_m}");
    assert_eq!(EnergySwitch::state(&mut supervisor).unwrap(), None);
}

/// After a trip: energy off, refused, motion refused, and the arm stays where it was.
fn assert_tripped_and_holding(supervisor: &mut Supervisor<SharedSimArm, SimEnergySwitch, SimClock>, bench: &Bench) {
    assert_eq!(supervisor.energy_on(), None);
    assert_eq!(EnergySwitch::state(supervisor).unwrap(), None, "off in the same cycle");
    assert!(supervisor.set(Some(EnergyMode::Monopolar)).is_err());
    // The hold makes the setpoint the measured position: after the latency the arm stays put
    // (the blocked joint included, so no tracking error grows any more).
    bench.clock.advance(0.05);
    let held = bench.true_tip_c();
    bench.clock.advance(0.5);
    let moved = (bench.true_tip_c() - held).norm();
    assert!(moved < 1e-6, "the arm moved {moved} m after the hold");
    let js = supervisor.measured_js().unwrap();
    let sp = supervisor.setpoint_js().unwrap();
    assert_eq!(js.position, sp.position);
    assert!(
        supervisor.servo_jp(&js.position).is_err(),
        "motion refused while latched"
    );
}

#[test]
fn a_blocked_joint_with_energy_on_trips_the_supervisor_off_the_path() {
    // The hook leaves the path by more than 1 mm before the joint's tracking error reaches
    // its 0.05 rad bound: the path rule catches it first.
    let mut bench = Bench::new(12);
    let (mut supervisor, energised, _) = supervised_run(&mut bench, Some(3));
    let reason = supervisor.latched().cloned().expect("tripped");
    println!("blocked joint with energy on: {reason}");
    assert!(matches!(reason, Violation::OffPath { .. }), "{reason}");
    assert!(energised > 0, "energy was on before the fault");
    assert_tripped_and_holding(&mut supervisor, &bench);
}

#[test]
fn a_blocked_joint_during_a_move_trips_the_supervisor_on_tracking() {
    // In the servo loop every goal starts from the measured joints, so a blocked joint's
    // tracking error never exceeds one step; it grows when the setpoint runs away on its own:
    // a trajectory (or another client commanding the arm, which dVRK allows).
    let mut bench = Bench::new(12);
    let model = bench.config.nominal_model();
    let energy = SimEnergySwitch::new(SimEnergyConfig::default()).unwrap();
    let mut supervisor = Supervisor::new(
        bench.arm.clone(),
        energy,
        bench.clock.clone(),
        model,
        &bench.g_rc_true,
        SupervisorParams::default(),
    )
    .unwrap();
    bench.arm.0.borrow_mut().block_joint(0, true);
    let mut goal = Q_START;
    goal[0] += 0.3;
    supervisor.move_jp(&goal).unwrap();
    let mut verdict = Verdict::Clear;
    let mut cycles = 0;
    while verdict == Verdict::Clear || matches!(verdict, Verdict::EnergyRefused(_)) {
        assert!(cycles < 100, "never tripped");
        cycles += 1;
        bench.clock.advance(0.02);
        let now = bench.clock.now_s();
        let inputs = CycleInputs {
            camera_stamp_s: now,
            perception_stamp_s: now,
            perception_confidence: 0.9,
            tip_c: bench.measured_tip_c(),
            tip_confidence: 0.9,
            segment_c: None,
        };
        verdict = supervisor.check(&inputs);
    }
    let reason = supervisor.latched().cloned().expect("tripped");
    println!("blocked joint during a move: {reason} after {cycles} cycles");
    assert!(matches!(reason, Violation::TrackingError { joint: 0, .. }), "{reason}");
    assert_eq!(
        supervisor.operating_state().unwrap().state,
        devices::CrtkState::Enabled,
        "caught before dVRK's own 0.5 rad fault"
    );
    assert_tripped_and_holding(&mut supervisor, &bench);
}

#[test]
fn an_ik_failure_aborts_through_the_supervisor() {
    // Joint 0 blocked from the start: the other joints cannot both move the tip and hold the
    // tool's orientation, the wrist runs into its limit and the IK gives up; the loop aborts.
    let mut bench = Bench::new(12);
    let (mut supervisor, _, _) = supervised_run(&mut bench, Some(0));
    let reason = supervisor.latched().cloned().expect("tripped");
    println!("blocked joint on the approach: {reason}");
    assert!(
        matches!(&reason, Violation::Aborted { reason } if reason.contains("no joint values reach")),
        "{reason}"
    );
    assert_tripped_and_holding(&mut supervisor, &bench);
}
