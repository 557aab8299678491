//! `DvrkStereoCamera` fed by a small fake camera driver (64 x 48 images, left rgb8 from a
//! reliable writer, right bgr8 from a best-effort one) over real DDS, inside a loopback-only
//! network namespace (see `common`): pairs are matched by stamp, and a pair skewed beyond the
//! bound is never returned.

use std::time::Duration;

use devices::{DeviceError, RgbImage, StereoCamera};
use dvrk::msg::{self, CameraInfo, Header, Time};
use dvrk::wire::{Participant, Writer};
use dvrk::{DvrkStereoCamera, DvrkStereoConfig};

mod common;
use common::{assert_only_loopback, run_in_loopback_namespace, wait_for};

const DOMAIN_ID: u16 = 18;
const W: usize = 64;
const H: usize = 48;

/// A test pattern that differs per frame and per side.
fn pattern(frame: u8, side: u8) -> RgbImage {
    RgbImage::from_fn(W, H, |x, y| [x as u8 * 3, y as u8 * 5, frame.wrapping_mul(16) ^ side])
}

fn to_msg(image: &RgbImage, stamp_s: f64, bgr: bool) -> msg::Image {
    let mut data = Vec::with_capacity(W * H * 3);
    for y in 0..H {
        for x in 0..W {
            let [r, g, b] = image.get(x, y);
            data.extend_from_slice(&if bgr { [b, g, r] } else { [r, g, b] });
        }
    }
    msg::Image {
        header: Header {
            stamp: Time::from_secs_f64(stamp_s),
            frame_id: String::new(),
        },
        height: H as u32,
        width: W as u32,
        encoding: if bgr { "bgr8" } else { "rgb8" }.into(),
        is_bigendian: 0,
        step: (W * 3) as u32,
        data,
    }
}

struct FakeDriver {
    left: Writer<msg::Image>,
    right: Writer<msg::Image>,
    left_info: Writer<CameraInfo>,
    right_info: Writer<CameraInfo>,
}

impl FakeDriver {
    fn publish(&self, frame: u8, left_s: f64, right_s: f64) {
        self.left
            .write(to_msg(&pattern(frame, 0), left_s, false), None)
            .expect("left");
        self.right
            .write(to_msg(&pattern(frame, 1), right_s, true), None)
            .expect("right");
    }

    fn publish_info(&self, fx: f64) {
        for (writer, tx) in [(&self.left_info, 0.0), (&self.right_info, -fx * 0.005)] {
            let info = CameraInfo {
                header: Header::now("camera"),
                height: H as u32,
                width: W as u32,
                distortion_model: "plumb_bob".into(),
                d: vec![0.0; 5],
                k: [fx, 0.0, 32.0, 0.0, fx, 24.0, 0.0, 0.0, 1.0],
                p: [fx, 0.0, 32.0, tx, 0.0, fx, 24.0, 0.0, 0.0, 0.0, 1.0, 0.0],
                ..Default::default()
            };
            writer.write(info, None).expect("camera_info");
        }
    }
}

#[test]
fn stereo_pairs_by_stamp_over_loopback_dds() {
    if run_in_loopback_namespace("stereo_pairs_by_stamp_over_loopback_dds").is_some() {
        return;
    }
    assert_only_loopback();

    let config = DvrkStereoConfig {
        domain_id: DOMAIN_ID,
        timeout_s: 0.3,
        ..DvrkStereoConfig::rig("/ecm")
    };
    let driver_node = Participant::new("fake camera", DOMAIN_ID).expect("participant");
    let best_effort = dvrk::wire::sensor_reader_qos(1);
    let driver = FakeDriver {
        // Left reliable (dVRK-style QoS), right best effort (sensor-data QoS): a best-effort
        // reader must match both.
        left: driver_node.writer(&config.left_image, 1).expect("left writer"),
        right: driver_node
            .writer_with_qos(&config.right_image, best_effort.clone())
            .expect("right writer"),
        left_info: driver_node
            .writer(config.left_info.as_deref().expect("left_info"), 1)
            .expect("left_info writer"),
        right_info: driver_node
            .writer_with_qos(config.right_info.as_deref().expect("right_info"), best_effort)
            .expect("right_info writer"),
    };
    let mut camera = DvrkStereoCamera::new(config.clone()).expect("camera");
    assert_eq!(camera.name(), "/ecm/stereo");

    // Discovery: publish matched pairs until both sides arrive.
    let t0 = 1.8e9;
    let mut frame = 0u8;
    wait_for("the first images on both sides", 30.0, || {
        frame += 1;
        let t = t0 + f64::from(frame) * 0.033;
        driver.publish(frame, t, t);
        driver.publish_info(500.0);
        std::thread::sleep(Duration::from_millis(20));
        let (l, r) = camera.received();
        (l > 0 && r > 0 && camera.camera_info().0.is_some() && camera.camera_info().1.is_some()).then_some(())
    });
    let first = camera.capture().expect("a first pair");
    assert!(first.stamp_s > t0 && first.stamp_s <= t0 + f64::from(frame) * 0.033 + 1e-6);
    let (left_info, right_info) = camera.camera_info();
    assert_eq!(left_info.expect("left camera_info").k[0], 500.0);
    assert!((right_info.expect("right camera_info").p[3] + 2.5).abs() < 1e-12);

    // A matched pair P (right 1 ms late), then a pair Q skewed by 20 ms: Q must not pair.
    let s = t0 + 100.0;
    driver.publish(200, s, s + 0.001);
    std::thread::sleep(Duration::from_millis(5));
    driver.publish(201, s + 0.033, s + 0.053);
    wait_for("Q on both sides", 10.0, || {
        let (l, r) = camera.newest_stamps();
        (l >= Some(s + 0.033 - 1e-6) && r >= Some(s + 0.053 - 1e-6)).then_some(())
    });
    let pair = camera.capture().expect("the matched pair");
    assert!(
        (pair.stamp_s - s).abs() < 1e-6,
        "got {} s, expected P at {s} s",
        pair.stamp_s
    );
    assert_eq!(pair.left, pattern(200, 0));
    assert_eq!(pair.right, pattern(200, 1), "bgr8 converted to RGB");

    // Nothing new within the skew bound: a timeout naming the topics and the skew.
    let err = camera.capture().expect_err("the skewed pair must not be paired");
    println!("{err}");
    let text = err.to_string();
    assert!(matches!(err, DeviceError::Timeout { .. }), "{text}");
    assert!(
        text.contains("/ecm/left/image_raw") && text.contains("/ecm/right/image_raw"),
        "{text}"
    );
    assert!(
        text.contains("skew <= 5.0 ms") && text.contains("nearest skew 20.0 ms"),
        "{text}"
    );
    let (zero, decode_errors, _) = camera.dropped();
    assert_eq!((zero, decode_errors), (0, 0));
}
