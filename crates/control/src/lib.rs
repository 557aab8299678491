//! Position-based visual servoing (the seed paper's 0.5 mm steps), the joint goals it turns
//! into, and the safety supervisor with the energy interlock.
//!
//! The control law and the goal computation are pure: [`Pbvs`] maps the measured tip to a
//! commanded tip goal, [`TipServo`] maps that to joints through the registration and IK. The
//! [`Supervisor`] is the one place that touches devices, and only through the `devices`
//! traits (never an implementation): it wraps any [`devices::Arm`] and
//! [`devices::EnergySwitch`], implements both itself, and trips (energy off, arm holding,
//! reason latched) on any broken rule.
//!
//! Tip localisation ([`tip`]) gives the measured tip the step law and the supervisor use:
//! [`register_camera_to_arm`] fits the registration `g_rc` (closed-form point-set fit, residual
//! reported) from tips seen at N arm poses against the arm model, and [`TipLocaliser`] adds to
//! the model's tip a kinematic offset filtered from the tip keypoint's ray (and the tip
//! disparity when there is one), with a chi-square gate on every measurement and a confidence
//! for [`CycleInputs::tip_confidence`]. `examples/tip_error.rs` measures it on the simulator.
//!
//! Conventions: points in the left rectified camera frame C (`_c`) or the PSM base R (`_r`),
//! metres; `g_rc` is the camera pose in the PSM base (`p_r = g_rc * p_c`); stamps are seconds
//! on the supervisor's clock.
//!
//! One cycle, on a simulated PSM whose true kinematics differ from the nominal model the
//! controller uses; the simulator's true tip stands in for the camera's measurement:
//!
//! ```
//! use control::{CycleInputs, Pbvs, PbvsParams, Supervisor, SupervisorParams, TipServo, Verdict};
//! use devices::{wait_while_busy, Arm, Clock, EnergyMode, EnergySwitch};
//! use geometry::Pose;
//! use kinematics::IkOptions;
//! use nalgebra::Vector3;
//! use sim::robot::{SimArm, SimArmConfig, SimClock, SimEnergyConfig, SimEnergySwitch};
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let clock = SimClock::new();
//! let mut config = SimArmConfig::psm("PSM1", 3);
//! config.home_q = vec![0.1, -0.1, 0.12, 0.2, 0.1, -0.1];
//! let nominal = config.nominal_model();
//! let mut arm = SimArm::new(config, clock.clone())?;
//! arm.enable()?;
//! arm.home()?;
//! wait_while_busy(&mut arm, &clock, 0.01, 10.0)?;
//! clock.advance(0.2);
//!
//! // The camera 80 mm above the tip, looking at it (a registration, here exact).
//! let g_rt = arm.true_tip_pose();
//! let g_rc = Pose::new(
//!     nalgebra::Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0),
//!     g_rt.translation + Vector3::new(0.0, 0.0, 0.08),
//! );
//! let tip_c = g_rc.inverse().transform_point(&g_rt.translation);
//! let path_c = vec![tip_c, tip_c + Vector3::new(0.002, 0.0, 0.0)];
//! let mut pbvs = Pbvs::new(path_c, PbvsParams::default())?;
//! let servo = TipServo::new(nominal.clone(), g_rc, IkOptions::default())?;
//! let energy = SimEnergySwitch::new(SimEnergyConfig::default())?;
//! let mut supervisor =
//!     Supervisor::new(arm, energy, clock.clone(), nominal, &g_rc, SupervisorParams::default())?;
//!
//! let step = pbvs.step(&tip_c)?; // the first point is where the tip is: on to the second
//! assert_eq!(step.goal_index, 1);
//! let now = clock.now_s();
//! let inputs = CycleInputs {
//!     camera_stamp_s: now,
//!     perception_stamp_s: now,
//!     perception_confidence: 0.9,
//!     tip_c,
//!     tip_confidence: 0.9,
//!     segment_c: pbvs.active_segment_c(),
//! };
//! assert_eq!(supervisor.check(&inputs), Verdict::Clear);
//! let q = supervisor.measured_js()?.position;
//! let goal = servo.joint_goal(&q, &tip_c, &step.tip_goal_c)?;
//! supervisor.servo_jp(&goal.q)?;
//! supervisor.set(Some(EnergyMode::Monopolar))?;
//!
//! // Next cycle the perception result is late: energy off and the arm holds at once.
//! clock.advance(0.3);
//! let late = CycleInputs { camera_stamp_s: clock.now_s(), ..inputs };
//! assert!(matches!(supervisor.check(&late), Verdict::Abort(_)));
//! assert_eq!(EnergySwitch::state(&mut supervisor)?, None);
//! assert!(supervisor.set(Some(EnergyMode::Monopolar)).is_err());
//! println!("abort reason: {}", supervisor.latched().unwrap());
//! # Ok(())
//! # }
//! ```

mod error;
pub mod pbvs;
pub mod registration;
mod servo;
pub mod supervisor;
pub mod tip;

pub use error::ControlError;
pub use pbvs::{
    distance_to_path, distance_to_segment, nearest_on_path, nearest_on_segment, Pbvs, PbvsParams, PbvsStep,
};
pub use registration::{register_camera_to_arm, register_camera_to_arm_consensus, Registration};
pub use servo::{JointGoal, TipServo};
pub use supervisor::{CycleInputs, Supervisor, SupervisorParams, Verdict, Violation, WorkspaceBox};
pub use tip::{
    tip_disparity, DisparityProbe, ErrorStats, HookKeypoints, Keypoint, TipEstimate, TipLocaliser, TipObservation,
    TipParams, VisionUse,
};
