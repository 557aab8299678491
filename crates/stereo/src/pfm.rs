//! PFM disparity files in the Middlebury layout (the `imaging` crate's codec): `+inf` where
//! invalid, in memory and in the file.

use crate::disparity::Disparity;
use crate::error::Result;
use std::path::Path;

/// Writes `disp` as a little-endian grey PFM (temp file + rename).
pub fn write_pfm(path: impl AsRef<Path>, disp: &Disparity) -> Result<()> {
    Ok(imaging::write_pfm(path, disp.view())?)
}

/// Reads a grey PFM (either endianness); non-finite values become `+inf` (invalid).
pub fn read_pfm(path: impl AsRef<Path>) -> Result<Disparity> {
    let img = imaging::read_pfm(path)?;
    let (w, h) = img.size();
    Disparity::new(w, h, img.into_data())
}
