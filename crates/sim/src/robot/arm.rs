//! A simulated dVRK arm (PSM or ECM) behind the [`devices::Arm`] trait.
//!
//! The arm is honest in the ways that matter to the controller: its true kinematics are a
//! perturbed copy of the nominal dVRK model drawn from a seed, and it reports its encoder
//! readings, which map to the true joint angles through the true scale and offset
//! (`theta = alpha q + beta`), so nominal FK of what it reports misses the true tip by
//! millimetres to tens of millimetres, as on a real dVRK. Its joints follow the setpoint with
//! a first-order lag under dVRK's velocity limits, commands arrive after a latency, goals are
//! clipped to the joint limits, and a tracking error beyond dVRK's thresholds powers it off.
//!
//! Time: the arm reads a shared [`SimClock`] and integrates on a fixed tick grid up to the
//! clock's time whenever it is used (or [`SimArm::update`] is called). Nothing moves unless
//! someone advances the clock, and the result depends only on the commands and their times,
//! not on how often the arm was queried.

use std::collections::VecDeque;

use devices::{check_joint_goal, seconds_to_ns, Arm, CrtkState, DeviceError, JointState, OperatingState, SimClock};
use geometry::{Adjoint, Pose, Twist, Vector3};
use kinematics::{
    ecm_nominal, perturbed_model, psm_nominal, ArmKind, DhChain, EcmScope, Perturbation, PoeModel, PsmTool,
    HOOK_WORKING_POINT_M,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::trajectory::JointTrajectory;

/// How a simulated arm is built and how it behaves.
#[derive(Clone, Debug, PartialEq)]
pub struct SimArmConfig {
    /// Name used in messages, e.g. `"PSM1"`.
    pub name: String,
    pub kind: ArmKind,
    /// Instrument on a PSM (ignored for the ECM).
    pub tool: PsmTool,
    /// Endoscope on the ECM (ignored for a PSM).
    pub scope: EcmScope,
    /// Seed of the true kinematic model.
    pub seed: u64,
    /// How far the true model is from nominal.
    pub perturbation: Perturbation,
    /// Working point after dVRK's tip frame (the hook's working point on a PSM).
    pub tip_offset: Pose,
    /// Time constant of the first-order joint tracking, seconds.
    pub tracking_time_constant_s: f64,
    /// Delay between a motion command (`servo_jp`, `move_jp`, `hold`) and the arm acting on
    /// it, seconds. State commands (`enable`, `disable`, `home`) act at once.
    pub latency_s: f64,
    /// Period of the simulated joint controller, seconds.
    pub tick_s: f64,
    /// Per joint, rad/s or m/s.
    pub velocity_limits: Vec<f64>,
    /// Per joint, for `move_jp` trajectories (our choice; dVRK's are not published in
    /// `reference/dvrk.md`), rad/s^2 or m/s^2.
    pub acceleration_limits: Vec<f64>,
    /// Per joint, |measured - setpoint| beyond which the arm faults, rad or m.
    pub tracking_error_limits: Vec<f64>,
    /// Readings at power-up.
    pub initial_q: Vec<f64>,
    /// Readings homing goes to.
    pub home_q: Vec<f64>,
}

impl SimArmConfig {
    /// A PSM carrying the cautery hook, with dVRK's motion limits and fault thresholds.
    pub fn psm(name: impl Into<String>, seed: u64) -> Self {
        let deg = f64::to_radians;
        let velocity_limits = vec![deg(90.0), deg(90.0), 0.2, deg(1080.0), deg(1080.0), deg(1080.0)];
        Self {
            name: name.into(),
            kind: ArmKind::Psm,
            tool: PsmTool::Hook,
            scope: EcmScope::Straight,
            seed,
            perturbation: Perturbation::default(),
            tip_offset: Pose::from_translation(Vector3::from(HOOK_WORKING_POINT_M)),
            tracking_time_constant_s: 0.02,
            latency_s: 0.01,
            tick_s: 0.001,
            acceleration_limits: velocity_limits.iter().map(|v| v * 5.0).collect(),
            velocity_limits,
            tracking_error_limits: vec![0.5, 0.5, 0.05, 0.6, 0.6, 0.6],
            initial_q: vec![0.0; 6],
            home_q: vec![0.0; 6],
        }
    }

    /// An ECM with a straight endoscope, with dVRK's motion limits and fault thresholds.
    pub fn ecm(name: impl Into<String>, seed: u64) -> Self {
        let deg = f64::to_radians;
        let velocity_limits = vec![deg(30.0), deg(30.0), 0.06, deg(30.0)];
        Self {
            name: name.into(),
            kind: ArmKind::Ecm,
            tool: PsmTool::Hook,
            scope: EcmScope::Straight,
            seed,
            perturbation: Perturbation::default(),
            tip_offset: Pose::identity(),
            tracking_time_constant_s: 0.02,
            latency_s: 0.01,
            tick_s: 0.001,
            acceleration_limits: velocity_limits.iter().map(|v| v * 5.0).collect(),
            velocity_limits,
            tracking_error_limits: vec![0.6, 0.6, 0.03, 0.25],
            initial_q: vec![0.0; 4],
            home_q: vec![0.0; 4],
        }
    }

    /// The nominal dVRK chain of this arm (what the arm is sold as).
    pub fn nominal_chain(&self) -> DhChain {
        match self.kind {
            ArmKind::Psm => psm_nominal(self.tool),
            ArmKind::Ecm => ecm_nominal(self.scope),
        }
    }

    /// The nominal model with this configuration's tip offset: what a controller without
    /// calibration would use. Not ground truth.
    pub fn nominal_model(&self) -> PoeModel {
        self.nominal_chain().to_poe().with_tip_offset(self.tip_offset)
    }

    /// The true model this configuration's seed draws.
    pub fn true_model(&self) -> PoeModel {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        perturbed_model(&self.nominal_model(), &self.perturbation, &mut rng)
    }

    fn check(&self, dof: usize, limits: &kinematics::JointLimits) -> Result<(), DeviceError> {
        let bad = |field: &str, message: String| DeviceError::Config {
            device: self.name.clone(),
            field: field.to_string(),
            message,
        };
        let positive = |field: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(bad(field, format!("{v} must be positive and finite")))
            }
        };
        positive("tracking_time_constant_s", self.tracking_time_constant_s)?;
        positive("tick_s", self.tick_s)?;
        if seconds_to_ns(self.tick_s) == 0 {
            return Err(bad("tick_s", format!("{} is below a nanosecond", self.tick_s)));
        }
        if !(self.latency_s.is_finite() && self.latency_s >= 0.0) {
            return Err(bad("latency_s", format!("{} must be >= 0", self.latency_s)));
        }
        for (field, values) in [
            ("velocity_limits", &self.velocity_limits),
            ("acceleration_limits", &self.acceleration_limits),
            ("tracking_error_limits", &self.tracking_error_limits),
        ] {
            if values.len() != dof {
                return Err(bad(field, format!("{} values for {dof} joints", values.len())));
            }
            for v in values {
                positive(field, *v)?;
            }
        }
        for (field, q) in [("initial_q", &self.initial_q), ("home_q", &self.home_q)] {
            if q.len() != dof {
                return Err(bad(field, format!("{} values for {dof} joints", q.len())));
            }
            if !limits.contains(q, 0.0) || q.iter().any(|v| !v.is_finite()) {
                return Err(bad(field, format!("{q:?} is outside the joint limits")));
            }
        }
        Ok(())
    }
}

/// A motion command on its way to the arm.
#[derive(Clone, Debug, PartialEq)]
enum Command {
    Servo(Vec<f64>),
    Move(Vec<f64>),
    Hold,
}

/// A simulated PSM or ECM. See the module documentation.
#[derive(Clone, Debug)]
pub struct SimArm {
    config: SimArmConfig,
    clock: SimClock,
    true_model: PoeModel,
    joint_names: Vec<&'static str>,
    tick_ns: u64,
    latency_ns: u64,
    /// Time of the last integrated tick.
    t_ns: u64,
    /// Encoder readings (what `measured_js` reports).
    q: Vec<f64>,
    qd: Vec<f64>,
    setpoint: Vec<f64>,
    setpoint_velocity: Vec<f64>,
    state: CrtkState,
    is_homed: bool,
    homing: bool,
    trajectory: Option<JointTrajectory>,
    /// Commands with the tick time (ns) from which they act, oldest first.
    pending: VecDeque<(u64, Command)>,
    blocked: Vec<bool>,
    fault_reason: Option<String>,
}

impl SimArm {
    /// Builds the arm, disabled and not homed, at `config.initial_q`, on `clock`'s time.
    pub fn new(config: SimArmConfig, clock: SimClock) -> Result<Self, DeviceError> {
        let chain = config.nominal_chain();
        let true_model = config.true_model();
        let dof = true_model.dof();
        config.check(dof, &true_model.limits)?;
        let q = config.initial_q.clone();
        Ok(Self {
            joint_names: chain.joints.iter().map(|j| j.name).collect(),
            tick_ns: seconds_to_ns(config.tick_s),
            latency_ns: seconds_to_ns(config.latency_s),
            t_ns: clock.now_ns(),
            qd: vec![0.0; dof],
            setpoint: q.clone(),
            setpoint_velocity: vec![0.0; dof],
            q,
            state: CrtkState::Disabled,
            is_homed: false,
            homing: false,
            trajectory: None,
            pending: VecDeque::new(),
            blocked: vec![false; dof],
            fault_reason: None,
            true_model,
            config,
            clock,
        })
    }

    pub fn config(&self) -> &SimArmConfig {
        &self.config
    }

    /// Joint names in dVRK's order (`yaw`, `pitch`, `insertion`, ...).
    pub fn joint_names(&self) -> &[&'static str] {
        &self.joint_names
    }

    /// Why the arm faulted, while it is in FAULT.
    pub fn fault_reason(&self) -> Option<&str> {
        self.fault_reason.as_deref()
    }

    /// Integrates the arm up to the clock's time, tick by tick.
    pub fn update(&mut self) {
        let now_ns = self.clock.now_ns();
        while self.t_ns + self.tick_ns <= now_ns {
            if self.is_at_rest() {
                // Every remaining tick would leave the state as it is: skip to the last one.
                self.t_ns += (now_ns - self.t_ns) / self.tick_ns * self.tick_ns;
                break;
            }
            self.t_ns += self.tick_ns;
            self.tick();
        }
    }

    /// Nothing is pending and the joints sit exactly on their setpoint (or are unpowered).
    fn is_at_rest(&self) -> bool {
        self.pending.is_empty()
            && self.trajectory.is_none()
            && self.qd.iter().all(|v| *v == 0.0)
            && (self.state != CrtkState::Enabled || self.q == self.setpoint)
    }

    /// Fault injection for tests and scenarios: a blocked joint stops moving (as if it hit
    /// something) while its setpoint goes on, so the tracking error grows.
    pub fn block_joint(&mut self, joint: usize, blocked: bool) {
        self.update();
        if let Some(b) = self.blocked.get_mut(joint) {
            *b = blocked;
        }
    }

    /// GROUND TRUTH, for metrics, rendering and tests only; a controller must never read it.
    /// The working point (e.g. the hook tip) in the arm's base frame: true FK of the true
    /// joint angles, `g_rt` for a PSM.
    pub fn true_tip_pose(&mut self) -> Pose {
        self.update();
        self.true_model.fk(&self.q)
    }

    /// GROUND TRUTH, for metrics and tests only. The true kinematic model; its FK of the
    /// reported readings is the true tip pose.
    pub fn true_model(&self) -> &PoeModel {
        &self.true_model
    }

    /// GROUND TRUTH, for metrics and tests only. The true joint angles
    /// `theta = alpha q + beta` behind the reported readings `q`.
    pub fn true_joint_angles(&mut self) -> Vec<f64> {
        self.update();
        (0..self.q.len()).map(|i| self.true_model.theta(i, self.q[i])).collect()
    }

    /// GROUND TRUTH, for rendering the instrument and for tests only. Each joint's true axis
    /// at the current configuration, as a twist in the base frame (`[v; w]`; for a revolute
    /// joint `w` is the axis direction and `axis_point()` a point on it, e.g. the PSM shaft
    /// runs along joint 4's axis from the RCM to the wrist).
    pub fn true_joint_twists(&mut self) -> Vec<Twist> {
        self.update();
        let mut g = Pose::identity();
        let mut twists = Vec::with_capacity(self.q.len());
        for (i, xi) in self.true_model.twists.iter().enumerate() {
            twists.push(g.adjoint(xi));
            g = g * xi.exp(self.true_model.theta(i, self.q[i]));
        }
        twists
    }

    fn now_s(&self) -> f64 {
        self.t_ns as f64 * 1e-9
    }

    fn tick(&mut self) {
        let t_ns = self.t_ns;
        while self.pending.front().is_some_and(|(at, _)| *at <= t_ns) {
            if let Some((_, command)) = self.pending.pop_front() {
                self.apply(command);
            }
        }
        if self.state != CrtkState::Enabled {
            self.qd.iter_mut().for_each(|v| *v = 0.0);
            return;
        }
        let t_s = self.now_s();
        if let Some(trajectory) = &self.trajectory {
            let (p, v) = trajectory.sample(t_s);
            self.setpoint = p;
            self.setpoint_velocity = v;
            if t_s >= trajectory.end_s() {
                self.trajectory = None;
                if self.homing {
                    self.homing = false;
                    self.is_homed = true;
                }
            }
        }
        let dt = self.config.tick_s;
        let decay = (-dt / self.config.tracking_time_constant_s).exp();
        for i in 0..self.q.len() {
            if self.blocked[i] {
                self.qd[i] = 0.0;
                continue;
            }
            let target = self.setpoint[i];
            let step_max = self.config.velocity_limits[i] * dt;
            let step = ((target + (self.q[i] - target) * decay) - self.q[i]).clamp(-step_max, step_max);
            self.q[i] += step;
            self.qd[i] = step / dt;
        }
        let limits = &self.config.tracking_error_limits;
        if let Some(i) = (0..self.q.len()).find(|&i| (self.q[i] - self.setpoint[i]).abs() > limits[i]) {
            let reason = format!(
                "tracking error on joint {i} ({}): |{:.4} - {:.4}| > {} at t = {:.3} s",
                self.joint_names[i], self.q[i], self.setpoint[i], limits[i], t_s
            );
            self.power_off(CrtkState::Fault);
            self.fault_reason = Some(reason);
        }
    }

    fn apply(&mut self, command: Command) {
        match command {
            Command::Servo(goal) => {
                self.trajectory = None;
                self.setpoint = goal;
                self.setpoint_velocity.iter_mut().for_each(|v| *v = 0.0);
            }
            Command::Move(goal) => {
                self.trajectory = Some(self.trajectory_to(&goal));
            }
            Command::Hold => {
                self.stop_at_measured();
            }
        }
    }

    fn trajectory_to(&self, goal: &[f64]) -> JointTrajectory {
        JointTrajectory::new(
            &self.setpoint,
            goal,
            self.now_s(),
            &self.config.velocity_limits,
            &self.config.acceleration_limits,
        )
    }

    fn stop_at_measured(&mut self) {
        self.trajectory = None;
        self.homing = false;
        self.setpoint = self.q.clone();
        self.setpoint_velocity.iter_mut().for_each(|v| *v = 0.0);
    }

    fn power_off(&mut self, state: CrtkState) {
        self.state = state;
        self.trajectory = None;
        self.homing = false;
        self.pending.clear();
        self.qd.iter_mut().for_each(|v| *v = 0.0);
        self.setpoint_velocity.iter_mut().for_each(|v| *v = 0.0);
    }

    /// Refuses anything but an enabled arm, naming why.
    fn require_enabled(&self) -> Result<(), DeviceError> {
        match self.state {
            CrtkState::Enabled => Ok(()),
            CrtkState::Fault => Err(DeviceError::Fault {
                device: self.config.name.clone(),
                reason: self.fault_reason.clone().unwrap_or_else(|| "in FAULT".into()),
            }),
            state => Err(DeviceError::NotEnabled {
                device: self.config.name.clone(),
                state,
            }),
        }
    }

    /// Validates, checks the state and clips a joint goal, as dVRK does.
    fn motion_goal(&mut self, goal: &[f64]) -> Result<Vec<f64>, DeviceError> {
        self.update();
        check_joint_goal(&self.config.name, &self.joint_names, self.q.len(), goal)?;
        self.require_enabled()?;
        if !self.is_homed {
            return Err(DeviceError::NotHomed {
                device: self.config.name.clone(),
            });
        }
        let mut clipped = goal.to_vec();
        self.true_model.limits.clamp(&mut clipped);
        Ok(clipped)
    }

    fn send(&mut self, command: Command) {
        let at_ns = self.clock.now_ns() + self.latency_ns;
        self.pending.push_back((at_ns, command));
    }

    fn joint_state(&self, position: &[f64], velocity: &[f64]) -> JointState {
        JointState {
            stamp_s: self.now_s(),
            position: position.to_vec(),
            velocity: velocity.to_vec(),
        }
    }
}

impl Arm for SimArm {
    fn name(&self) -> &str {
        &self.config.name
    }

    fn dof(&self) -> usize {
        self.q.len()
    }

    fn measured_js(&mut self) -> Result<JointState, DeviceError> {
        self.update();
        Ok(self.joint_state(&self.q, &self.qd))
    }

    fn setpoint_js(&mut self) -> Result<JointState, DeviceError> {
        self.update();
        Ok(self.joint_state(&self.setpoint, &self.setpoint_velocity))
    }

    fn servo_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
        let goal = self.motion_goal(goal)?;
        self.send(Command::Servo(goal));
        Ok(())
    }

    fn move_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
        let goal = self.motion_goal(goal)?;
        self.send(Command::Move(goal));
        Ok(())
    }

    fn operating_state(&mut self) -> Result<OperatingState, DeviceError> {
        self.update();
        let move_pending = self.pending.iter().any(|(_, c)| matches!(c, Command::Move(_)));
        Ok(OperatingState {
            state: self.state,
            is_homed: self.is_homed,
            is_busy: self.trajectory.is_some() || move_pending,
        })
    }

    fn enable(&mut self) -> Result<(), DeviceError> {
        self.update();
        if self.state != CrtkState::Enabled {
            self.state = CrtkState::Enabled;
            self.fault_reason = None;
            self.pending.clear();
            self.stop_at_measured();
        }
        Ok(())
    }

    fn disable(&mut self) -> Result<(), DeviceError> {
        self.update();
        self.power_off(CrtkState::Disabled);
        Ok(())
    }

    fn home(&mut self) -> Result<(), DeviceError> {
        self.update();
        self.require_enabled()?;
        self.pending.clear();
        self.trajectory = Some(self.trajectory_to(&self.config.home_q.clone()));
        self.homing = true;
        Ok(())
    }

    fn hold(&mut self) -> Result<(), DeviceError> {
        self.update();
        self.require_enabled()?;
        self.send(Command::Hold);
        Ok(())
    }
}
