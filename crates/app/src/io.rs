//! Reading text files with errors that name the file. Writing goes through
//! `imaging::write_atomic` (temp file in the same folder, then rename).

use std::fs;
use std::path::Path;

use anyhow::{Context, Result};

/// Reads a whole text file, naming it in the error.
pub fn read_text(path: &Path) -> Result<String> {
    fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))
}
