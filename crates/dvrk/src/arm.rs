//! A dVRK arm (PSM1, PSM2, ECM) as a [`devices::Arm`], over its CRTK topics.
//!
//! A background thread drains the state topics as they arrive and keeps the newest sample of
//! each with its local arrival time, so that staleness is measured on this computer's clock
//! (dVRK's stamps are on the robot computer's clock, which need not agree with ours).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use devices::{check_joint_goal, Arm, CrtkState, DeviceError, JointState, OperatingState};

use crate::msg::{self, Empty, Header, StringStamped};
use crate::wire::{drain, Participant, Reader, Writer};
use crate::DvrkError;

/// Which arm, where its topics are, and how old its state may be.
#[derive(Clone, Debug, PartialEq)]
pub struct DvrkArmConfig {
    /// The arm's name and topic namespace, e.g. `"PSM1"` (topics `/PSM1/measured_js`, ...).
    pub arm: String,
    /// A namespace in front of the arm's, e.g. `"/lab2"` for `/lab2/PSM1/measured_js`; `""`
    /// for dVRK's default.
    pub namespace: String,
    /// Joint names in dVRK's order (also sent in the commands' `name` field).
    pub joint_names: Vec<String>,
    /// ROS_DOMAIN_ID.
    pub domain_id: u16,
    /// Oldest `measured_js` / `setpoint_js` (by local arrival time) still used, seconds;
    /// older is an error, never an old value. dVRK publishes at 100 Hz.
    pub max_state_age_s: f64,
    /// After `home` or `move_jp`, how long the arm counts as busy while its `operating_state`
    /// does not yet say so (the command and the state travel on different topics), seconds.
    pub busy_grace_s: f64,
}

/// PSM joint names as dVRK publishes them.
pub const PSM_JOINTS: [&str; 6] = ["yaw", "pitch", "insertion", "roll", "wrist_pitch", "wrist_yaw"];
/// ECM joint names as dVRK publishes them.
pub const ECM_JOINTS: [&str; 4] = ["yaw", "pitch", "insertion", "roll"];

impl DvrkArmConfig {
    /// A PSM (`"PSM1"`, `"PSM2"`, `"PSM3"`) on domain 0 with a 50 ms staleness bound.
    pub fn psm(arm: impl Into<String>) -> Self {
        Self::new(arm, &PSM_JOINTS)
    }

    /// An ECM (`"ECM"`) on domain 0 with a 50 ms staleness bound.
    pub fn ecm(arm: impl Into<String>) -> Self {
        Self::new(arm, &ECM_JOINTS)
    }

    fn new(arm: impl Into<String>, joints: &[&str]) -> Self {
        Self {
            arm: arm.into(),
            namespace: String::new(),
            joint_names: joints.iter().map(|s| s.to_string()).collect(),
            domain_id: 0,
            max_state_age_s: 0.05,
            busy_grace_s: 0.5,
        }
    }

    /// The ROS topic of `name` for this arm, e.g. `/PSM1/servo_jp`.
    pub fn topic(&self, name: &str) -> String {
        let ns = self.namespace.trim_end_matches('/');
        format!("{ns}/{}/{name}", self.arm)
    }

    /// Refuses names ROS 2 would refuse and bounds that cannot work.
    pub fn validate(&self) -> Result<(), DvrkError> {
        let bad = |field: &str, message: String| {
            Err(DvrkError::Config {
                device: self.arm.clone(),
                field: field.into(),
                message,
            })
        };
        let token_ok = |s: &str| {
            !s.is_empty()
                && !s.starts_with(|c: char| c.is_ascii_digit())
                && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
        };
        if !token_ok(&self.arm) {
            return bad("arm", format!("{:?} is not a ROS name (letters, digits, _)", self.arm));
        }
        let namespace_ok = self.namespace.is_empty()
            || (self.namespace.starts_with('/') && self.namespace.trim_matches('/').split('/').all(token_ok));
        if !namespace_ok {
            return bad(
                "namespace",
                format!("{:?} is not an absolute ROS namespace", self.namespace),
            );
        }
        if self.joint_names.is_empty() {
            return bad("joint_names", "no joints".into());
        }
        if !(self.max_state_age_s.is_finite() && self.max_state_age_s > 0.0) {
            return bad(
                "max_state_age_s",
                format!("{} is not a positive time", self.max_state_age_s),
            );
        }
        if !(self.busy_grace_s.is_finite() && self.busy_grace_s >= 0.0) {
            return bad("busy_grace_s", format!("{} is not a time >= 0", self.busy_grace_s));
        }
        Ok(())
    }
}

/// Newest samples of the state topics, with their local arrival times.
#[derive(Default)]
struct Latest {
    measured_js: Option<(msg::JointState, Instant)>,
    setpoint_js: Option<(msg::JointState, Instant)>,
    operating_state: Option<(msg::OperatingState, Instant)>,
    /// Arrival of the newest `operating_state` saying busy.
    busy_at: Option<Instant>,
    /// Arrival of the newest `operating_state` saying FAULT.
    fault_at: Option<Instant>,
    /// Samples that could not be decoded (the newest reason).
    decode_errors: u64,
    last_decode_error: Option<String>,
}

struct StateReaders {
    measured_js: Reader<msg::JointState>,
    setpoint_js: Reader<msg::JointState>,
    operating_state: Reader<msg::OperatingState>,
}

impl StateReaders {
    fn poll(&mut self, latest: &Mutex<Latest>) {
        let (measured, e1) = drain(&mut self.measured_js);
        let (setpoint, e2) = drain(&mut self.setpoint_js);
        let (states, e3) = drain(&mut self.operating_state);
        if measured.is_empty()
            && setpoint.is_empty()
            && states.is_empty()
            && e1.is_empty()
            && e2.is_empty()
            && e3.is_empty()
        {
            return;
        }
        let now = Instant::now();
        let mut latest = latest.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(m) = measured.into_iter().last() {
            latest.measured_js = Some((m, now));
        }
        if let Some(m) = setpoint.into_iter().last() {
            latest.setpoint_js = Some((m, now));
        }
        for s in states {
            if s.is_busy {
                latest.busy_at = Some(now);
            }
            if s.state == "FAULT" {
                latest.fault_at = Some(now);
            }
            latest.operating_state = Some((s, now));
        }
        for e in e1.into_iter().chain(e2).chain(e3) {
            latest.decode_errors += 1;
            latest.last_decode_error = Some(e);
        }
    }
}

/// A dVRK arm over ROS 2 (CRTK): reads `measured_js`, `setpoint_js`, `operating_state`;
/// sends `servo_jp`, `move_jp`, `state_command`, `hold`.
///
/// Safety rules kept here, on the client side: a zero header stamp is invalid (dVRK's marker);
/// state older than [`DvrkArmConfig::max_state_age_s`] is an error, never an old value; once
/// FAULT is seen, motion is refused until [`Arm::enable`] is called and the arm reports a
/// state other than FAULT afterwards; motion is refused unless the arm says ENABLED and homed.
pub struct DvrkArm {
    config: DvrkArmConfig,
    latest: Arc<Mutex<Latest>>,
    stop: Arc<AtomicBool>,
    poller: Option<JoinHandle<()>>,
    servo_jp: Writer<msg::JointState>,
    move_jp: Writer<msg::JointState>,
    state_command: Writer<StringStamped>,
    hold: Writer<Empty>,
    /// When `enable` was last sent.
    enable_sent_at: Option<Instant>,
    /// Arrival of the FAULT sample that latched the fault; `None` when not latched. Cleared
    /// only by a non-FAULT state that arrived after an `enable` sent after it and after the
    /// newest FAULT.
    fault_latched_at: Option<Instant>,
    /// The newest FAULT arrival already taken into account.
    fault_seen: Option<Instant>,
    /// When `home` or `move_jp` was last sent, until the arm reports busy or the grace ends.
    motion_sent_at: Option<Instant>,
    /// Kept alive as long as the readers and writers.
    _participant: Participant,
}

impl DvrkArm {
    /// Joins the DDS domain and subscribes to the arm's state topics. Returns at once: until
    /// the first samples arrive (DDS discovery takes about a second), reads fail with a
    /// link error saying nothing was received yet.
    pub fn new(config: DvrkArmConfig) -> Result<Self, DvrkError> {
        config.validate()?;
        let participant = Participant::new(&config.arm, config.domain_id)?;
        // Keep-last 1 everywhere: only the newest state matters, and a new command replaces
        // an unsent one instead of queueing behind it.
        let mut readers = StateReaders {
            measured_js: participant.reader(&config.topic("measured_js"), 1)?,
            setpoint_js: participant.reader(&config.topic("setpoint_js"), 1)?,
            operating_state: participant.reader(&config.topic("operating_state"), 1)?,
        };
        let servo_jp = participant.writer(&config.topic("servo_jp"), 1)?;
        let move_jp = participant.writer(&config.topic("move_jp"), 1)?;
        let state_command = participant.writer(&config.topic("state_command"), 1)?;
        let hold = participant.writer(&config.topic("hold"), 1)?;
        let latest = Arc::new(Mutex::new(Latest::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let poller = {
            let latest = latest.clone();
            let stop = stop.clone();
            std::thread::Builder::new()
                .name(format!("dvrk-{}", config.arm))
                .spawn(move || {
                    while !stop.load(Ordering::Relaxed) {
                        readers.poll(&latest);
                        std::thread::sleep(Duration::from_micros(500));
                    }
                })
                .map_err(|e| DvrkError::Link {
                    device: config.arm.clone(),
                    message: format!("cannot start the state thread: {e}"),
                })?
        };
        Ok(Self {
            config,
            latest,
            stop,
            poller: Some(poller),
            servo_jp,
            move_jp,
            state_command,
            hold,
            enable_sent_at: None,
            fault_latched_at: None,
            fault_seen: None,
            motion_sent_at: None,
            _participant: participant,
        })
    }

    pub fn config(&self) -> &DvrkArmConfig {
        &self.config
    }

    /// How many state samples failed to decode, and the newest reason.
    pub fn decode_errors(&self) -> (u64, Option<String>) {
        let latest = self.lock();
        (latest.decode_errors, latest.last_decode_error.clone())
    }

    fn lock(&self) -> MutexGuard<'_, Latest> {
        self.latest.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn link(&self, message: String) -> DeviceError {
        DeviceError::Link {
            device: self.config.arm.clone(),
            message,
        }
    }

    fn joint_state(&self, which: &str, sample: Option<(msg::JointState, Instant)>) -> Result<JointState, DeviceError> {
        let topic = self.config.topic(which);
        let (m, at) = sample.ok_or_else(|| self.link(format!("nothing received on {topic} yet")))?;
        if m.header.stamp.is_zero() {
            return Err(self.link(format!("{topic}: invalid sample (zero header stamp)")));
        }
        let age_s = at.elapsed().as_secs_f64();
        if age_s > self.config.max_state_age_s {
            return Err(self.link(format!(
                "{topic}: stale: newest sample is {age_s:.3} s old (bound {:.3} s)",
                self.config.max_state_age_s
            )));
        }
        let dof = self.dof();
        if m.position.len() != dof || !(m.velocity.is_empty() || m.velocity.len() == dof) {
            return Err(self.link(format!(
                "{topic}: {} positions and {} velocities, expected {dof}",
                m.position.len(),
                m.velocity.len()
            )));
        }
        Ok(JointState {
            stamp_s: m.header.stamp.as_secs_f64(),
            position: m.position,
            velocity: m.velocity,
        })
    }

    fn command(&mut self, verb: &str) -> Result<(), DeviceError> {
        let message = StringStamped {
            header: Header::now(""),
            string: verb.to_string(),
        };
        self.state_command.write(message, None).map_err(|e| {
            self.link(format!(
                "{}: cannot send {verb:?}: {e}",
                self.config.topic("state_command")
            ))
        })
    }

    /// Refuses motion unless the arm is enabled, homed and not (since the last enable) faulted.
    fn check_motion(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
        let names: Vec<&str> = self.config.joint_names.iter().map(String::as_str).collect();
        check_joint_goal(&self.config.arm, &names, self.dof(), goal)?;
        let state = self.operating_state()?;
        if state.state == CrtkState::Fault || self.fault_latched_at.is_some() {
            return Err(DeviceError::Fault {
                device: self.config.arm.clone(),
                reason: "the arm reported FAULT; enable it again (and check why it faulted)".into(),
            });
        }
        if state.state != CrtkState::Enabled {
            return Err(DeviceError::NotEnabled {
                device: self.config.arm.clone(),
                state: state.state,
            });
        }
        if !state.is_homed {
            return Err(DeviceError::NotHomed {
                device: self.config.arm.clone(),
            });
        }
        Ok(())
    }

    /// FAULT is terminal for this client: once seen, motion stays refused until the arm has
    /// been enabled again and has said so.
    fn update_fault_latch(&mut self, state: CrtkState, arrived: Instant, fault_at: Option<Instant>) {
        if fault_at > self.fault_seen {
            self.fault_seen = fault_at;
            if self.fault_latched_at.is_none() {
                self.fault_latched_at = fault_at;
            }
        }
        if let (Some(latched), Some(enabled)) = (self.fault_latched_at, self.enable_sent_at) {
            let recovered = state != CrtkState::Fault
                && enabled > latched
                && arrived > enabled
                && fault_at.is_none_or(|f| arrived > f);
            if recovered {
                self.fault_latched_at = None;
            }
        }
    }

    fn send_goal(&mut self, verb: &str, goal: &[f64]) -> Result<(), DeviceError> {
        self.check_motion(goal)?;
        let message = msg::JointState {
            header: Header::now(""),
            name: self.config.joint_names.clone(),
            position: goal.to_vec(),
            velocity: vec![],
            effort: vec![],
        };
        let writer = if verb == "servo_jp" {
            &self.servo_jp
        } else {
            &self.move_jp
        };
        writer
            .write(message, None)
            .map_err(|e| self.link(format!("{}: cannot send: {e}", self.config.topic(verb))))
    }
}

impl Drop for DvrkArm {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(poller) = self.poller.take() {
            let _ = poller.join();
        }
    }
}

/// A CRTK state string as dVRK sends it.
pub fn parse_crtk_state(state: &str) -> Option<CrtkState> {
    match state {
        "DISABLED" => Some(CrtkState::Disabled),
        "ENABLED" => Some(CrtkState::Enabled),
        "PAUSED" => Some(CrtkState::Paused),
        "FAULT" => Some(CrtkState::Fault),
        _ => None,
    }
}

/// The CRTK state string of a state.
pub fn crtk_state_name(state: CrtkState) -> &'static str {
    match state {
        CrtkState::Disabled => "DISABLED",
        CrtkState::Enabled => "ENABLED",
        CrtkState::Paused => "PAUSED",
        CrtkState::Fault => "FAULT",
    }
}

impl Arm for DvrkArm {
    fn name(&self) -> &str {
        &self.config.arm
    }

    fn dof(&self) -> usize {
        self.config.joint_names.len()
    }

    fn measured_js(&mut self) -> Result<JointState, DeviceError> {
        let sample = self.lock().measured_js.clone();
        self.joint_state("measured_js", sample)
    }

    fn setpoint_js(&mut self) -> Result<JointState, DeviceError> {
        let sample = self.lock().setpoint_js.clone();
        self.joint_state("setpoint_js", sample)
    }

    fn servo_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
        self.send_goal("servo_jp", goal)
    }

    fn move_jp(&mut self, goal: &[f64]) -> Result<(), DeviceError> {
        self.send_goal("move_jp", goal)?;
        self.motion_sent_at = Some(Instant::now());
        Ok(())
    }

    /// The newest `operating_state` (dVRK publishes it on change, so it has no age bound).
    /// Right after `home` or `move_jp` it reads busy until the arm says so itself or
    /// [`DvrkArmConfig::busy_grace_s`] has passed, so `wait_while_busy` cannot return early.
    fn operating_state(&mut self) -> Result<OperatingState, DeviceError> {
        let (sample, busy_at, fault_at) = {
            let latest = self.lock();
            (latest.operating_state.clone(), latest.busy_at, latest.fault_at)
        };
        let topic = self.config.topic("operating_state");
        let (m, arrived) = sample.ok_or_else(|| self.link(format!("nothing received on {topic} yet")))?;
        let state =
            parse_crtk_state(&m.state).ok_or_else(|| self.link(format!("{topic}: unknown state {:?}", m.state)))?;
        self.update_fault_latch(state, arrived, fault_at);
        let mut is_busy = m.is_busy;
        if let Some(sent) = self.motion_sent_at {
            let acknowledged = busy_at.is_some_and(|b| b > sent);
            if acknowledged || sent.elapsed().as_secs_f64() > self.config.busy_grace_s {
                self.motion_sent_at = None;
            } else if state != CrtkState::Fault {
                is_busy = true;
            }
        }
        Ok(OperatingState {
            state,
            is_homed: m.is_homed,
            is_busy,
        })
    }

    fn enable(&mut self) -> Result<(), DeviceError> {
        // Take in any FAULT that arrived before this enable, so the enable can clear it.
        let _ = self.operating_state();
        self.command("enable")?;
        self.enable_sent_at = Some(Instant::now());
        Ok(())
    }

    fn disable(&mut self) -> Result<(), DeviceError> {
        self.motion_sent_at = None;
        self.command("disable")
    }

    fn home(&mut self) -> Result<(), DeviceError> {
        self.command("home")?;
        self.motion_sent_at = Some(Instant::now());
        Ok(())
    }

    fn hold(&mut self) -> Result<(), DeviceError> {
        self.motion_sent_at = None;
        self.hold
            .write(Empty, None)
            .map_err(|e| self.link(format!("{}: cannot send: {e}", self.config.topic("hold"))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topics_follow_crtk_names_and_bad_names_are_refused() {
        let mut config = DvrkArmConfig::psm("PSM2");
        assert_eq!(config.topic("servo_jp"), "/PSM2/servo_jp");
        config.namespace = "/lab2/".into();
        assert_eq!(config.topic("measured_js"), "/lab2/PSM2/measured_js");
        config.validate().unwrap();
        config.namespace = "lab2".into();
        assert!(matches!(config.validate(), Err(DvrkError::Config { field, .. }) if field == "namespace"));
        let mut config = DvrkArmConfig::ecm("ECM");
        assert_eq!(config.joint_names.len(), 4);
        config.arm = "PSM 1".into();
        assert!(matches!(config.validate(), Err(DvrkError::Config { field, .. }) if field == "arm"));
        let mut config = DvrkArmConfig::psm("PSM1");
        config.max_state_age_s = 0.0;
        assert!(matches!(config.validate(), Err(DvrkError::Config { field, .. }) if field == "max_state_age_s"));
    }

    #[test]
    fn crtk_state_strings_round_trip() {
        for state in [
            CrtkState::Disabled,
            CrtkState::Enabled,
            CrtkState::Paused,
            CrtkState::Fault,
        ] {
            assert_eq!(parse_crtk_state(crtk_state_name(state)), Some(state));
        }
        assert_eq!(parse_crtk_state("enabled"), None);
    }
}
