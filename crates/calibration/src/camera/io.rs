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
/// Version of the JSON calibration file: 2 holds lengths in metres (`square_m`); version 1
/// held them in board squares of an unnamed unit and is refused (recalibrate).
pub const VERSION: u32 = 2;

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
    calibration: serde_json::Value,
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CameraError> {
    Ok(imaging::write_atomic(path, bytes)?)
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
        if file.version == 1 || file.calibration.get("square_m").is_none() {
            let square = file.calibration.get("square").map_or("none".into(), |v| v.to_string());
            return Err(parse(
                "calibration.square_m",
                format!(
                    "missing: this file (version {}, square = {square}) holds lengths in board squares of \
                     an unnamed unit; recalibrate with the square size in metres",
                    file.version
                ),
            ));
        }
        if file.version != VERSION {
            return Err(parse(
                "version",
                format!("is {}, this build reads {VERSION}", file.version),
            ));
        }
        let c: StereoCalibration =
            serde_json::from_value(file.calibration).map_err(|e| parse("calibration", e.to_string()))?;
        BoardSize::new(c.board.cols, c.board.rows).map_err(|e| parse("calibration.board", e.to_string()))?;
        if !(c.square_m.is_finite() && c.square_m > 0.0) {
            return Err(parse(
                "calibration.square_m",
                format!("{} is not a positive length in metres", c.square_m),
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

/// A camera file as written: the camera matrix, every distortion coefficient the file lists
/// (none when it has no `distortion_coefficients`), and the image size when it gives one.
///
/// This is the one reader of camera YAML files in the crate: [`parse_opencv_yaml`] (the
/// calibration's five-coefficient [`CameraModel`]) and
/// [`crate::aruco::MarkerCamera::from_opencv_yaml`] (up to eight coefficients) are built on it.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraFile {
    pub camera_matrix: Matrix3<f64>,
    /// In OpenCV's order `k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tx ty]]]]`.
    pub distortion: Vec<f64>,
    /// `image_width`/`image_height` when the file has them.
    pub image_size: Option<(u32, u32)>,
}

/// Reads a camera YAML file with [`parse_camera_yaml`].
pub fn read_camera_yaml(path: &Path) -> Result<CameraFile, CameraError> {
    let text = std::fs::read_to_string(path).map_err(|e| CameraError::io(path, e))?;
    parse_camera_yaml(&text, path)
}

/// Parses the text of an OpenCV FileStorage YAML camera file (`%YAML` header, `camera_matrix`
/// and `distortion_coefficients` as `!!opencv-matrix` nodes) or of a ROS `camera_info` YAML
/// file (the same entries as untagged `rows`/`cols`/`data` mappings, no header); `path` names
/// the source in errors. Checks shapes and that every value is a finite number, not what the
/// values mean (see the two camera types for that).
pub fn parse_camera_yaml(text: &str, path: &Path) -> Result<CameraFile, CameraError> {
    let err = |field: &str, message: String| CameraError::Parse {
        path: path.to_path_buf(),
        field: field.into(),
        message,
    };
    let mats = parse_matrices(text, path)?;
    if mats.iter().any(|m| m.tagged) && !text.trim_start().starts_with("%YAML") {
        return Err(err(
            "(file)",
            "has !!opencv-matrix nodes but is not an OpenCV FileStorage YAML file (no %YAML header)".into(),
        ));
    }
    let get = |name: &str| mats.iter().find(|m| m.name == name);
    let k = get("camera_matrix").ok_or_else(|| err("camera_matrix", "missing".into()))?;
    if (k.rows, k.cols) != (3, 3) {
        return Err(err("camera_matrix", format!("is {}x{}, expected 3x3", k.rows, k.cols)));
    }
    let distortion = match get("distortion_coefficients") {
        None => Vec::new(),
        Some(d) if d.rows == 1 || d.cols == 1 => d.data.clone(),
        Some(d) => {
            return Err(err(
                "distortion_coefficients",
                format!("is {}x{}, expected a row or a column", d.rows, d.cols),
            ))
        }
    };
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
    Ok(CameraFile {
        camera_matrix: Matrix3::from_row_slice(&k.data),
        distortion,
        image_size,
    })
}

/// Reads `camera_matrix` and `distortion_coefficients` and, if present,
/// `image_width`/`image_height` from an OpenCV FileStorage YAML file (or ROS camera_info YAML),
/// for the calibration's five-coefficient model.
pub fn read_opencv_yaml(path: &Path) -> Result<OpencvCamera, CameraError> {
    let text = std::fs::read_to_string(path).map_err(|e| CameraError::io(path, e))?;
    parse_opencv_yaml(&text, path)
}

/// [`read_opencv_yaml`] on text; `path` names the source in errors. Needs 4, 5, 8, 12 or 14
/// distortion coefficients, all zero beyond k3 (no distortion entry means none).
pub fn parse_opencv_yaml(text: &str, path: &Path) -> Result<OpencvCamera, CameraError> {
    let err = |field: &str, message: String| CameraError::Parse {
        path: path.to_path_buf(),
        field: field.into(),
        message,
    };
    let file = parse_camera_yaml(text, path)?;
    let n = file.distortion.len();
    if !(n == 0 || n == 4 || n == 5 || n == 8 || n == 12 || n == 14) {
        return Err(err(
            "distortion_coefficients",
            format!("has {n} values, expected 4, 5, 8, 12 or 14"),
        ));
    }
    if file.distortion.iter().skip(5).any(|v| *v != 0.0) {
        return Err(err(
            "distortion_coefficients",
            "rational/thin-prism terms (beyond k3) are not supported".into(),
        ));
    }
    let mut dist = [0.0; 5];
    for (i, v) in file.distortion.iter().take(5).enumerate() {
        dist[i] = *v;
    }
    let km = file.camera_matrix;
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
    Ok(OpencvCamera {
        camera_matrix: km,
        distortion: dist,
        image_size: file.image_size,
    })
}

/// The value of a top-level `key: value` line.
fn scalar_value<'a>(text: &'a str, key: &str) -> Option<&'a str> {
    text.lines().find_map(|l| {
        let rest = l.strip_prefix(key)?.trim_start().strip_prefix(':')?;
        Some(rest.trim())
    })
}

/// A matrix node of a camera file.
struct MatrixNode {
    name: String,
    /// Written as `!!opencv-matrix` (FileStorage) rather than as a plain mapping (ROS).
    tagged: bool,
    rows: usize,
    cols: usize,
    data: Vec<f64>,
}

/// Every top-level `name: !!opencv-matrix` node (with `rows`, `cols`, `data`, and `dt`, which
/// is ignored) and every untagged top-level mapping with `rows`, `cols` and `data` (ROS
/// camera_info YAML). A `data` list may run over several lines.
fn parse_matrices(text: &str, path: &Path) -> Result<Vec<MatrixNode>, CameraError> {
    let bad = |field: &str, message: String| CameraError::Parse {
        path: path.to_path_buf(),
        field: field.to_string(),
        message,
    };
    let indented = |l: &str| l.starts_with(' ') || l.starts_with('\t');
    let mut out = Vec::new();
    let lines: Vec<&str> = text.lines().collect();
    let mut i = 0;
    while i < lines.len() {
        let line = lines[i];
        i += 1;
        let trimmed = line.trim();
        if trimmed.is_empty() || trimmed.starts_with('%') || trimmed.starts_with('#') || trimmed == "---" {
            continue;
        }
        let Some((key, rest)) = trimmed.split_once(':') else {
            continue;
        };
        let tagged = rest.trim() == "!!opencv-matrix";
        if indented(line) || !(tagged || rest.trim().is_empty()) {
            continue;
        }
        let name = key.trim().to_string();
        let (mut rows, mut cols, mut data): (Option<usize>, Option<usize>, Option<Vec<f64>>) = (None, None, None);
        while i < lines.len() && (indented(lines[i]) || lines[i].trim().is_empty()) {
            let l = lines[i].trim();
            i += 1;
            let Some((k, v)) = l.split_once(':') else { continue };
            let v = v.trim();
            let count = |what: &str| -> Result<usize, CameraError> {
                v.parse()
                    .map_err(|_| bad(&format!("{name}.{what}"), format!("{v:?} is not a count")))
            };
            match k.trim() {
                "rows" => rows = Some(count("rows")?),
                "cols" => cols = Some(count("cols")?),
                "data" => {
                    let field = format!("{name}.data");
                    let mut s = v.to_string();
                    while !s.contains(']') && i < lines.len() && indented(lines[i]) {
                        s.push(' ');
                        s.push_str(lines[i].trim());
                        i += 1;
                    }
                    let inner = s
                        .trim()
                        .strip_prefix('[')
                        .ok_or_else(|| bad(&field, "is not a [list]".into()))?;
                    let (inner, _) = inner
                        .split_once(']')
                        .ok_or_else(|| bad(&field, "list is not closed".into()))?;
                    let vals: Vec<f64> = inner
                        .split(',')
                        .map(str::trim)
                        .filter(|t| !t.is_empty())
                        .map(|t| t.parse::<f64>().ok().filter(|x| x.is_finite()))
                        .collect::<Option<_>>()
                        .ok_or_else(|| bad(&field, format!("[{inner}] is not a list of finite numbers")))?;
                    data = Some(vals);
                }
                _ => {}
            }
        }
        if !tagged && (rows.is_none() || cols.is_none() || data.is_none()) {
            continue;
        }
        let rows = rows.ok_or_else(|| bad(&format!("{name}.rows"), "missing".into()))?;
        let cols = cols.ok_or_else(|| bad(&format!("{name}.cols"), "missing".into()))?;
        let data = data.ok_or_else(|| bad(&format!("{name}.data"), "missing".into()))?;
        if data.len() != rows * cols {
            return Err(bad(
                &format!("{name}.data"),
                format!("{} values for {rows}x{cols}", data.len()),
            ));
        }
        out.push(MatrixNode {
            name,
            tagged,
            rows,
            cols,
            data,
        });
    }
    Ok(out)
}
