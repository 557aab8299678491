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
    /// Our heartbeat (dVRK has none): when no valid `measured_js` / `setpoint_js` (non-zero
    /// header stamp) arrived within this many seconds, by local arrival time, the state is
    /// stale: reads fail and motion commands are refused. dVRK publishes at 100 Hz.
    pub state_timeout_s: f64,
    /// After `home` or `move_jp`, how long the arm counts as busy while its `operating_state`
    /// does not yet say so (the command and the state travel on different topics), seconds.
    pub busy_grace_s: f64,
}

/// PSM joint names as dVRK publishes them.
pub const PSM_JOINTS: [&str; 6] = ["yaw", "pitch", "insertion", "roll", "wrist_pitch", "wrist_yaw"];
/// ECM joint names as dVRK publishes them.
pub const ECM_JOINTS: [&str; 4] = ["yaw", "pitch", "insertion", "roll"];

impl DvrkArmConfig {
    /// A PSM (`"PSM1"`, `"PSM2"`, `"PSM3"`) on domain 0 with a 100 ms state timeout.
    pub fn psm(arm: impl Into<String>) -> Self {
        Self::new(arm, &PSM_JOINTS)
    }

    /// An ECM (`"ECM"`) on domain 0 with a 100 ms state timeout.
    pub fn ecm(arm: impl Into<String>) -> Self {
        Self::new(arm, &ECM_JOINTS)
    }

    fn new(arm: impl Into<String>, joints: &[&str]) -> Self {
        Self {
            arm: arm.into(),
            namespace: String::new(),
            joint_names: joints.iter().map(|s| s.to_string()).collect(),
            domain_id: 0,
            state_timeout_s: 0.1,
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
        if !(self.state_timeout_s.is_finite() && self.state_timeout_s > 0.0) {
            return bad(
                "state_timeout_s",
                format!("{} is not a positive time", self.state_timeout_s),
            );
        }
        if !(self.busy_grace_s.is_finite() && self.busy_grace_s >= 0.0) {
            return bad("busy_grace_s", format!("{} is not a time >= 0", self.busy_grace_s));
        }
        Ok(())
    }
}

/// One joint-state topic as our heartbeat sees it: the newest valid sample (non-zero header
/// stamp) with its local arrival time, and whether a zero-stamped sample came after it.
#[derive(Clone, Debug, Default)]
pub(crate) struct Tracked {
    valid: Option<(msg::JointState, Instant)>,
    /// The newest sample had a zero header stamp (dVRK's "invalid").
    newest_invalid: bool,
    /// Zero-stamped samples received so far.
    invalid_count: u64,
}

impl Tracked {
    pub(crate) fn observe(&mut self, m: msg::JointState, at: Instant) {
        if m.header.stamp.is_zero() {
            self.newest_invalid = true;
            self.invalid_count += 1;
        } else {
            self.newest_invalid = false;
            self.valid = Some((m, at));
        }
    }

    /// The newest valid sample if it arrived within `timeout_s` of `now` and no invalid one
    /// came after it; otherwise why not, naming `topic` and the age.
    fn fresh(&self, topic: &str, now: Instant, timeout_s: f64) -> Result<&msg::JointState, String> {
        let Some((m, at)) = &self.valid else {
            return Err(if self.invalid_count > 0 {
                format!(
                    "{topic}: no valid sample yet ({} with a zero header stamp, dVRK's invalid)",
                    self.invalid_count
                )
            } else {
                format!("nothing received on {topic} yet")
            });
        };
        if self.newest_invalid {
            return Err(format!("{topic}: invalid sample (zero header stamp)"));
        }
        let age_s = now.saturating_duration_since(*at).as_secs_f64();
        if age_s > timeout_s {
            return Err(format!(
                "{topic}: stale: no valid sample for {age_s:.3} s (state_timeout_s {timeout_s:.3})"
            ));
        }
        Ok(m)
    }
}

/// FAULT is terminal for a connection: a FAULT that follows any other state seen by this
/// client latches for good. A FAULT already there when the client connects does not latch
/// (the arm can be enabled from it), but it refuses motion like any FAULT.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct FaultLatch {
    seen_other_state: bool,
    latched_at: Option<Instant>,
}

impl FaultLatch {
    pub(crate) fn observe(&mut self, state: &str, at: Instant) {
        if state != "FAULT" {
            self.seen_other_state = true;
        } else if self.seen_other_state && self.latched_at.is_none() {
            self.latched_at = Some(at);
        }
    }
}

/// Newest samples of the state topics, with their local arrival times.
#[derive(Default)]
pub(crate) struct Latest {
    measured_js: Tracked,
    setpoint_js: Tracked,
    operating_state: Option<(msg::OperatingState, Instant)>,
    /// Arrival of the newest `operating_state` saying busy.
    busy_at: Option<Instant>,
    fault: FaultLatch,
    /// Samples that could not be decoded (the newest reason).
    decode_errors: u64,
    last_decode_error: Option<String>,
}

impl Latest {
    /// Takes in what arrived at `now` (from DDS or the UDP streamer).
    pub(crate) fn update(
        &mut self,
        now: Instant,
        measured: Vec<msg::JointState>,
        setpoint: Vec<msg::JointState>,
        states: Vec<msg::OperatingState>,
        errors: Vec<String>,
    ) {
        for m in measured {
            self.measured_js.observe(m, now);
        }
        for m in setpoint {
            self.setpoint_js.observe(m, now);
        }
        for s in states {
            if s.is_busy {
                self.busy_at = Some(now);
            }
            self.fault.observe(&s.state, now);
            self.operating_state = Some((s, now));
        }
        for e in errors {
            self.decode_errors += 1;
            self.last_decode_error = Some(e);
        }
    }
}

/// A command to the arm, as the link sends it.
pub(crate) enum Command<'a> {
    /// `servo_jp` or `move_jp`.
    Goal {
        verb: &'a str,
        goal: msg::JointState,
    },
    /// `state_command`: enable, disable, home.
    State(&'a str),
    Hold,
}

/// Where commands go: DDS writers or the UDP streamer. Errors are complete messages.
pub(crate) trait Commands: Send {
    fn send(&mut self, command: Command<'_>) -> Result<(), String>;
}

/// dVRK's CRTK command topics.
struct DdsCommands {
    config: DvrkArmConfig,
    servo_jp: Writer<msg::JointState>,
    move_jp: Writer<msg::JointState>,
    state_command: Writer<StringStamped>,
    hold: Writer<Empty>,
    /// Kept alive as long as the readers and writers.
    _participant: Participant,
}

impl Commands for DdsCommands {
    fn send(&mut self, command: Command<'_>) -> Result<(), String> {
        let (topic, result) = match command {
            Command::Goal { verb, goal } => {
                let writer = if verb == "servo_jp" {
                    &self.servo_jp
                } else {
                    &self.move_jp
                };
                (verb, writer.write(goal, None).map_err(|e| e.to_string()))
            }
            Command::State(verb) => {
                let message = StringStamped {
                    header: Header::now(""),
                    string: verb.to_string(),
                };
                (
                    "state_command",
                    self.state_command.write(message, None).map_err(|e| e.to_string()),
                )
            }
            Command::Hold => ("hold", self.hold.write(Empty, None).map_err(|e| e.to_string())),
        };
        result.map_err(|e| format!("{}: cannot send: {e}", self.config.topic(topic)))
    }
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
        latest.update(
            now,
            measured,
            setpoint,
            states,
            e1.into_iter().chain(e2).chain(e3).collect(),
        );
    }
}

/// A dVRK arm over ROS 2 (CRTK): reads `measured_js`, `setpoint_js`, `operating_state`;
/// sends `servo_jp`, `move_jp`, `state_command`, `hold`.
///
/// Safety rules kept here, on the client side (dVRK has no watchdog on its clients):
/// - a zero header stamp is invalid (dVRK's marker), never a reading;
/// - heartbeat / dead-man: when no valid `measured_js` arrived within
///   [`DvrkArmConfig::state_timeout_s`], reads fail naming the topic and the age, and
///   `servo_jp` / `move_jp` refuse to send, so a lost link cannot keep a goal stream going;
/// - FAULT is terminal: after a FAULT during this connection, motion stays refused even if
///   the arm is enabled again; a new [`DvrkArm`] (a reconnect) is needed. A FAULT already
///   there when connecting refuses motion too, but can be enabled away;
/// - motion is refused unless the arm says ENABLED and homed.
pub struct DvrkArm {
    config: DvrkArmConfig,
    latest: Arc<Mutex<Latest>>,
    stop: Arc<AtomicBool>,
    poller: Option<JoinHandle<()>>,
    commands: Box<dyn Commands>,
    /// The UDP streamer's address when not on DDS (names errors).
    udp_peer: Option<std::net::SocketAddr>,
    /// When `home` or `move_jp` was last sent, until the arm reports busy or the grace ends.
    motion_sent_at: Option<Instant>,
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
        let commands = DdsCommands {
            config: config.clone(),
            servo_jp: participant.writer(&config.topic("servo_jp"), 1)?,
            move_jp: participant.writer(&config.topic("move_jp"), 1)?,
            state_command: participant.writer(&config.topic("state_command"), 1)?,
            hold: participant.writer(&config.topic("hold"), 1)?,
            _participant: participant,
        };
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
        Ok(Self::from_parts(config, latest, stop, poller, Box::new(commands), None))
    }

    /// An arm whose state thread (`poller`, filling `latest` until `stop`) and command link
    /// are already set up: the DDS and UDP backends share every safety rule.
    pub(crate) fn from_parts(
        config: DvrkArmConfig,
        latest: Arc<Mutex<Latest>>,
        stop: Arc<AtomicBool>,
        poller: JoinHandle<()>,
        commands: Box<dyn Commands>,
        udp_peer: Option<std::net::SocketAddr>,
    ) -> Self {
        Self {
            config,
            latest,
            stop,
            poller: Some(poller),
            commands,
            udp_peer,
            motion_sent_at: None,
        }
    }

    /// Where state `name` comes from, for errors: its ROS topic, or the streamer and command.
    fn source(&self, name: &str) -> String {
        match self.udp_peer {
            None => self.config.topic(name),
            Some(peer) => format!("udp {peer} {}/{name}", self.config.arm),
        }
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

    /// How long ago this connection saw the arm go to FAULT (then motion is refused for
    /// good), `None` if it has not.
    pub fn fault_latched_s(&self) -> Option<f64> {
        self.lock().fault.latched_at.map(|at| at.elapsed().as_secs_f64())
    }

    fn joint_state(&self, which: &str) -> Result<JointState, DeviceError> {
        let topic = self.source(which);
        let m = {
            let latest = self.lock();
            let tracked = if which == "measured_js" {
                &latest.measured_js
            } else {
                &latest.setpoint_js
            };
            tracked
                .fresh(&topic, Instant::now(), self.config.state_timeout_s)
                .cloned()
                .map_err(|message| self.link(message))?
        };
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
        self.commands.send(Command::State(verb)).map_err(|e| self.link(e))
    }

    /// Refuses motion after a FAULT on this connection, without a fresh valid `measured_js`
    /// (the dead-man), or unless the arm is enabled and homed.
    fn check_motion(&mut self, verb: &str, goal: &[f64]) -> Result<(), DeviceError> {
        let names: Vec<&str> = self.config.joint_names.iter().map(String::as_str).collect();
        check_joint_goal(&self.config.arm, &names, self.dof(), goal)?;
        if let Some(ago_s) = self.fault_latched_s() {
            return Err(DeviceError::Fault {
                device: self.config.arm.clone(),
                reason: format!(
                    "{} reported FAULT {ago_s:.1} s ago; FAULT is terminal for this connection: \
                     find the cause, then reconnect (a new DvrkArm) and enable; {verb} refused",
                    self.source("operating_state")
                ),
            });
        }
        let topic = self.source("measured_js");
        self.lock()
            .measured_js
            .fresh(&topic, Instant::now(), self.config.state_timeout_s)
            .map_err(|why| self.link(format!("{verb} refused (dead-man): {why}")))?;
        let state = self.operating_state()?;
        if state.state == CrtkState::Fault {
            return Err(DeviceError::Fault {
                device: self.config.arm.clone(),
                reason: format!("the arm is in FAULT; enable it first; {verb} refused"),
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

    fn send_goal(&mut self, verb: &str, goal: &[f64]) -> Result<(), DeviceError> {
        self.check_motion(verb, goal)?;
        let message = msg::JointState {
            header: Header::now(""),
            name: self.config.joint_names.clone(),
            position: goal.to_vec(),
            velocity: vec![],
            effort: vec![],
        };
        self.commands
            .send(Command::Goal { verb, goal: message })
            .map_err(|e| self.link(e))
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
        self.joint_state("measured_js")
    }

    fn setpoint_js(&mut self) -> Result<JointState, DeviceError> {
        self.joint_state("setpoint_js")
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
        let (sample, busy_at) = {
            let latest = self.lock();
            (latest.operating_state.clone(), latest.busy_at)
        };
        let topic = self.source("operating_state");
        let (m, _arrived) = sample.ok_or_else(|| self.link(format!("nothing received on {topic} yet")))?;
        let state =
            parse_crtk_state(&m.state).ok_or_else(|| self.link(format!("{topic}: unknown state {:?}", m.state)))?;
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
        // Sent even after a FAULT (the arm may need it), but this connection keeps refusing
        // motion: see `check_motion`.
        self.command("enable")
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
        self.commands.send(Command::Hold).map_err(|e| self.link(e))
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
        config.state_timeout_s = 0.0;
        assert!(matches!(config.validate(), Err(DvrkError::Config { field, .. }) if field == "state_timeout_s"));
        config.state_timeout_s = f64::NAN;
        assert!(matches!(config.validate(), Err(DvrkError::Config { field, .. }) if field == "state_timeout_s"));
    }

    fn sample(sec: i32, q: f64) -> msg::JointState {
        msg::JointState {
            header: Header {
                stamp: msg::Time { sec, nanosec: 0 },
                frame_id: String::new(),
            },
            position: vec![q],
            ..Default::default()
        }
    }

    #[test]
    fn heartbeat_goes_stale_after_the_timeout_and_zero_stamps_never_count() {
        let t0 = Instant::now();
        let ms = |n: u64| t0 + Duration::from_millis(n);
        let topic = "/PSM1/measured_js";
        let mut tracked = Tracked::default();
        let err = tracked.fresh(topic, t0, 0.1).unwrap_err();
        assert_eq!(err, "nothing received on /PSM1/measured_js yet");
        // Only zero stamps: never valid.
        tracked.observe(sample(0, 1.0), ms(0));
        let err = tracked.fresh(topic, ms(1), 0.1).unwrap_err();
        assert!(err.contains("no valid sample yet (1 with a zero header stamp"), "{err}");
        tracked.observe(sample(5, 2.0), ms(10));
        assert_eq!(tracked.fresh(topic, ms(110), 0.1).unwrap().position, vec![2.0]);
        // 101 ms after the last valid sample: stale, naming the topic and the age.
        let err = tracked.fresh(topic, ms(111), 0.1).unwrap_err();
        assert_eq!(
            err,
            "/PSM1/measured_js: stale: no valid sample for 0.101 s (state_timeout_s 0.100)"
        );
        // A newer zero-stamped sample hides the older valid one, and does not renew it.
        tracked.observe(sample(6, 3.0), ms(200));
        tracked.observe(sample(0, 4.0), ms(201));
        let err = tracked.fresh(topic, ms(202), 0.1).unwrap_err();
        assert_eq!(err, "/PSM1/measured_js: invalid sample (zero header stamp)");
        tracked.observe(sample(7, 5.0), ms(250));
        assert_eq!(tracked.fresh(topic, ms(300), 0.1).unwrap().position, vec![5.0]);
        assert!(tracked.fresh(topic, ms(351), 0.1).is_err());
        assert_eq!(tracked.invalid_count, 2);
    }

    #[test]
    fn a_fault_during_the_connection_latches_for_good() {
        let t0 = Instant::now();
        let mut latch = FaultLatch::default();
        // A FAULT already there on connecting can be enabled away.
        latch.observe("FAULT", t0);
        assert_eq!(latch.latched_at, None);
        latch.observe("ENABLED", t0 + Duration::from_millis(1));
        let fault_at = t0 + Duration::from_millis(2);
        latch.observe("FAULT", fault_at);
        assert_eq!(latch.latched_at, Some(fault_at));
        latch.observe("ENABLED", t0 + Duration::from_millis(3));
        latch.observe("FAULT", t0 + Duration::from_millis(4));
        assert_eq!(latch.latched_at, Some(fault_at), "stays latched at the first FAULT");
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
