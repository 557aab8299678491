//! Crash-safe file writes: a sibling temp file is written, flushed and renamed over the target,
//! so a reader sees either the old file or the complete new one, never half of one.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{ImageError, Result};

/// Writes `bytes` to `path` atomically, creating the parent folder if needed. On failure the
/// temp file is removed and any earlier file at `path` is left as it was.
///
/// ```
/// let dir = std::env::temp_dir().join(format!("imaging-doc-{}", std::process::id()));
/// let path = dir.join("sub/report.json");
/// imaging::write_atomic(&path, b"{}")?;
/// assert_eq!(std::fs::read(&path).unwrap(), b"{}");
/// # std::fs::remove_dir_all(&dir).unwrap();
/// # Ok::<(), imaging::ImageError>(())
/// ```
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let io_err = |source| ImageError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file_name = path.file_name().ok_or_else(|| {
        io_err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "the path names no file",
        ))
    })?;
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir).map_err(|source| ImageError::Io {
        path: dir.clone(),
        source,
    })?;
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(file_name);
    tmp_name.push(format!(".{}.tmp", std::process::id()));
    let tmp = dir.join(tmp_name);
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(io_err(e));
    }
    Ok(())
}
