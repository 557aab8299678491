//! PLY point cloud export (frame C, in the unit of the reconstruction's baseline, which the
//! header names), written to a temp file then renamed.

use crate::error::{Result, StereoError};
use imaging::RgbImage;
use crate::reconstruct::PointImage;
use std::fmt::Write as _;
use std::path::Path;

/// PLY body encoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlyFormat {
    /// Compact and exact (`float` coordinates, `uchar` colours).
    BinaryLittleEndian,
    /// Human-readable.
    Ascii,
}

/// Writes the known points of `points`, coloured from `colours` (the left image) if given.
/// `length_unit` names the unit of the coordinates (that of the baseline the points were
/// triangulated with, e.g. `"m"`, `"mm"`, or `"board squares"`); the header records it as
/// `comment frame C (left rectified camera), unit: <length_unit>`. It must be one line.
pub fn write_ply(
    path: impl AsRef<Path>,
    points: &PointImage,
    colours: Option<&RgbImage>,
    format: PlyFormat,
    length_unit: &str,
) -> Result<()> {
    let path = path.as_ref();
    if length_unit.trim().is_empty() || length_unit.contains(['\n', '\r']) {
        return Err(crate::error::invalid(
            "length_unit",
            format!("{length_unit:?} must be a non-empty single line"),
        ));
    }
    if let Some(c) = colours {
        if c.size() != (points.width(), points.height()) {
            return Err(StereoError::SizeMismatch {
                left: (points.width(), points.height()),
                right: c.size(),
            });
        }
    }
    let w = points.width();
    let known: Vec<(usize, [f32; 3])> = points
        .points()
        .iter()
        .enumerate()
        .filter_map(|(i, p)| p.map(|p| (i, p)))
        .collect();
    let mut header = String::from("ply\n");
    header.push_str(match format {
        PlyFormat::BinaryLittleEndian => "format binary_little_endian 1.0\n",
        PlyFormat::Ascii => "format ascii 1.0\n",
    });
    let _ = writeln!(
        header,
        "comment frame C (left rectified camera), unit: {}",
        length_unit.trim()
    );
    let _ = writeln!(header, "element vertex {}", known.len());
    header.push_str("property float x\nproperty float y\nproperty float z\n");
    if colours.is_some() {
        header.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    header.push_str("end_header\n");
    let mut bytes = header.into_bytes();
    let mut line = String::new();
    for (i, p) in known {
        let rgb = colours.map(|c| c.get(i % w, i / w));
        match format {
            PlyFormat::BinaryLittleEndian => {
                for c in p {
                    bytes.extend_from_slice(&c.to_le_bytes());
                }
                if let Some(rgb) = rgb {
                    bytes.extend_from_slice(&rgb);
                }
            }
            PlyFormat::Ascii => {
                line.clear();
                let _ = write!(line, "{} {} {}", p[0], p[1], p[2]);
                if let Some([r, g, b]) = rgb {
                    let _ = write!(line, " {r} {g} {b}");
                }
                line.push('\n');
                bytes.extend_from_slice(line.as_bytes());
            }
        }
    }
    Ok(imaging::write_atomic(path, &bytes)?)
}
