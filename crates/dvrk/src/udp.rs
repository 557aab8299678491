//! dVRK without ROS 2: the arm through sawSocketStreamer's UDP JSON datagrams, for labs that
//! run dVRK's console without ROS. Same [`DvrkArm`], same safety rules (heartbeat, invalid
//! samples, FAULT terminal), another link.
//!
//! The streamer sends one JSON object per period, one key per configured read command, e.g.
//! `{"measured_js": {"Name": [...], "Position": [...], "Velocity": [...], "Effort": null,
//! "Timestamp": 19.7, "Valid": true, "AutomaticTimestamp": true}}`, and accepts write commands
//! as `{"servo_jp": {"Goal": [...]}}`, `{"hold": ""}`. The joint-state fields follow dVRK's
//! published examples; the `operating_state` fields (`State` as a string, `IsHomed`,
//! `IsBusy`) and `{"state_command": "enable"}` follow cisst's naming but have NOT been checked
//! against a real streamer: check them on the first real run.

use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::arm::{Command, Commands, Latest};
use crate::msg::{self, Header, Time};
use crate::{DvrkArm, DvrkArmConfig, DvrkError};

/// Where the streamer is and where its datagrams arrive.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct UdpLink {
    /// Our address, the streamer's `"ip"`/`"port"` target, e.g. `0.0.0.0:48054`.
    pub listen: SocketAddr,
    /// The streamer: commands go there, and only datagrams from its IP are read.
    pub streamer: SocketAddr,
}

/// What one datagram carried.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StreamerUpdate {
    pub measured_js: Option<msg::JointState>,
    pub setpoint_js: Option<msg::JointState>,
    pub operating_state: Option<msg::OperatingState>,
}

const DATAGRAM: &str = "sawSocketStreamer datagram";

fn bad(field: &str, reason: impl Into<String>) -> DvrkError {
    DvrkError::BadValue {
        field: format!("{DATAGRAM}.{field}"),
        reason: reason.into(),
    }
}

fn numbers(value: &Value, field: &str) -> Result<Vec<f64>, DvrkError> {
    match value {
        Value::Null => Ok(vec![]),
        Value::Array(items) => items
            .iter()
            .enumerate()
            .map(|(i, v)| {
                v.as_f64()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| bad(&format!("{field}[{i}]"), format!("{v} is not a finite number")))
            })
            .collect(),
        other => Err(bad(field, format!("expected an array of numbers, got {other}"))),
    }
}

/// `Valid` false (or no `Timestamp`) becomes a zero stamp: dVRK's "invalid" on ROS too.
fn stamp(object: &serde_json::Map<String, Value>, key: &str) -> Result<Header, DvrkError> {
    let valid = match object.get("Valid") {
        None => true,
        Some(v) => v
            .as_bool()
            .ok_or_else(|| bad(&format!("{key}.Valid"), format!("{v} is not a bool")))?,
    };
    let t = match object.get("Timestamp") {
        None | Some(Value::Null) => None,
        Some(v) => Some(
            v.as_f64()
                .filter(|t| t.is_finite())
                .ok_or_else(|| bad(&format!("{key}.Timestamp"), format!("{v} is not a time")))?,
        ),
    };
    let stamp = match (valid, t) {
        (true, Some(t)) => Time::from_secs_f64(t),
        _ => Time::default(),
    };
    Ok(Header {
        stamp,
        frame_id: String::new(),
    })
}

fn joint_state(value: &Value, key: &str) -> Result<msg::JointState, DvrkError> {
    let object = value
        .as_object()
        .ok_or_else(|| bad(key, format!("expected an object, got {value}")))?;
    let field = |name: &str| object.get(name).unwrap_or(&Value::Null);
    let name = match field("Name") {
        Value::Null => vec![],
        Value::Array(items) => items
            .iter()
            .map(|v| v.as_str().map(str::to_string))
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| bad(&format!("{key}.Name"), "expected strings"))?,
        other => return Err(bad(&format!("{key}.Name"), format!("expected an array, got {other}"))),
    };
    if field("Position").is_null() {
        return Err(bad(&format!("{key}.Position"), "missing"));
    }
    Ok(msg::JointState {
        header: stamp(object, key)?,
        name,
        position: numbers(field("Position"), &format!("{key}.Position"))?,
        velocity: numbers(field("Velocity"), &format!("{key}.Velocity"))?,
        effort: numbers(field("Effort"), &format!("{key}.Effort"))?,
    })
}

fn operating_state(value: &Value, key: &str) -> Result<msg::OperatingState, DvrkError> {
    let object = value
        .as_object()
        .ok_or_else(|| bad(key, format!("expected an object, got {value}")))?;
    let flag = |name: &str| match object.get(name) {
        Some(Value::Bool(b)) => Ok(*b),
        other => Err(bad(&format!("{key}.{name}"), format!("expected a bool, got {other:?}"))),
    };
    let state = match object.get("State") {
        Some(Value::String(s)) => s.clone(),
        other => {
            return Err(bad(
                &format!("{key}.State"),
                format!("expected DISABLED, ENABLED, PAUSED or FAULT as a string, got {other:?}"),
            ))
        }
    };
    Ok(msg::OperatingState {
        header: stamp(object, key)?,
        state,
        is_homed: flag("IsHomed")?,
        is_busy: flag("IsBusy")?,
    })
}

/// Reads one datagram: keys `measured_js`, `setpoint_js`, `operating_state` are used, others
/// (e.g. `measured_cp`, `jaw/measured_js`) ignored. Never panics on outside bytes.
pub fn parse_streamer_datagram(bytes: &[u8]) -> Result<StreamerUpdate, DvrkError> {
    let value: Value = serde_json::from_slice(bytes).map_err(|e| bad("json", e.to_string()))?;
    let object = value
        .as_object()
        .ok_or_else(|| bad("json", "expected an object of read commands"))?;
    let mut update = StreamerUpdate::default();
    for (key, value) in object {
        match key.as_str() {
            "measured_js" => update.measured_js = Some(joint_state(value, key)?),
            "setpoint_js" => update.setpoint_js = Some(joint_state(value, key)?),
            "operating_state" => update.operating_state = Some(operating_state(value, key)?),
            _ => {}
        }
    }
    Ok(update)
}

/// A command as the streamer's write side takes it: `{"<command>": <argument>}`.
pub fn streamer_command_json(verb: &str, goal: Option<&[f64]>) -> String {
    let (key, argument) = match (verb, goal) {
        ("servo_jp" | "move_jp", Some(goal)) => (verb, json!({ "Goal": goal })),
        ("hold", _) => ("hold", json!("")),
        (state, _) => ("state_command", json!(state)),
    };
    let mut object = serde_json::Map::new();
    object.insert(key.to_string(), argument);
    Value::Object(object).to_string()
}

struct UdpCommands {
    socket: UdpSocket,
    streamer: SocketAddr,
}

impl Commands for UdpCommands {
    fn send(&mut self, command: Command<'_>) -> Result<(), String> {
        let (verb, text) = match &command {
            Command::Goal { verb, goal } => (*verb, streamer_command_json(verb, Some(&goal.position))),
            Command::State(verb) => ("state_command", streamer_command_json(verb, None)),
            Command::Hold => ("hold", streamer_command_json("hold", None)),
        };
        self.socket
            .send_to(text.as_bytes(), self.streamer)
            .map(|_| ())
            .map_err(|e| format!("udp {} {verb}: cannot send: {e}", self.streamer))
    }
}

impl DvrkArm {
    /// The arm through sawSocketStreamer: listens on `link.listen` for the streamer's
    /// datagrams and sends commands to `link.streamer`. `config.namespace` and `domain_id` are
    /// not used; errors name `udp <streamer> <arm>/<command>`.
    pub fn udp(config: DvrkArmConfig, link: UdpLink) -> Result<Self, DvrkError> {
        config.validate()?;
        let link_error = |what: &str, e: std::io::Error| DvrkError::Link {
            device: config.arm.clone(),
            message: format!("udp {what}: {e}"),
        };
        let socket = UdpSocket::bind(link.listen).map_err(|e| link_error(&format!("bind {}", link.listen), e))?;
        socket
            .set_read_timeout(Some(Duration::from_millis(2)))
            .map_err(|e| link_error("read timeout", e))?;
        let reader = socket.try_clone().map_err(|e| link_error("socket", e))?;
        let latest = Arc::new(Mutex::new(Latest::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let poller = {
            let latest = latest.clone();
            let stop = stop.clone();
            std::thread::Builder::new()
                .name(format!("dvrk-udp-{}", config.arm))
                .spawn(move || {
                    let mut buffer = vec![0u8; 65536];
                    while !stop.load(Ordering::Relaxed) {
                        let Ok((n, from)) = reader.recv_from(&mut buffer) else {
                            continue;
                        };
                        let now = Instant::now();
                        let mut latest = latest.lock().unwrap_or_else(|p| p.into_inner());
                        if from.ip() != link.streamer.ip() {
                            let error = format!("datagram from {from}, not the streamer {}: ignored", link.streamer);
                            latest.update(now, vec![], vec![], vec![], vec![error]);
                            continue;
                        }
                        match parse_streamer_datagram(&buffer[..n]) {
                            Ok(u) => latest.update(
                                now,
                                u.measured_js.into_iter().collect(),
                                u.setpoint_js.into_iter().collect(),
                                u.operating_state.into_iter().collect(),
                                vec![],
                            ),
                            Err(e) => latest.update(now, vec![], vec![], vec![], vec![e.to_string()]),
                        }
                    }
                })
                .map_err(|e| link_error("state thread", e))?
        };
        let commands = UdpCommands {
            socket,
            streamer: link.streamer,
        };
        Ok(Self::from_parts(
            config,
            latest,
            stop,
            poller,
            Box::new(commands),
            Some(link.streamer),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn datagrams_parse_with_valid_false_as_a_zero_stamp() {
        let datagram = br#"{"measured_js":{"AutomaticTimestamp":true,"Effort":null,"Name":["yaw","pitch"],
            "Position":[0.1,-0.2],"Timestamp":19.5,"Valid":true,"Velocity":[0.0,0.01]},
            "setpoint_js":{"Position":[0.1,-0.2],"Timestamp":19.5,"Valid":false},
            "operating_state":{"State":"ENABLED","IsHomed":true,"IsBusy":false,"Valid":true,"Timestamp":19.5},
            "measured_cp":{"Position":{}}}"#;
        let update = parse_streamer_datagram(datagram).unwrap();
        let measured = update.measured_js.unwrap();
        assert_eq!(measured.position, vec![0.1, -0.2]);
        assert_eq!(measured.velocity, vec![0.0, 0.01]);
        assert!(measured.effort.is_empty());
        assert_eq!(measured.name, vec!["yaw", "pitch"]);
        assert_eq!(measured.header.stamp, Time::from_secs_f64(19.5));
        assert!(
            update.setpoint_js.unwrap().header.stamp.is_zero(),
            "Valid false is invalid"
        );
        let state = update.operating_state.unwrap();
        assert_eq!(
            (state.state.as_str(), state.is_homed, state.is_busy),
            ("ENABLED", true, false)
        );
    }

    #[test]
    fn bad_datagrams_name_the_field() {
        let err = |bytes: &[u8]| parse_streamer_datagram(bytes).unwrap_err().to_string();
        assert!(err(b"{\"measured_js\": ").starts_with("sawSocketStreamer datagram.json:"));
        assert_eq!(
            err(br#"{"measured_js":{"Position":[0.1,"x"]}}"#),
            "sawSocketStreamer datagram.measured_js.Position[1]: \"x\" is not a finite number"
        );
        assert_eq!(
            err(br#"{"setpoint_js":{"Velocity":[]}}"#),
            "sawSocketStreamer datagram.setpoint_js.Position: missing"
        );
        assert!(err(br#"{"operating_state":{"State":2,"IsHomed":true,"IsBusy":false}}"#)
            .contains("operating_state.State: expected DISABLED, ENABLED, PAUSED or FAULT as a string"));
        assert!(err(br#"{"measured_js":{"Position":[],"Valid":1}}"#).contains("measured_js.Valid"));
        assert!(err(b"[1, 2]").contains("expected an object"));
        assert_eq!(parse_streamer_datagram(b"{}").unwrap(), StreamerUpdate::default());
    }

    #[test]
    fn commands_are_one_key_objects() {
        let servo: Value = serde_json::from_str(&streamer_command_json("servo_jp", Some(&[0.5, -1.0]))).unwrap();
        assert_eq!(servo, json!({"servo_jp": {"Goal": [0.5, -1.0]}}));
        assert_eq!(streamer_command_json("hold", None), r#"{"hold":""}"#);
        assert_eq!(streamer_command_json("enable", None), r#"{"state_command":"enable"}"#);
    }
}
