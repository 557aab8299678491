//! Fits cached in the output folder beside a key file that says what they were fitted from.
//!
//! A cache is used only when its key matches and the data file's bytes are the ones the key
//! vouches for (FNV-1a); anything else is a reason to refit, returned as text for a warning.
//! The old key is removed before a new fit is written, so an interrupted write leaves no key
//! that vouches for the wrong data.

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// Where a cached fit came from.
#[derive(Clone, Debug, PartialEq)]
pub enum CacheSource {
    /// Read from the folder's cache, which matched.
    Cached,
    /// Fitted now; there was no cache.
    Fitted,
    /// Fitted now, replacing a cache that did not match or could not be read (`warning` says why).
    Refitted { warning: String },
}

impl CacheSource {
    /// `cached`, `fitted` or `refitted (why)`, for reports.
    pub fn describe(&self) -> String {
        match self {
            CacheSource::Cached => "cached".into(),
            CacheSource::Fitted => "fitted".into(),
            CacheSource::Refitted { warning } => format!("refitted ({warning})"),
        }
    }
}

/// One cached fit: a data file and its key file in a folder.
#[derive(Clone, Debug)]
pub struct KeyedCache {
    pub data: PathBuf,
    pub key: PathBuf,
    /// The key file's `format`, naming what is cached.
    pub format: &'static str,
    pub version: u32,
}

#[derive(Serialize, Deserialize)]
struct KeyFile<K> {
    format: String,
    version: u32,
    key: K,
    /// FNV-1a of the data file's bytes: a file replaced or edited since is not the one the key
    /// describes.
    data_fnv: String,
}

/// FNV-1a, 64 bits, as hex: a fingerprint of bytes (not a cryptographic hash).
pub fn fnv1a(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01B3);
    }
    format!("{h:016x}")
}

impl KeyedCache {
    pub fn new(dir: &Path, data_file: &str, key_file: &str, format: &'static str, version: u32) -> Self {
        KeyedCache {
            data: dir.join(data_file),
            key: dir.join(key_file),
            format,
            version,
        }
    }

    /// Whether either file is there (a refit then replaces a cache, with a warning).
    pub fn exists(&self) -> bool {
        self.data.exists() || self.key.exists()
    }

    /// The data file's path when the cache holds a fit of `key`, else why not.
    pub fn check<K: Serialize + DeserializeOwned + PartialEq + std::fmt::Debug>(
        &self,
        key: &K,
    ) -> Result<&Path, String> {
        let text = std::fs::read_to_string(&self.key).map_err(|e| format!("{}: {e}", self.key.display()))?;
        let file: KeyFile<K> =
            serde_json::from_str(&text).map_err(|e| format!("{}: not a key file: {e}", self.key.display()))?;
        if file.format != self.format || file.version != self.version {
            return Err(format!(
                "{}: format {:?} version {}, expected {:?} version {}",
                self.key.display(),
                file.format,
                file.version,
                self.format,
                self.version
            ));
        }
        if file.key != *key {
            return Err(format!(
                "{}: fitted from other settings ({:?}; now {:?})",
                self.key.display(),
                file.key,
                key
            ));
        }
        let bytes = std::fs::read(&self.data).map_err(|e| format!("{}: {e}", self.data.display()))?;
        if fnv1a(&bytes) != file.data_fnv {
            return Err(format!("{}: changed since it was fitted", self.data.display()));
        }
        Ok(&self.data)
    }

    /// Removes the old key, lets `write_data` write the data file, then writes the key for it.
    pub fn store<K: Serialize>(
        &self,
        key: &K,
        write_data: impl FnOnce(&Path) -> anyhow::Result<()>,
    ) -> anyhow::Result<()> {
        if let Some(dir) = self.data.parent() {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        if self.key.exists() {
            std::fs::remove_file(&self.key).with_context(|| format!("removing the stale {}", self.key.display()))?;
        }
        write_data(&self.data)?;
        let bytes = std::fs::read(&self.data).with_context(|| format!("reading back {}", self.data.display()))?;
        let file = KeyFile {
            format: self.format.to_string(),
            version: self.version,
            key,
            data_fnv: fnv1a(&bytes),
        };
        imaging::write_atomic(&self.key, serde_json::to_string_pretty(&file)?.as_bytes())
            .with_context(|| format!("writing {}", self.key.display()))
    }
}
