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
use super::net::{Model, Net, NetConfig};
use super::{CLASS_NAMES, KEYPOINT_NAMES};
use crate::{PerceptionError, Result};

/// The metadata key holding [`ModelInfo`].
pub(crate) const METADATA_KEY: &str = "dissect_model";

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

/// Tensor names in files: the whole-image network's without a prefix, the stage's under
/// `instruments.` (what the files held when the stage was an optional field of the network).
const SAVE_NAMES: [(&str, &str); 2] = [(r"^image\.", ""), (r"^stage\.", "instruments.")];
const LOAD_NAMES: [(&str, &str); 2] = [
    (r"^instruments\.", "stage."),
    (r"^(down|level|context|project|up|head)", "image.$1"),
];

/// The bytes of a model file holding `module` (a [`Model`], or a whole-image [`Net`] alone)
/// and `info`.
fn bytes_of<M: ModuleSnapshot>(module: &M, info: &ModelInfo, names: &[(&str, &str)]) -> Result<Vec<u8>> {
    let json = serde_json::to_string(info).expect("model info serialises");
    let mut store = SafetensorsStore::from_bytes(None).metadata(METADATA_KEY, json);
    for (from, to) in names {
        store = store.with_key_remapping(from, *to);
    }
    module
        .save_into(&mut store)
        .map_err(|e| model_error(Path::new("<memory>"), format!("cannot serialise: {e}")))?;
    let bytes = store
        .get_bytes()
        .map_err(|e| model_error(Path::new("<memory>"), format!("cannot serialise: {e}")))?;
    Ok(canonical_header(bytes))
}

/// The model file's bytes.
pub fn to_bytes(model: &Model, info: &ModelInfo) -> Result<Vec<u8>> {
    let info = ModelInfo {
        instruments: Some(model.stage.config()),
        ..info.clone()
    };
    bytes_of(model, &info, &SAVE_NAMES)
}

/// The bytes of a file holding a whole-image network alone (what training the stage starts
/// from).
pub(crate) fn image_net_to_bytes(net: &Net, info: &ModelInfo) -> Result<Vec<u8>> {
    let info = ModelInfo {
        instruments: None,
        ..info.clone()
    };
    bytes_of(net, &info, &[])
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
pub fn save(path: &Path, model: &Model, info: &ModelInfo) -> Result<()> {
    Ok(imaging::write_atomic(path, &to_bytes(model, info)?)?)
}

/// Writes a whole-image network alone, atomically.
pub fn save_image_net(path: &Path, net: &Net, info: &ModelInfo) -> Result<()> {
    Ok(imaging::write_atomic(path, &image_net_to_bytes(net, info)?)?)
}

/// Reads only the metadata of a safetensors file (its JSON header).
pub(crate) fn read_info(path: &Path, bytes: &[u8]) -> Result<ModelInfo> {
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

/// Builds a module from a model file's bytes; every tensor must be present and of its shape.
fn module_from<M: ModuleSnapshot>(path: &Path, bytes: Vec<u8>, mut module: M, names: &[(&str, &str)]) -> Result<M> {
    let mut store = SafetensorsStore::from_bytes(Some(bytes)).validate(true);
    for (from, to) in names {
        store = store.with_key_remapping(from, *to);
    }
    let applied = module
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
    Ok(module)
}

/// Building a network draws from burn's one global generator: under the lock, so that a model
/// loaded in one thread does not shift a seeded initialisation in another.
fn built<M>(build: impl FnOnce() -> M) -> M {
    let _guard = INIT.lock().unwrap_or_else(|e| e.into_inner());
    build()
}

/// A model from a model file's bytes; the file must have an instrument stage.
pub(crate) fn from_bytes(path: &Path, bytes: Vec<u8>, device: &Device) -> Result<(Model, ModelInfo)> {
    let info = read_info(path, &bytes)?;
    let Some(stage) = &info.instruments else {
        return Err(model_error(
            path,
            "a whole-image network without an instrument stage: train one on it (`dissect vision train --instrument-epochs N`)",
        ));
    };
    let model = built(|| Model {
        image: Net::new(&info.net, device),
        stage: InstrumentNet::new(stage, device),
    });
    let model = module_from(path, bytes, model, &LOAD_NAMES)?;
    Ok((model, info))
}

/// The whole-image network of a model file's bytes (with or without a stage).
pub(crate) fn image_net_from_bytes(path: &Path, bytes: Vec<u8>, device: &Device) -> Result<(Net, ModelInfo)> {
    if read_info(path, &bytes)?.instruments.is_some() {
        return from_bytes(path, bytes, device).map(|(model, info)| (model.image, info));
    }
    let info = read_info(path, &bytes)?;
    let net = module_from(path, bytes, built(|| Net::new(&info.net, device)), &[])?;
    Ok((net, info))
}

fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|source| PerceptionError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads a model file (which must have an instrument stage).
pub fn load(path: &Path, device: &Device) -> Result<(Model, ModelInfo)> {
    from_bytes(path, read(path)?, device)
}

/// Reads the whole-image network of a model file.
pub fn load_image_net(path: &Path, device: &Device) -> Result<(Net, ModelInfo)> {
    image_net_from_bytes(path, read(path)?, device)
}

/// The model built into the crate ([`super::SHIPPED_MODEL`]), on the CPU.
pub fn shipped_model() -> Result<(Model, ModelInfo)> {
    from_bytes(
        Path::new("<built-in model>"),
        super::SHIPPED_MODEL.to_vec(),
        &super::default_device(),
    )
}

/// Burn seeds one global generator; this keeps seeding and initialisation together.
pub(crate) static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
