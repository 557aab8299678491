//! Calibration files: the stereo calibration as JSON, ROS `camera_info` YAML for each camera,
//! and OpenCV FileStorage YAML camera files (`camera_matrix`, `distortion_coefficients`).
//! Writes go to a temporary file in the target folder, then a rename.

use std::path::{Path, PathBuf};

use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};

use super::chessboard::BoardSize;
use super::model::CameraModel;
use super::stereo::StereoCalibration;
use super::CameraError;

/// Format tag of the JSON calibration file.
pub const FORMAT: &str = "dissect-stereo-calibration";
/// Version of the JSON calibration file.
pub const VERSION: u32 = 1;

#[derive(Serialize)]
struct FileOut<'a> {
    format: String,
    version: u32,
    calibration: &'a StereoCalibration,
}

#[derive(Deserialize)]
struct FileIn {
    format: String,
    version: u32,
    calibration: StereoCalibration,
}

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CameraError> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path
        .file_name()
        .ok_or_else(|| CameraError::bad("path", path.display(), "not a file path"))?;
    let tmp = dir.join(format!(".{}.tmp{}", name.to_string_lossy(), std::process::id()));
    std::fs::write(&tmp, bytes).map_err(|e| CameraError::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        CameraError::io(path, e)
    })
}

impl StereoCalibration {
    /// Saves as JSON (`{"format", "version", "calibration"}`).
    pub fn save_json(&self, path: &Path) -> Result<(), CameraError> {
        let file = FileOut {
            format: FORMAT.into(),
            version: VERSION,
            calibration: self,
        };
        let text = serde_json::to_string_pretty(&file).map_err(|e| CameraError::Parse {
            path: path.to_path_buf(),
            field: "calibration".into(),
            message: e.to_string(),
        })?;
        write_atomic(path, text.as_bytes())
    }

    /// Loads a file written by [`Self::save_json`] and checks its values.
    pub fn load_json(path: &Path) -> Result<Self, CameraError> {
        let text = std::fs::read_to_string(path).map_err(|e| CameraError::io(path, e))?;
        let parse = |field: &str, message: String| CameraError::Parse {
            path: path.to_path_buf(),
            field: field.into(),
            message,
        };
        let file: FileIn = serde_json::from_str(&text).map_err(|e| parse("(file)", e.to_string()))?;
        if file.format != FORMAT {
            return Err(parse("format", format!("is {:?}, expected {FORMAT:?}", file.format)));
        }
        if file.version != VERSION {
            return Err(parse(
                "version",
                format!("is {}, this build reads {VERSION}", file.version),
            ));
        }
        let c = file.calibration;
        BoardSize::new(c.board.cols, c.board.rows).map_err(|e| parse("calibration.board", e.to_string()))?;
        if !(c.square.is_finite() && c.square > 0.0) {
            return Err(parse(
                "calibration.square",
                format!("{} is not a positive length", c.square),
            ));
        }
        c.left
            .validate("left")
            .map_err(|e| parse("calibration.left", e.to_string()))?;
        c.right
            .validate("right")
            .map_err(|e| parse("calibration.right", e.to_string()))?;
        if (c.left.width, c.left.height) != (c.right.width, c.right.height) {
            return Err(parse(
                "calibration.right",
                "image size differs from the left camera's".into(),
            ));
        }
        let r = c.r();
        if !r.iter().all(|v| v.is_finite())
            || (r.transpose() * r - Matrix3::identity()).amax() > 1e-6
            || (r.determinant() - 1.0).abs() > 1e-6
        {
            return Err(parse("calibration.rotation", "not a rotation matrix".into()));
        }
        if !c.t().iter().all(|v| v.is_finite()) || c.t().norm() == 0.0 {
            return Err(parse("calibration.translation", "must be finite and non-zero".into()));
        }
        let rect = &c.rectification;
        let all_finite = rect
            .r1
            .iter()
            .flatten()
            .chain(rect.r2.iter().flatten())
            .chain(rect.p1.iter().flatten())
            .chain(rect.p2.iter().flatten())
            .chain(rect.q.iter().flatten())
            .all(|v| v.is_finite());
        if !all_finite || (rect.width, rect.height) != (c.left.width, c.left.height) {
            return Err(parse(
                "calibration.rectification",
                "non-finite values or wrong image size".into(),
            ));
        }
        Ok(c)
    }

    /// Writes `left.yaml` and `right.yaml` (ROS `camera_info`, plumb_bob) into `dir`, creating
    /// it if needed; returns their paths.
    pub fn write_camera_info(&self, dir: &Path) -> Result<(PathBuf, PathBuf), CameraError> {
        std::fs::create_dir_all(dir).map_err(|e| CameraError::io(dir, e))?;
        let rect = &self.rectification;
        let l = dir.join("left.yaml");
        let r = dir.join("right.yaml");
        write_atomic(&l, camera_info_yaml("left", &self.left, &rect.r1, &rect.p1).as_bytes())?;
        write_atomic(
            &r,
            camera_info_yaml("right", &self.right, &rect.r2, &rect.p2).as_bytes(),
        )?;
        Ok((l, r))
    }
}

fn yaml_list(values: impl IntoIterator<Item = f64>) -> String {
    let v: Vec<String> = values.into_iter().map(|x| format!("{x:.12e}")).collect();
    format!("[{}]", v.join(", "))
}

/// ROS `sensor_msgs/CameraInfo` YAML (as `camera_calibration_parsers` writes it).
pub fn camera_info_yaml(
    name: &str,
    camera: &CameraModel,
    rectification: &[[f64; 3]; 3],
    projection: &[[f64; 4]; 3],
) -> String {
    let k = camera.camera_matrix();
    let kd: Vec<f64> = (0..3).flat_map(|i| (0..3).map(move |j| k[(i, j)])).collect();
    format!(
        "image_width: {}\nimage_height: {}\ncamera_name: {}\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: {}\n\
distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  data: {}\n\
rectification_matrix:\n  rows: 3\n  cols: 3\n  data: {}\nprojection_matrix:\n  rows: 3\n  cols: 4\n  data: {}\n",
        camera.width,
        camera.height,
        name,
        yaml_list(kd),
        yaml_list(camera.distortion),
        yaml_list(rectification.iter().flatten().copied()),
        yaml_list(projection.iter().flatten().copied()),
    )
}

/// A camera read from an OpenCV FileStorage YAML file.
#[derive(Clone, Debug, PartialEq)]
pub struct OpencvCamera {
    pub camera_matrix: Matrix3<f64>,
    /// `[k1, k2, p1, p2, k3]` (4 coefficients read with k3 = 0).
    pub distortion: [f64; 5],
    /// `image_width`/`image_height` when the file has them.
    pub image_size: Option<(u32, u32)>,
}

impl OpencvCamera {
    /// The camera model, with the file's image size or else `fallback_size`.
    pub fn to_model(&self, fallback_size: (u32, u32)) -> CameraModel {
        let (w, h) = self.image_size.unwrap_or(fallback_size);
        let k = &self.camera_matrix;
        CameraModel {
            width: w,
            height: h,
            fx: k[(0, 0)],
            fy: k[(1, 1)],
            cx: k[(0, 2)],
            cy: k[(1, 2)],
            distortion: self.distortion,
        }
    }
}

/// Reads `camera_matrix` and `distortion_coefficients` (`!!opencv-matrix` nodes) and, if
/// present, `image_width`/`image_height` from an OpenCV FileStorage YAML file.
pub fn read_opencv_yaml(path: &Path) -> Result<OpencvCamera, CameraError> {
    let text = std::fs::read_to_string(path).map_err(|e| CameraError::io(path, e))?;
    parse_opencv_yaml(&text, path)
}

/// [`read_opencv_yaml`] on text; `path` names the source in errors.
pub fn parse_opencv_yaml(text: &str, path: &Path) -> Result<OpencvCamera, CameraError> {
    let err = |field: &str, message: String| CameraError::Parse {
        path: path.to_path_buf(),
        field: field.into(),
        message,
    };
    if !text.trim_start().starts_with("%YAML") {
        return Err(err(
            "(file)",
            "not an OpenCV FileStorage YAML file (no %YAML header)".into(),
        ));
    }
    let k = matrix_node(text, "camera_matrix").map_err(|m| err("camera_matrix", m))?;
    if (k.0, k.1) != (3, 3) {
        return Err(err("camera_matrix", format!("is {}x{}, expected 3x3", k.0, k.1)));
    }
    let d = matrix_node(text, "distortion_coefficients").map_err(|m| err("distortion_coefficients", m))?;
    let n = d.2.len();
    if !(n == 4 || n == 5 || n == 8 || n == 12 || n == 14) {
        return Err(err(
            "distortion_coefficients",
            format!("has {n} values, expected 4, 5, 8, 12 or 14"),
        ));
    }
    if d.2.iter().skip(5).any(|v| *v != 0.0) {
        return Err(err(
            "distortion_coefficients",
            "rational/thin-prism terms (beyond k3) are not supported".into(),
        ));
    }
    let mut dist = [0.0; 5];
    for (i, v) in d.2.iter().take(5).enumerate() {
        dist[i] = *v;
    }
    let km = Matrix3::from_row_slice(&k.2);
    let model_check = CameraModel {
        width: 1,
        height: 1,
        fx: km[(0, 0)],
        fy: km[(1, 1)],
        cx: km[(0, 2)],
        cy: km[(1, 2)],
        distortion: dist,
    };
    model_check
        .validate("camera")
        .map_err(|e| err("camera_matrix", e.to_string()))?;
    let scalar = |key: &str| -> Result<Option<u32>, CameraError> {
        match scalar_value(text, key) {
            None => Ok(None),
            Some(v) => v
                .parse::<u32>()
                .map(Some)
                .map_err(|_| err(key, format!("{v:?} is not a positive integer"))),
        }
    };
    let image_size = match (scalar("image_width")?, scalar("image_height")?) {
        (Some(w), Some(h)) if w > 0 && h > 0 => Some((w, h)),
        _ => None,
    };
    Ok(OpencvCamera {
        camera_matrix: km,
        distortion: dist,
        image_size,
    })
}

/// The value of a top-level `key: value` line.
fn scalar_value<'a>(text: &'a str, key: &str) -> Option<&'a str> {
    text.lines().find_map(|l| {
        let rest = l.strip_prefix(key)?.trim_start().strip_prefix(':')?;
        Some(rest.trim())
    })
}

/// Parses a top-level `key: !!opencv-matrix` node into (rows, cols, data).
fn matrix_node(text: &str, key: &str) -> Result<(usize, usize, Vec<f64>), String> {
    let start = text
        .lines()
        .scan(0usize, |off, l| {
            let here = *off;
            *off += l.len() + 1;
            Some((here, l))
        })
        .find(|(_, l)| {
            l.strip_prefix(key)
                .and_then(|r| r.trim_start().strip_prefix(':'))
                .is_some()
        })
        .map(|(o, _)| o)
        .ok_or_else(|| "missing".to_string())?;
    let body = &text[start..];
    let header = body.lines().next().unwrap_or("");
    if !header.contains("!!opencv-matrix") {
        return Err("not an !!opencv-matrix node".into());
    }
    // The node ends at the next top-level key.
    let mut node = String::new();
    for (i, l) in body.lines().enumerate() {
        if i > 0 && !l.is_empty() && !l.starts_with(char::is_whitespace) {
            break;
        }
        node.push_str(l);
        node.push('\n');
    }
    let field = |name: &str| -> Result<usize, String> {
        let pos = node.find(&format!("{name}:")).ok_or_else(|| format!("no {name}"))?;
        let rest = &node[pos + name.len() + 1..];
        let val: String = rest.trim_start().chars().take_while(|c| c.is_ascii_digit()).collect();
        val.parse().map_err(|_| format!("{name} is not an integer"))
    };
    let rows = field("rows")?;
    let cols = field("cols")?;
    let dpos = node.find("data:").ok_or("no data")?;
    let open = node[dpos..].find('[').ok_or("data is not a [list]")? + dpos;
    let close = node[open..].find(']').ok_or("data list is not closed")? + open;
    let data: Result<Vec<f64>, String> = node[open + 1..close]
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<f64>().map_err(|_| format!("{s:?} is not a number")))
        .collect();
    let data = data?;
    if data.len() != rows * cols {
        return Err(format!("has {} values, rows x cols = {}", data.len(), rows * cols));
    }
    if data.iter().any(|v| !v.is_finite()) {
        return Err("values must be finite".into());
    }
    Ok((rows, cols, data))
}
