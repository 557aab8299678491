//! Model files: one safetensors file holding the network's tensors (burn's names, e.g.
//! `down1.conv.weight`, batch-norm running statistics included) and, in its `__metadata__`,
//! `dissect_model` = the JSON of [`ModelInfo`] (network shape, class and keypoint names, how it
//! was trained). Any safetensors reader opens it; [`load`] checks that the shape, the class
//! table and every tensor match before a model is used.

use std::path::Path;

use burn::prelude::*;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use serde::{Deserialize, Serialize};

use super::instruments::{InstrumentConfig, InstrumentNet};
use super::net::{Net, NetConfig};
use super::{CLASS_NAMES, KEYPOINT_NAMES};
use crate::{PerceptionError, Result};

/// The metadata key holding [`ModelInfo`].
pub const METADATA_KEY: &str = "dissect_model";

/// What a model file says about itself.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    pub net: NetConfig,
    pub classes: Vec<String>,
    pub keypoints: Vec<String>,
    /// The instrument stage's shape, when the model has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub instruments: Option<InstrumentConfig>,
    /// Free-form training provenance (command, seed, epochs, validation AP).
    #[serde(default)]
    pub training: serde_json::Value,
}

impl ModelInfo {
    /// Info for a network of this crate's class table.
    pub fn new(net: NetConfig, training: serde_json::Value) -> Self {
        Self {
            net,
            classes: CLASS_NAMES.iter().map(|s| s.to_string()).collect(),
            keypoints: KEYPOINT_NAMES.iter().map(|s| s.to_string()).collect(),
            instruments: None,
            training,
        }
    }
}

fn model_error(path: &Path, problem: impl Into<String>) -> PerceptionError {
    PerceptionError::Model {
        path: path.to_path_buf(),
        problem: problem.into(),
    }
}

/// The model file's bytes.
pub fn to_bytes(net: &Net, info: &ModelInfo) -> Result<Vec<u8>> {
    let info = ModelInfo {
        instruments: net.instruments.as_ref().map(InstrumentNet::config),
        ..info.clone()
    };
    let json = serde_json::to_string(&info).expect("model info serialises");
    let mut store = SafetensorsStore::from_bytes(None).metadata(METADATA_KEY, json);
    net.save_into(&mut store)
        .map_err(|e| model_error(Path::new("<memory>"), format!("cannot serialise: {e}")))?;
    let bytes = store
        .get_bytes()
        .map_err(|e| model_error(Path::new("<memory>"), format!("cannot serialise: {e}")))?;
    Ok(canonical_header(bytes))
}

/// The same safetensors file with its JSON header's keys in sorted order. Why: the writer keeps
/// the `__metadata__` entries in a hash map, whose order changes from run to run, and a seeded
/// training run should write the same bytes each time (so that `cmp` or a checksum, not only a
/// tensor-by-tensor comparison, shows a model reproduced). Tensor offsets are relative to the
/// end of the header, so only the header and its length change; it is padded with spaces to a
/// multiple of 8 bytes, as the format allows and burn's writer does.
fn canonical_header(bytes: Vec<u8>) -> Vec<u8> {
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("the writer's length prefix")) as usize;
    let header: std::collections::BTreeMap<String, serde_json::Value> =
        serde_json::from_slice(&bytes[8..8 + n]).expect("the writer's header is a JSON object");
    let sorted: std::collections::BTreeMap<String, serde_json::Value> = header
        .into_iter()
        .map(|(key, value)| match value {
            serde_json::Value::Object(map) => {
                let entries: std::collections::BTreeMap<String, serde_json::Value> = map.into_iter().collect();
                (key, serde_json::to_value(entries).expect("a map of JSON values"))
            }
            other => (key, other),
        })
        .collect();
    let mut text = serde_json::to_vec(&sorted).expect("JSON values serialise");
    text.resize(text.len().next_multiple_of(8), b' ');
    let mut out = Vec::with_capacity(8 + text.len() + bytes.len() - 8 - n);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.extend_from_slice(&bytes[8 + n..]);
    out
}

/// Writes the model atomically (temporary file, then rename).
pub fn save(path: &Path, net: &Net, info: &ModelInfo) -> Result<()> {
    let bytes = to_bytes(net, info)?;
    Ok(imaging::write_atomic(path, &bytes)?)
}

/// Reads only the metadata of a safetensors file (its JSON header).
pub fn read_info(path: &Path, bytes: &[u8]) -> Result<ModelInfo> {
    if bytes.len() < 8 {
        return Err(model_error(path, "too short for a safetensors file"));
    }
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    let header = bytes
        .get(8..8usize.saturating_add(n))
        .ok_or_else(|| model_error(path, format!("header of {n} bytes runs past the end of the file")))?;
    let header: serde_json::Value =
        serde_json::from_slice(header).map_err(|e| model_error(path, format!("header is not JSON: {e}")))?;
    let text = header
        .get("__metadata__")
        .and_then(|m| m.get(METADATA_KEY))
        .and_then(|v| v.as_str())
        .ok_or_else(|| model_error(path, format!("no \"{METADATA_KEY}\" metadata: not a dissect model")))?;
    let info: ModelInfo =
        serde_json::from_str(text).map_err(|e| model_error(path, format!("metadata \"{METADATA_KEY}\": {e}")))?;
    info.net
        .check()
        .map_err(|e| model_error(path, format!("metadata \"{METADATA_KEY}\": net: {e}")))?;
    if let Some(stage) = &info.instruments {
        stage
            .check()
            .map_err(|e| model_error(path, format!("metadata \"{METADATA_KEY}\": instruments: {e}")))?;
    }
    if info.classes != CLASS_NAMES.iter().map(|s| s.to_string()).collect::<Vec<_>>() {
        return Err(model_error(
            path,
            format!("classes {:?} differ from this build's {:?}", info.classes, CLASS_NAMES),
        ));
    }
    if info.keypoints != KEYPOINT_NAMES.iter().map(|s| s.to_string()).collect::<Vec<_>>() {
        return Err(model_error(
            path,
            format!(
                "keypoints {:?} differ from this build's {:?}",
                info.keypoints, KEYPOINT_NAMES
            ),
        ));
    }
    Ok(info)
}

/// Builds a network from a model file's bytes; every tensor must be present and of its shape.
pub fn from_bytes(path: &Path, bytes: Vec<u8>, device: &Device) -> Result<(Net, ModelInfo)> {
    let info = read_info(path, &bytes)?;
    // Building a network draws from burn's one global generator: under the lock, so that a
    // model loaded in one thread does not shift a seeded initialisation in another.
    let mut net = {
        let _guard = super::train::INIT.lock().unwrap_or_else(|e| e.into_inner());
        let mut net = Net::new(&info.net, device);
        net.instruments = info.instruments.as_ref().map(|c| InstrumentNet::new(c, device));
        net
    };
    let mut store = SafetensorsStore::from_bytes(Some(bytes)).validate(true);
    let applied = net
        .load_from(&mut store)
        .map_err(|e| model_error(path, format!("cannot load tensors: {e}")))?;
    if !applied.missing.is_empty() || !applied.errors.is_empty() || !applied.unused.is_empty() {
        return Err(model_error(
            path,
            format!(
                "tensors do not match the network: missing {:?}, unused {:?}, errors {:?}",
                applied.missing.iter().map(|m| &m.0).collect::<Vec<_>>(),
                applied.unused,
                applied.errors.iter().map(|e| e.to_string()).collect::<Vec<_>>()
            ),
        ));
    }
    Ok((net, info))
}

/// Reads a model file.
pub fn load(path: &Path, device: &Device) -> Result<(Net, ModelInfo)> {
    let bytes = std::fs::read(path).map_err(|source| PerceptionError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    from_bytes(path, bytes, device)
}
