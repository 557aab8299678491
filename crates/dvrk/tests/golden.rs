//! Our hand-written CDR against golden bytes from an independent serializer (rosbags; see
//! `fixtures/make_golden.py`): byte-for-byte encoding, decoding back to the same message, and
//! clear errors (never a panic) on every truncation of every fixture.

use dvrk::msg::*;
use dvrk::DvrkError;

fn golden(name: &str) -> Vec<u8> {
    let path = format!("{}/tests/fixtures/{name}.cdr", env!("CARGO_MANIFEST_DIR"));
    std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"))
}

fn header(sec: i32, nanosec: u32, frame_id: &str) -> Header {
    Header {
        stamp: Time { sec, nanosec },
        frame_id: frame_id.into(),
    }
}

const SEC: i32 = 1766255849;

fn pose() -> Pose {
    Pose {
        position: Point {
            x: 0.01,
            y: -0.025,
            z: -0.1135,
        },
        orientation: Quaternion {
            x: 0.5,
            y: -0.5,
            z: 0.5,
            w: 0.5,
        },
    }
}

/// Checks one message against its fixture: same bytes, decodes back, every truncation fails
/// with an error naming the message.
fn check<M: RosMessage + PartialEq + std::fmt::Debug>(name: &str, message: M) {
    let expected = golden(name);
    let ours = message.to_cdr();
    assert_eq!(ours, expected, "{name}: our bytes differ from rosbags'");
    assert_eq!(M::from_cdr(&expected).unwrap(), message, "{name}: decode");
    for cut in 0..expected.len() {
        let err = M::from_cdr(&expected[..cut]).expect_err(&format!("{name} cut at {cut} decoded"));
        assert!(err.to_string().starts_with(M::FULL_NAME), "{name} cut at {cut}: {err}");
    }
}

#[test]
fn primitives_and_std_msgs_match_rosbags() {
    check(
        "time",
        Time {
            sec: SEC,
            nanosec: 123456789,
        },
    );
    check("header", header(SEC, 5, "PSM1_base"));
    check("bool", Bool { data: true });
    check(
        "string",
        StringMsg {
            data: "PSM1: homed".into(),
        },
    );
    check("empty", Empty);
}

#[test]
fn sensor_msgs_match_rosbags() {
    check(
        "joint_state",
        JointState {
            header: header(SEC, 250000000, ""),
            name: ["yaw", "pitch", "insertion", "roll", "wrist_pitch", "wrist_yaw"]
                .map(String::from)
                .to_vec(),
            position: vec![0.2, -0.3, 0.15, 0.4, 0.3, -0.2],
            velocity: vec![0.0, 0.01, -0.002, 0.0, 0.0, 0.5],
            effort: vec![],
        },
    );
    check(
        "image",
        Image {
            header: header(SEC, 33000000, "ecm_left"),
            height: 2,
            width: 3,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 9,
            data: (0..18).collect(),
        },
    );
    check(
        "camera_info",
        CameraInfo {
            header: header(SEC, 33000000, "ecm_left"),
            height: 1024,
            width: 1280,
            distortion_model: "plumb_bob".into(),
            d: vec![-0.1, 0.02, 0.001, -0.002, 0.0],
            k: [1000.0, 0.0, 640.5, 0.0, 1001.0, 512.25, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [1000.0, 0.0, 640.5, -5.0, 0.0, 1001.0, 512.25, 0.0, 0.0, 0.0, 1.0, 0.0],
            binning_x: 1,
            binning_y: 2,
            roi: RegionOfInterest {
                x_offset: 4,
                y_offset: 8,
                height: 100,
                width: 200,
                do_rectify: true,
            },
        },
    );
}

#[test]
fn geometry_msgs_match_rosbags() {
    check("point", pose().position);
    check("quaternion", pose().orientation);
    check("pose", pose());
    check(
        "pose_stamped",
        PoseStamped {
            header: header(SEC, 7, "PSM1_base"),
            pose: pose(),
        },
    );
}

#[test]
fn crtk_msgs_match_rosbags() {
    check(
        "operating_state",
        OperatingState {
            header: header(SEC, 10000000, ""),
            state: "ENABLED".into(),
            is_homed: true,
            is_busy: false,
        },
    );
    check(
        "string_stamped",
        StringStamped {
            header: header(SEC, 20000000, ""),
            string: "home".into(),
        },
    );
}

#[test]
fn huge_lengths_are_refused_before_allocating_and_name_the_field() {
    let mut bytes = golden("joint_state");
    // The name sequence's count sits after the header: stamp (8) + frame_id "" (4 + 1) -> 16.
    bytes[4 + 16..4 + 20].copy_from_slice(&u32::MAX.to_le_bytes());
    let err = JointState::from_cdr(&bytes).unwrap_err();
    assert!(
        matches!(&err, DvrkError::Length { field, length, .. }
        if field == "sensor_msgs/JointState.name" && *length == u64::from(u32::MAX)),
        "{err}"
    );

    let mut bytes = golden("image");
    let n = bytes.len();
    // The data length is the last u32 before the 18 pixel bytes.
    bytes[n - 22..n - 18].copy_from_slice(&0x7fff_ffffu32.to_le_bytes());
    let err = Image::from_cdr(&bytes).unwrap_err();
    assert!(err.to_string().contains("sensor_msgs/Image.data"), "{err}");
}

#[test]
fn bad_bytes_give_errors_naming_message_and_field() {
    let err = Bool::from_cdr(&[0x00, 0x01, 0x00, 0x00, 0x02]).unwrap_err();
    assert_eq!(err.to_string(), "std_msgs/Bool.data: boolean byte 2 is neither 0 nor 1");

    let err = StringMsg::from_cdr(&[0x00, 0x00, 0x00, 0x00, 1, 0, 0, 0, 0]).unwrap_err();
    assert!(
        matches!(err, DvrkError::Encapsulation { .. }),
        "big-endian is refused: {err}"
    );

    let mut bytes = golden("operating_state");
    let nul = bytes.iter().rposition(|&b| b == b'D').unwrap() + 1; // end of "ENABLED"
    bytes[nul] = b'!';
    let err = OperatingState::from_cdr(&bytes).unwrap_err();
    assert_eq!(
        err.to_string(),
        "crtk_msgs/OperatingState.state: string is not NUL-terminated"
    );

    let mut bytes = golden("header");
    bytes[4 + 12] = 0xff; // first byte of "PSM1_base"
    let err = Header::from_cdr(&bytes).unwrap_err();
    assert!(
        err.to_string()
            .starts_with("std_msgs/Header.frame_id: string is not UTF-8"),
        "{err}"
    );

    let mut long = golden("bool");
    long.extend([0; 4]);
    assert!(matches!(
        Bool::from_cdr(&long),
        Err(DvrkError::TrailingBytes { extra: 4, .. })
    ));
    long.truncate(8);
    assert_eq!(
        Bool::from_cdr(&long).unwrap(),
        Bool { data: true },
        "end padding is accepted"
    );
}

#[test]
fn stamps_convert_and_zero_is_invalid() {
    let t = Time::from_secs_f64(12.25);
    assert_eq!(
        t,
        Time {
            sec: 12,
            nanosec: 250_000_000
        }
    );
    assert_eq!(t.as_secs_f64(), 12.25);
    assert_eq!(
        Time::from_secs_f64(-1.5),
        Time {
            sec: -2,
            nanosec: 500_000_000
        }
    );
    assert!(Time::default().is_zero());
    assert!(!Time::now().is_zero());
    assert!(Time::from_secs_f64(f64::NAN).is_zero());
}

/// Decodes `bytes` as every message type; only checks that nothing panics.
fn decode_all(bytes: &[u8]) -> usize {
    [
        Time::from_cdr(bytes).is_ok(),
        Header::from_cdr(bytes).is_ok(),
        Bool::from_cdr(bytes).is_ok(),
        StringMsg::from_cdr(bytes).is_ok(),
        Empty::from_cdr(bytes).is_ok(),
        JointState::from_cdr(bytes).is_ok(),
        Image::from_cdr(bytes).is_ok(),
        CameraInfo::from_cdr(bytes).is_ok(),
        Point::from_cdr(bytes).is_ok(),
        Quaternion::from_cdr(bytes).is_ok(),
        Pose::from_cdr(bytes).is_ok(),
        PoseStamped::from_cdr(bytes).is_ok(),
        OperatingState::from_cdr(bytes).is_ok(),
        StringStamped::from_cdr(bytes).is_ok(),
    ]
    .iter()
    .filter(|ok| **ok)
    .count()
}

#[test]
fn corrupted_fixtures_never_panic_any_decoder() {
    // A fixed-seed xorshift: the same corruptions on every run.
    let mut state = 0x9e37_79b9_7f4a_7c15_u64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let names = [
        "time",
        "header",
        "bool",
        "string",
        "empty",
        "joint_state",
        "image",
        "camera_info",
        "point",
        "quaternion",
        "pose",
        "pose_stamped",
        "operating_state",
        "string_stamped",
    ];
    let mut decoded = 0;
    let mut tries = 0;
    for name in names {
        let original = golden(name);
        assert!(decode_all(&original) >= 1, "{name} decodes as itself");
        for _ in 0..500 {
            let mut bytes = original.clone();
            for _ in 0..1 + next() % 4 {
                let at = 4 + (next() as usize) % (bytes.len() - 4);
                bytes[at] = next() as u8;
            }
            bytes.truncate(4 + (next() as usize) % (bytes.len() - 3));
            decoded += decode_all(&bytes);
            tries += 14;
        }
    }
    println!("{decoded} of {tries} decodes of corrupted bytes succeeded, none panicked");
}
