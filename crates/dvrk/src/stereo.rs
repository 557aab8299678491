//! A stereo endoscope as a [`devices::StereoCamera`] from two `sensor_msgs/Image` topics (and,
//! optionally, their `camera_info`), paired by header stamp with a bound on the left/right skew.
//!
//! The two sides travel on independent topics, so a left image and the right image of the same
//! instant arrive separately and in any order; pairing by stamp (never by arrival) keeps a
//! moving scene's disparity honest. Readers are best effort (ROS 2 sensor-data QoS), which
//! matches both best-effort camera drivers and reliable ones.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use devices::{DeviceError, RgbImage, StereoCamera, StereoFrame};

use crate::msg::{self, CameraInfo};
use crate::wire::{drain, sensor_reader_qos, Participant, Reader};
use crate::DvrkError;

/// Images kept per side for pairing: at 60 fps, about 130 ms of video.
const BUFFERED: usize = 8;

/// Where the two images come from and how well they must agree in time.
#[derive(Clone, Debug, PartialEq)]
pub struct DvrkStereoConfig {
    /// Names the camera in errors, e.g. `"endoscope"`.
    pub name: String,
    /// Absolute ROS topics, e.g. `/ecm/left/image_raw`.
    pub left_image: String,
    pub right_image: String,
    /// `camera_info` of each side, kept as the newest; `None`: not subscribed.
    pub left_info: Option<String>,
    pub right_info: Option<String>,
    /// ROS_DOMAIN_ID.
    pub domain_id: u16,
    /// Largest |left stamp - right stamp| of a pair, seconds (a frame period at 60 fps is
    /// 16.7 ms; a hardware-synchronised pair differs by far less).
    pub max_skew_s: f64,
    /// How long `capture` waits for a new pair before failing, seconds.
    pub timeout_s: f64,
}

impl DvrkStereoConfig {
    /// The usual layout under `rig` (e.g. `"/ecm"`): `/ecm/left/image_raw`,
    /// `/ecm/right/image_raw` and `camera_info` beside each; 5 ms skew, 1 s timeout, domain 0.
    pub fn rig(rig: &str) -> Self {
        let rig = rig.trim_end_matches('/');
        Self {
            name: format!("{rig}/stereo"),
            left_image: format!("{rig}/left/image_raw"),
            right_image: format!("{rig}/right/image_raw"),
            left_info: Some(format!("{rig}/left/camera_info")),
            right_info: Some(format!("{rig}/right/camera_info")),
            domain_id: 0,
            max_skew_s: 0.005,
            timeout_s: 1.0,
        }
    }

    /// Refuses topic names ROS 2 would refuse and bounds that cannot work.
    pub fn validate(&self) -> Result<(), DvrkError> {
        let bad = |field: &str, message: String| {
            Err(DvrkError::Config {
                device: self.name.clone(),
                field: field.into(),
                message,
            })
        };
        let topics = [
            ("left_image", Some(&self.left_image)),
            ("right_image", Some(&self.right_image)),
            ("left_info", self.left_info.as_ref()),
            ("right_info", self.right_info.as_ref()),
        ];
        for (field, topic) in topics {
            if let Some(topic) = topic {
                if !is_absolute_topic(topic) {
                    return bad(field, format!("{topic:?} is not an absolute ROS topic name"));
                }
            }
        }
        if self.left_image == self.right_image {
            return bad("right_image", format!("{:?} is also the left topic", self.right_image));
        }
        if !(self.max_skew_s.is_finite() && self.max_skew_s >= 0.0) {
            return bad("max_skew_s", format!("{} is not a time >= 0", self.max_skew_s));
        }
        if !(self.timeout_s.is_finite() && self.timeout_s > 0.0) {
            return bad("timeout_s", format!("{} is not a positive time", self.timeout_s));
        }
        Ok(())
    }
}

/// `/a/b_2/c`: absolute, tokens of letters, digits and `_`, none starting with a digit.
fn is_absolute_topic(topic: &str) -> bool {
    let token_ok = |s: &str| {
        !s.is_empty()
            && !s.starts_with(|c: char| c.is_ascii_digit())
            && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
    };
    topic.starts_with('/') && topic[1..].split('/').all(token_ok)
}

/// Of the left and right stamps (seconds), the pair `(left index, right index)` with the
/// newest left stamp whose skew is at most `max_skew_s`, both stamps newer than `after`; on a
/// tie, the smaller skew. `None` when no such pair exists.
pub fn pair_by_stamp(left: &[f64], right: &[f64], max_skew_s: f64, after: Option<f64>) -> Option<(usize, usize)> {
    let newer = |t: f64| after.is_none_or(|a| t > a);
    let mut best: Option<(usize, usize, f64, f64)> = None;
    for (i, &l) in left.iter().enumerate().filter(|(_, &l)| newer(l)) {
        for (j, &r) in right.iter().enumerate().filter(|(_, &r)| newer(r)) {
            let skew = (l - r).abs();
            if skew > max_skew_s {
                continue;
            }
            let better = match best {
                None => true,
                Some((_, _, bl, bs)) => l > bl || (l == bl && skew < bs),
            };
            if better {
                best = Some((i, j, l, skew));
            }
        }
    }
    best.map(|(i, j, _, _)| (i, j))
}

/// The smallest |left - right| over stamps newer than `after` (for saying how far off the
/// nearest candidate was).
pub fn nearest_skew(left: &[f64], right: &[f64], after: Option<f64>) -> Option<f64> {
    let newer = |t: &&f64| after.is_none_or(|a| **t > a);
    left.iter()
        .filter(newer)
        .flat_map(|l| right.iter().filter(newer).map(move |r| (l - r).abs()))
        .reduce(f64::min)
}

/// A `sensor_msgs/Image` as RGB8. Encodings `rgb8`, `bgr8` (channels swapped) and `mono8`
/// (grey copied to all three) are converted; any other is refused by name. Row padding
/// (`step` beyond `width * channels`) is dropped.
pub fn image_to_rgb(image: &msg::Image) -> Result<RgbImage, DvrkError> {
    let field = |name: &str| format!("sensor_msgs/Image.{name}");
    let bad = |name: &str, reason: String| DvrkError::BadValue {
        field: field(name),
        reason,
    };
    let channels = match image.encoding.as_str() {
        "rgb8" | "bgr8" => 3,
        "mono8" => 1,
        other => {
            return Err(bad(
                "encoding",
                format!("{other:?} is not supported (rgb8, bgr8 and mono8 are)"),
            ))
        }
    };
    let (width, height) = (image.width as usize, image.height as usize);
    if width == 0 || height == 0 {
        return Err(bad("width", format!("empty image ({width} x {height})")));
    }
    let row = width * channels;
    let step = image.step as usize;
    if step < row {
        return Err(bad(
            "step",
            format!(
                "{step} bytes per row, a row of {width} {} pixels needs {row}",
                image.encoding
            ),
        ));
    }
    let needed = step.saturating_mul(height);
    if image.data.len() != needed {
        return Err(bad(
            "data",
            format!("{} bytes, {height} rows of step {step} are {needed}", image.data.len()),
        ));
    }
    let mut rgb = Vec::with_capacity(width * height * 3);
    for line in image.data.chunks_exact(step) {
        let pixels = &line[..row];
        match image.encoding.as_str() {
            "rgb8" => rgb.extend_from_slice(pixels),
            "bgr8" => pixels
                .chunks_exact(3)
                .for_each(|p| rgb.extend_from_slice(&[p[2], p[1], p[0]])),
            _ => pixels.iter().for_each(|&g| rgb.extend_from_slice(&[g, g, g])),
        }
    }
    RgbImage::new(width, height, rgb).map_err(|e| bad("data", e.to_string()))
}

/// What the background thread has received.
#[derive(Default)]
struct Buffers {
    left: VecDeque<msg::Image>,
    right: VecDeque<msg::Image>,
    left_info: Option<CameraInfo>,
    right_info: Option<CameraInfo>,
    /// Valid images received per side (zero-stamped ones are dropped and counted apart).
    received: (u64, u64),
    zero_stamped: u64,
    decode_errors: u64,
    last_decode_error: Option<String>,
}

struct Readers {
    left: Reader<msg::Image>,
    right: Reader<msg::Image>,
    left_info: Option<Reader<CameraInfo>>,
    right_info: Option<Reader<CameraInfo>>,
}

impl Readers {
    fn poll(&mut self, buffers: &Mutex<Buffers>) {
        let (left, e1) = drain(&mut self.left);
        let (right, e2) = drain(&mut self.right);
        let (left_info, e3) = self.left_info.as_mut().map(drain).unwrap_or_default();
        let (right_info, e4) = self.right_info.as_mut().map(drain).unwrap_or_default();
        if left.is_empty()
            && right.is_empty()
            && left_info.is_empty()
            && right_info.is_empty()
            && e1.is_empty()
            && e2.is_empty()
            && e3.is_empty()
            && e4.is_empty()
        {
            return;
        }
        let mut guard = buffers.lock().unwrap_or_else(|p| p.into_inner());
        let b = &mut *guard;
        for (images, side) in [(left, 0), (right, 1)] {
            for image in images {
                if image.header.stamp.is_zero() {
                    b.zero_stamped += 1;
                    continue;
                }
                let (queue, count) = if side == 0 {
                    (&mut b.left, &mut b.received.0)
                } else {
                    (&mut b.right, &mut b.received.1)
                };
                *count += 1;
                queue.push_back(image);
                if queue.len() > BUFFERED {
                    queue.pop_front();
                }
            }
        }
        if let Some(info) = left_info.into_iter().last() {
            b.left_info = Some(info);
        }
        if let Some(info) = right_info.into_iter().last() {
            b.right_info = Some(info);
        }
        for e in e1.into_iter().chain(e2).chain(e3).chain(e4) {
            b.decode_errors += 1;
            b.last_decode_error = Some(e);
        }
    }
}

/// A stereo camera on ROS 2: `capture` returns the newest left/right pair not returned
/// before whose stamps differ by at most [`DvrkStereoConfig::max_skew_s`], waiting up to
/// [`DvrkStereoConfig::timeout_s`] for one. The frame's `stamp_s` is the left image's stamp
/// (the camera's clock). Zero-stamped images are dropped (invalid, as on dVRK's topics).
pub struct DvrkStereoCamera {
    config: DvrkStereoConfig,
    buffers: Arc<Mutex<Buffers>>,
    stop: Arc<AtomicBool>,
    poller: Option<JoinHandle<()>>,
    /// Left stamp of the newest pair returned (or refused as unconvertible).
    last_stamp_s: Option<f64>,
    _participant: Participant,
}

impl DvrkStereoCamera {
    /// Joins the DDS domain and subscribes; returns at once (discovery takes about a second,
    /// the first `capture` waits for it up to its timeout).
    pub fn new(config: DvrkStereoConfig) -> Result<Self, DvrkError> {
        config.validate()?;
        let participant = Participant::new(&config.name, config.domain_id)?;
        let qos = sensor_reader_qos(BUFFERED as i32);
        let info = |topic: &Option<String>| {
            topic
                .as_ref()
                .map(|t| participant.reader_with_qos::<CameraInfo>(t, sensor_reader_qos(1)))
                .transpose()
        };
        let mut readers = Readers {
            left: participant.reader_with_qos(&config.left_image, qos.clone())?,
            right: participant.reader_with_qos(&config.right_image, qos)?,
            left_info: info(&config.left_info)?,
            right_info: info(&config.right_info)?,
        };
        let buffers = Arc::new(Mutex::new(Buffers::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let poller = {
            let buffers = buffers.clone();
            let stop = stop.clone();
            std::thread::Builder::new()
                .name("dvrk-stereo".into())
                .spawn(move || {
                    while !stop.load(Ordering::Relaxed) {
                        readers.poll(&buffers);
                        std::thread::sleep(Duration::from_millis(1));
                    }
                })
                .map_err(|e| DvrkError::Link {
                    device: config.name.clone(),
                    message: format!("cannot start the image thread: {e}"),
                })?
        };
        Ok(Self {
            config,
            buffers,
            stop,
            poller: Some(poller),
            last_stamp_s: None,
            _participant: participant,
        })
    }

    pub fn config(&self) -> &DvrkStereoConfig {
        &self.config
    }

    /// The newest `camera_info` of the left and right side (`None` until one arrived or when
    /// not subscribed).
    pub fn camera_info(&self) -> (Option<CameraInfo>, Option<CameraInfo>) {
        let b = self.lock();
        (b.left_info.clone(), b.right_info.clone())
    }

    /// Valid images received so far, left and right.
    pub fn received(&self) -> (u64, u64) {
        self.lock().received
    }

    /// Stamps of the newest valid image received on each side, seconds.
    pub fn newest_stamps(&self) -> (Option<f64>, Option<f64>) {
        let b = self.lock();
        let newest = |q: &VecDeque<msg::Image>| q.back().map(|m| m.header.stamp.as_secs_f64());
        (newest(&b.left), newest(&b.right))
    }

    /// Images dropped for a zero header stamp, and samples that failed to decode (with the
    /// newest reason).
    pub fn dropped(&self) -> (u64, u64, Option<String>) {
        let b = self.lock();
        (b.zero_stamped, b.decode_errors, b.last_decode_error.clone())
    }

    fn lock(&self) -> MutexGuard<'_, Buffers> {
        self.buffers.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn link(&self, message: String) -> DeviceError {
        DeviceError::Link {
            device: self.config.name.clone(),
            message,
        }
    }

    /// A new pair if one is buffered, or why not (for the timeout's message).
    fn try_pair(&self) -> Result<(msg::Image, msg::Image), String> {
        let b = self.lock();
        let stamps = |q: &VecDeque<msg::Image>| q.iter().map(|m| m.header.stamp.as_secs_f64()).collect::<Vec<_>>();
        let (left, right) = (stamps(&b.left), stamps(&b.right));
        if let Some((i, j)) = pair_by_stamp(&left, &right, self.config.max_skew_s, self.last_stamp_s) {
            return Ok((b.left[i].clone(), b.right[j].clone()));
        }
        let newest = |s: &[f64]| {
            s.last()
                .map(|t| format!("{t:.6} s"))
                .unwrap_or_else(|| "none received".into())
        };
        let nearest = nearest_skew(&left, &right, self.last_stamp_s)
            .map(|s| format!("{:.1} ms", s * 1e3))
            .unwrap_or_else(|| "no new image on one side".into());
        Err(format!(
            "a new pair from {} and {} with skew <= {:.1} ms (newest stamps: left {}, right {}; nearest skew {nearest})",
            self.config.left_image,
            self.config.right_image,
            self.config.max_skew_s * 1e3,
            newest(&left),
            newest(&right),
        ))
    }
}

impl Drop for DvrkStereoCamera {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(poller) = self.poller.take() {
            let _ = poller.join();
        }
    }
}

impl StereoCamera for DvrkStereoCamera {
    fn name(&self) -> &str {
        &self.config.name
    }

    fn capture(&mut self) -> Result<StereoFrame, DeviceError> {
        let start = Instant::now();
        let (left, right) = loop {
            match self.try_pair() {
                Ok(pair) => break pair,
                Err(what) => {
                    let waited_s = start.elapsed().as_secs_f64();
                    if waited_s >= self.config.timeout_s {
                        return Err(DeviceError::Timeout {
                            device: self.config.name.clone(),
                            what,
                            waited_s,
                        });
                    }
                    std::thread::sleep(Duration::from_millis(1));
                }
            }
        };
        let stamp_s = left.header.stamp.as_secs_f64();
        // Consumed even if it cannot be converted: the next capture waits for a new pair.
        self.last_stamp_s = Some(stamp_s);
        let convert =
            |image: &msg::Image, topic: &str| image_to_rgb(image).map_err(|e| self.link(format!("{topic}: {e}")));
        let left_rgb = convert(&left, &self.config.left_image)?;
        let right_rgb = convert(&right, &self.config.right_image)?;
        if (left_rgb.width(), left_rgb.height()) != (right_rgb.width(), right_rgb.height()) {
            return Err(self.link(format!(
                "{} is {} x {} but {} is {} x {}",
                self.config.left_image,
                left_rgb.width(),
                left_rgb.height(),
                self.config.right_image,
                right_rgb.width(),
                right_rgb.height()
            )));
        }
        Ok(StereoFrame {
            stamp_s,
            left: left_rgb,
            right: right_rgb,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::{Header, Time};

    fn image(encoding: &str, width: u32, height: u32, step: u32, data: Vec<u8>) -> msg::Image {
        msg::Image {
            header: Header {
                stamp: Time { sec: 1, nanosec: 0 },
                frame_id: "left".into(),
            },
            height,
            width,
            encoding: encoding.into(),
            is_bigendian: 0,
            step,
            data,
        }
    }

    #[test]
    fn pairing_takes_the_newest_pair_within_the_skew_and_never_one_twice() {
        let left = [0.000, 0.033, 0.066, 0.100];
        let right = [0.001, 0.034, 0.0665, 0.120];
        // The newest left (0.100) has no partner within 5 ms; 0.066 pairs with 0.0665.
        assert_eq!(pair_by_stamp(&left, &right, 0.005, None), Some((2, 2)));
        assert_eq!(pair_by_stamp(&left, &right, 0.005, Some(0.066)), None);
        assert_eq!(pair_by_stamp(&left, &right, 0.005, Some(0.033)), Some((2, 2)));
        assert_eq!(pair_by_stamp(&left, &right, 0.02, Some(0.066)), Some((3, 3)));
        // A tie on the left stamp: the smaller skew wins.
        assert_eq!(pair_by_stamp(&[1.0], &[1.004, 0.999], 0.005, None), Some((0, 1)));
        // Exactly at the bound pairs (max_skew_s 0 pairs only equal stamps).
        assert_eq!(pair_by_stamp(&[1.0], &[1.0], 0.0, None), Some((0, 0)));
        assert_eq!(pair_by_stamp(&[], &right, 0.005, None), None);
        let nearest = nearest_skew(&left, &right, Some(0.066)).unwrap();
        assert!((nearest - 0.020).abs() < 1e-12, "{nearest}");
        assert_eq!(nearest_skew(&left, &[], None), None);
    }

    #[test]
    fn rgb8_bgr8_and_mono8_convert_and_others_are_refused_by_name() {
        // 2 x 2, rows padded to 8 bytes.
        let rgb = image("rgb8", 2, 2, 8, vec![1, 2, 3, 4, 5, 6, 0, 0, 7, 8, 9, 10, 11, 12, 0, 0]);
        let expected = RgbImage::new(2, 2, (1..=12).collect()).unwrap();
        assert_eq!(image_to_rgb(&rgb).unwrap(), expected);
        let bgr = image("bgr8", 2, 2, 6, vec![3, 2, 1, 6, 5, 4, 9, 8, 7, 12, 11, 10]);
        assert_eq!(image_to_rgb(&bgr).unwrap(), expected);
        let mono = image("mono8", 3, 1, 3, vec![10, 20, 30]);
        assert_eq!(
            image_to_rgb(&mono).unwrap(),
            RgbImage::new(3, 1, vec![10, 10, 10, 20, 20, 20, 30, 30, 30]).unwrap()
        );
        let err = image_to_rgb(&image("yuv422", 2, 1, 4, vec![0; 4])).unwrap_err();
        assert_eq!(
            err.to_string(),
            "sensor_msgs/Image.encoding: \"yuv422\" is not supported (rgb8, bgr8 and mono8 are)"
        );
        let err = image_to_rgb(&image("rgb8", 2, 2, 5, vec![0; 10])).unwrap_err();
        assert!(
            err.to_string().starts_with("sensor_msgs/Image.step: 5 bytes per row"),
            "{err}"
        );
        let err = image_to_rgb(&image("mono8", 2, 2, 2, vec![0; 3])).unwrap_err();
        assert_eq!(
            err.to_string(),
            "sensor_msgs/Image.data: 3 bytes, 2 rows of step 2 are 4"
        );
        assert!(image_to_rgb(&image("mono8", 0, 2, 0, vec![])).is_err());
    }

    #[test]
    fn config_refuses_bad_topics_and_bounds() {
        let config = DvrkStereoConfig::rig("/ecm/");
        assert_eq!(config.left_image, "/ecm/left/image_raw");
        assert_eq!(config.right_info.as_deref(), Some("/ecm/right/camera_info"));
        config.validate().unwrap();
        let field_of = |c: DvrkStereoConfig| match c.validate() {
            Err(DvrkError::Config { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        let with = |f: fn(&mut DvrkStereoConfig)| {
            let mut c = config.clone();
            f(&mut c);
            c
        };
        assert_eq!(field_of(with(|c| c.left_image = "ecm/left".into())), "left_image");
        assert_eq!(
            field_of(with(|c| c.right_info = Some("/ecm//info".into()))),
            "right_info"
        );
        assert_eq!(field_of(with(|c| c.right_image = c.left_image.clone())), "right_image");
        assert_eq!(field_of(with(|c| c.max_skew_s = -0.001)), "max_skew_s");
        assert_eq!(field_of(with(|c| c.timeout_s = 0.0)), "timeout_s");
        assert_eq!(field_of(with(|c| c.timeout_s = f64::INFINITY)), "timeout_s");
        with(|c| c.left_info = None).validate().unwrap();
    }
}
