//! `DvrkArm::udp` against a small fake sawSocketStreamer on 127.0.0.1, inside a loopback-only
//! network namespace (see `common`; UDP to 127.0.0.1 never leaves the machine anyway, the
//! namespace keeps the fixed ports from meeting anything else): state in, commands out, and
//! the same safety rules as on DDS.

use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use devices::{Arm, CrtkState, DeviceError};
use dvrk::udp::UdpLink;
use dvrk::{DvrkArm, DvrkArmConfig};
use serde_json::{json, Value};

mod common;
use common::{assert_only_loopback, run_in_loopback_namespace, wait_for};

#[derive(Default)]
struct Streamer {
    q: Vec<f64>,
    state: &'static str,
    homed: bool,
    valid: bool,
    paused: bool,
    commands: Vec<Value>,
}

/// Streams `state` to `arm` every 5 ms and applies the commands it receives.
fn serve(socket: UdpSocket, arm: SocketAddr, shared: Arc<Mutex<Streamer>>, stop: Arc<AtomicBool>) {
    socket
        .set_read_timeout(Some(Duration::from_millis(5)))
        .expect("timeout");
    let mut buffer = [0u8; 4096];
    let mut t = 10.0;
    while !stop.load(Ordering::Relaxed) {
        if let Ok(n) = socket.recv(&mut buffer) {
            let command: Value = serde_json::from_slice(&buffer[..n]).expect("commands are JSON");
            let mut s = shared.lock().expect("lock");
            match &command {
                c if c["state_command"] == "enable" => s.state = "ENABLED",
                c if c["state_command"] == "home" => s.homed = true,
                c if c["servo_jp"]["Goal"].is_array() => {
                    s.q = serde_json::from_value(c["servo_jp"]["Goal"].clone()).expect("goal")
                }
                _ => {}
            }
            s.commands.push(command);
        }
        t += 0.005;
        let s = shared.lock().expect("lock");
        if s.paused {
            continue;
        }
        let js = json!({"Name": ["yaw", "pitch", "insertion", "roll", "wrist_pitch", "wrist_yaw"],
            "Position": s.q, "Velocity": null, "Effort": null, "Timestamp": t, "Valid": s.valid,
            "AutomaticTimestamp": true});
        let datagram = json!({"measured_js": js, "setpoint_js": js,
            "operating_state": {"State": s.state, "IsHomed": s.homed, "IsBusy": false, "Valid": true, "Timestamp": t},
            "measured_cp": {"Position": {"Rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "Translation": [0, 0, 0]}}});
        socket.send_to(datagram.to_string().as_bytes(), arm).expect("send");
    }
}

#[test]
fn dvrk_arm_over_the_udp_streamer() {
    if run_in_loopback_namespace("dvrk_arm_over_the_udp_streamer").is_some() {
        return;
    }
    assert_only_loopback();
    let streamer_addr: SocketAddr = "127.0.0.1:48054".parse().expect("addr");
    let arm_addr: SocketAddr = "127.0.0.1:48055".parse().expect("addr");
    let shared = Arc::new(Mutex::new(Streamer {
        q: vec![0.3, -0.2, 0.05, 0.1, 0.0, 0.0],
        state: "DISABLED",
        valid: true,
        ..Default::default()
    }));
    let stop = Arc::new(AtomicBool::new(false));
    let server = {
        let socket = UdpSocket::bind(streamer_addr).expect("bind the fake streamer");
        let (shared, stop) = (shared.clone(), stop.clone());
        std::thread::spawn(move || serve(socket, arm_addr, shared, stop))
    };
    let set = |f: &dyn Fn(&mut Streamer)| f(&mut shared.lock().expect("lock"));

    let config = DvrkArmConfig {
        state_timeout_s: 0.5,
        ..DvrkArmConfig::psm("PSM1")
    };
    let link = UdpLink {
        listen: arm_addr,
        streamer: streamer_addr,
    };
    let mut arm = DvrkArm::udp(config, link).expect("udp arm");
    let measured = wait_for("measured_js", 10.0, || arm.measured_js().ok());
    assert_eq!(measured.position, vec![0.3, -0.2, 0.05, 0.1, 0.0, 0.0]);
    assert!(
        measured.stamp_s > 10.0,
        "the streamer's timestamp: {}",
        measured.stamp_s
    );
    assert!(matches!(arm.servo_jp(&[0.0; 6]), Err(DeviceError::NotEnabled { .. })));

    arm.enable().expect("enable");
    arm.home().expect("home");
    wait_for("ENABLED and homed", 10.0, || {
        arm.operating_state()
            .ok()
            .filter(|s| s.state == CrtkState::Enabled && s.is_homed)
    });
    let goal = [0.02, -0.02, 0.01, 0.05, 0.02, -0.02];
    arm.servo_jp(&goal).expect("servo_jp");
    wait_for("measured_js at the goal", 10.0, || {
        arm.measured_js().ok().filter(|js| js.position == goal)
    });
    let sent = shared.lock().expect("lock").commands.clone();
    assert_eq!(
        sent,
        vec![
            json!({"state_command": "enable"}),
            json!({"state_command": "home"}),
            json!({"servo_jp": {"Goal": goal}}),
        ]
    );

    // Dead-man: the streamer stops.
    set(&|s| s.paused = true);
    let err = wait_for("stale measured_js", 10.0, || arm.measured_js().err());
    println!("streamer paused: {err}");
    assert!(
        err.to_string()
            .contains("udp 127.0.0.1:48054 PSM1/measured_js: stale: no valid sample for"),
        "{err}"
    );
    let refused = arm.servo_jp(&goal).expect_err("no servo_jp without a heartbeat");
    assert!(refused.to_string().contains("dead-man"), "{refused}");
    set(&|s| s.paused = false);
    wait_for("fresh again", 10.0, || arm.measured_js().ok());

    // "Valid": false is invalid, like a zero stamp on ROS.
    set(&|s| s.valid = false);
    wait_for("Valid false refused", 10.0, || {
        arm.measured_js()
            .err()
            .filter(|e| e.to_string().contains("zero header stamp"))
    });
    assert!(arm.servo_jp(&goal).is_err());
    set(&|s| s.valid = true);
    wait_for("valid again", 10.0, || arm.measured_js().ok());

    // Garbage from the streamer's address is counted, never used.
    let before = arm.decode_errors().0;
    let stray = UdpSocket::bind("127.0.0.1:0").expect("bind");
    stray.send_to(b"{\"measured_js\": [1,", arm_addr).expect("send");
    let (count, why) = wait_for("the bad datagram counted", 10.0, || {
        Some(arm.decode_errors()).filter(|(n, _)| *n > before)
    });
    println!("{count} bad datagram(s): {why:?}");
    arm.measured_js().expect("still fresh");

    // FAULT during the connection is terminal, even once enabled again.
    set(&|s| s.state = "FAULT");
    wait_for("FAULT", 10.0, || {
        arm.operating_state().ok().filter(|s| s.state == CrtkState::Fault)
    });
    arm.enable().expect("enable");
    wait_for("ENABLED", 10.0, || {
        arm.operating_state().ok().filter(|s| s.state == CrtkState::Enabled)
    });
    let refused = arm.servo_jp(&goal).expect_err("FAULT is terminal");
    assert!(matches!(refused, DeviceError::Fault { .. }), "{refused}");

    stop.store(true, Ordering::Relaxed);
    server.join().expect("streamer thread");
}
