//! A dVRK-compatible arm node: any [`devices::Arm`] (e.g. the simulator's) served on the same
//! CRTK topics, types and QoS as dVRK, so that [`crate::DvrkArm`] and other ROS 2 tools can be
//! tested against it over real DDS (`dissect sim serve --ros2` builds on it).

use devices::Arm;

use crate::arm::{crtk_state_name, DvrkArmConfig};
use crate::msg::{self, Empty, Header, StringStamped, Time};
use crate::wire::{drain, Participant, Reader, Writer};
use crate::DvrkError;

/// Serves one arm. Call [`FakeArmNode::step`] periodically (dVRK publishes at 100 Hz): it
/// applies the commands that arrived and publishes the arm's state.
pub struct FakeArmNode<A: Arm> {
    arm: A,
    config: DvrkArmConfig,
    measured_js: Writer<msg::JointState>,
    setpoint_js: Writer<msg::JointState>,
    operating_state: Writer<msg::OperatingState>,
    servo_jp: Reader<msg::JointState>,
    move_jp: Reader<msg::JointState>,
    state_command: Reader<StringStamped>,
    hold: Reader<Empty>,
    /// Why commands were refused or failed, newest last (dVRK reports these on `error`).
    errors: Vec<String>,
    /// Publish zero header stamps (dVRK's "invalid"), as dVRK does while its data is not valid.
    stamps_invalid: bool,
    _participant: Participant,
}

impl<A: Arm> FakeArmNode<A> {
    /// Publishes `arm` under `config`'s topics (`config.arm` names the namespace; the arm's
    /// own name is not used for topics).
    pub fn new(arm: A, config: DvrkArmConfig) -> Result<Self, DvrkError> {
        config.validate()?;
        let participant = Participant::new(&config.arm, config.domain_id)?;
        Ok(Self {
            measured_js: participant.writer(&config.topic("measured_js"), 1)?,
            setpoint_js: participant.writer(&config.topic("setpoint_js"), 1)?,
            operating_state: participant.writer(&config.topic("operating_state"), 1)?,
            servo_jp: participant.reader(&config.topic("servo_jp"), 1)?,
            move_jp: participant.reader(&config.topic("move_jp"), 1)?,
            state_command: participant.reader(&config.topic("state_command"), 1)?,
            hold: participant.reader(&config.topic("hold"), 1)?,
            arm,
            config,
            errors: Vec::new(),
            stamps_invalid: false,
            _participant: participant,
        })
    }

    pub fn arm(&self) -> &A {
        &self.arm
    }

    pub fn arm_mut(&mut self) -> &mut A {
        &mut self.arm
    }

    /// From now on, stamp the published state with zero (dVRK's "invalid") or, again, with
    /// the wall clock: for testing clients' handling of invalid data.
    pub fn set_stamps_invalid(&mut self, invalid: bool) {
        self.stamps_invalid = invalid;
    }

    /// Commands refused or failed so far, oldest first.
    pub fn errors(&self) -> &[String] {
        &self.errors
    }

    fn note(&mut self, what: &str, result: Result<(), impl std::fmt::Display>) {
        if let Err(e) = result {
            self.errors.push(format!("{what}: {e}"));
        }
    }

    /// Applies the commands that arrived (state commands in order, then `hold`, then the
    /// newest goal of each kind: topics do not keep their relative order, and a goal sent
    /// right after a hold means "go on from here"), then publishes `measured_js`, `setpoint_js` and
    /// `operating_state`, stamped with the wall clock as dVRK does. A zero stamp would mean
    /// "invalid"; a reading that fails is not published at all.
    pub fn step(&mut self) -> Result<(), DvrkError> {
        let (commands, e1) = drain(&mut self.state_command);
        let (servo, e2) = drain(&mut self.servo_jp);
        let (moves, e3) = drain(&mut self.move_jp);
        let (holds, e4) = drain(&mut self.hold);
        for e in e1.into_iter().chain(e2).chain(e3).chain(e4) {
            self.errors.push(format!("undecodable command: {e}"));
        }
        for command in commands {
            let verb = command.string.as_str();
            let result = match verb {
                "enable" => self.arm.enable(),
                "disable" => self.arm.disable(),
                "home" => self.arm.home(),
                other => {
                    self.errors.push(format!("state_command {other:?} not supported"));
                    continue;
                }
            };
            self.note(verb, result);
        }
        if !holds.is_empty() {
            let result = self.arm.hold();
            self.note("hold", result);
        }
        if let Some(goal) = moves.into_iter().last() {
            let result = self.arm.move_jp(&goal.position);
            self.note("move_jp", result);
        }
        if let Some(goal) = servo.into_iter().last() {
            let result = self.arm.servo_jp(&goal.position);
            self.note("servo_jp", result);
        }
        self.publish()
    }

    fn publish(&mut self) -> Result<(), DvrkError> {
        let link = |topic: String, e: &dyn std::fmt::Display| DvrkError::Link {
            device: self.config.arm.clone(),
            message: format!("{topic}: {e}"),
        };
        let stamp = if self.stamps_invalid {
            Time::default()
        } else {
            Time::now()
        };
        let joint_state = |js: devices::JointState| msg::JointState {
            header: Header {
                stamp,
                frame_id: String::new(),
            },
            name: self.config.joint_names.clone(),
            position: js.position,
            velocity: js.velocity,
            effort: vec![],
        };
        if let Ok(js) = self.arm.measured_js() {
            self.measured_js
                .write(joint_state(js), None)
                .map_err(|e| link(self.config.topic("measured_js"), &e))?;
        }
        if let Ok(js) = self.arm.setpoint_js() {
            self.setpoint_js
                .write(joint_state(js), None)
                .map_err(|e| link(self.config.topic("setpoint_js"), &e))?;
        }
        if let Ok(state) = self.arm.operating_state() {
            let message = msg::OperatingState {
                header: Header {
                    stamp,
                    frame_id: String::new(),
                },
                state: crtk_state_name(state.state).to_string(),
                is_homed: state.is_homed,
                is_busy: state.is_busy,
            };
            self.operating_state
                .write(message, None)
                .map_err(|e| link(self.config.topic("operating_state"), &e))?;
        }
        Ok(())
    }
}
