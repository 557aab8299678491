//! Parsing of command-line values and input files shared by the subcommands.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use geometry::{Pose, Vector3};
use kinematics::{ArmKind, ModelFile, PoeModel, PsmTool};

/// Parses `a,b,c` into numbers, naming `what` in errors.
pub fn numbers(text: &str, what: &str) -> Result<Vec<f64>> {
    text.split(',')
        .map(|t| {
            let t = t.trim();
            let v: f64 = t.parse().with_context(|| format!("{what}: '{t}' is not a number"))?;
            if !v.is_finite() {
                bail!("{what}: '{t}' is not finite");
            }
            Ok(v)
        })
        .collect()
}

pub fn arm(name: &str) -> Result<ArmKind> {
    ArmKind::parse(name).with_context(|| format!("--arm: '{name}' is not psm or ecm"))
}

pub fn tool(name: &str) -> Result<PsmTool> {
    PsmTool::parse(name).with_context(|| format!("--tool: '{name}' is not lnd, hook or fbf"))
}

pub fn check_noise(noise_mm: f64, noise_deg: f64) -> Result<()> {
    if !(noise_mm.is_finite() && noise_mm >= 0.0) {
        bail!("--noise-mm: {noise_mm} must be a non-negative number");
    }
    if !(noise_deg.is_finite() && noise_deg >= 0.0) {
        bail!("--noise-deg: {noise_deg} must be a non-negative number");
    }
    Ok(())
}

/// The arm model for `--arm/--tool/--model/--tip-offset`: a model file when given (its arm must
/// match), else the nominal dVRK model whose tip frame is the one dVRK reports.
pub fn model(
    arm_name: &str,
    tool_name: Option<&str>,
    model_path: Option<&Path>,
    tip_offset: Option<&str>,
) -> Result<(ArmKind, PoeModel)> {
    let arm_kind = arm(arm_name)?;
    let tool_kind = match tool_name {
        Some(t) if arm_kind == ArmKind::Psm => Some(tool(t)?),
        Some(t) => bail!("--tool {t}: the ECM carries no instrument"),
        None => None,
    };
    let mut m = match model_path {
        Some(path) => {
            let text = app::io::read_text(path)?;
            let (file_arm, _, m) = ModelFile::from_json(&text)
                .and_then(|f| f.to_model())
                .with_context(|| format!("{}", path.display()))?;
            if file_arm != arm_kind {
                bail!(
                    "{}: model is for the {}, not the {}",
                    path.display(),
                    file_arm.name(),
                    arm_kind.name()
                );
            }
            m
        }
        None => arm_kind.nominal(tool_kind).to_poe(),
    };
    if let Some(text) = tip_offset {
        let v = numbers(text, "--tip-offset")?;
        if v.len() != 3 {
            bail!("--tip-offset: expected x,y,z in metres, got {} values", v.len());
        }
        m = m.with_tip_offset(Pose::from_translation(Vector3::new(v[0], v[1], v[2])));
    }
    Ok((arm_kind, m))
}

/// Files matching `pattern` (`*` and `?` in the file name only; a plain path matches itself),
/// sorted by name.
pub fn glob(pattern: &str, what: &str) -> Result<Vec<PathBuf>> {
    let path = Path::new(pattern);
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path
        .file_name()
        .with_context(|| format!("{what}: '{pattern}' has no file name part"))?
        .to_string_lossy()
        .into_owned();
    let mut out: Vec<PathBuf> = std::fs::read_dir(&dir)
        .with_context(|| format!("{what}: cannot list {}", dir.display()))?
        .filter_map(|e| e.ok())
        .filter(|e| wildcard_match(name.as_bytes(), e.file_name().to_string_lossy().as_bytes()))
        .map(|e| e.path())
        .collect();
    out.sort();
    if out.is_empty() {
        bail!("{what}: no file matches '{pattern}'");
    }
    Ok(out)
}

fn wildcard_match(pattern: &[u8], name: &[u8]) -> bool {
    match (pattern.first(), name.first()) {
        (None, None) => true,
        (Some(b'*'), _) => {
            wildcard_match(&pattern[1..], name) || (!name.is_empty() && wildcard_match(pattern, &name[1..]))
        }
        (Some(b'?'), Some(_)) => wildcard_match(&pattern[1..], &name[1..]),
        (Some(p), Some(n)) if p == n => wildcard_match(&pattern[1..], &name[1..]),
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::wildcard_match;

    #[test]
    fn wildcards() {
        assert!(wildcard_match(b"left*.jpg", b"left01.jpg"));
        assert!(wildcard_match(b"left??.jpg", b"left01.jpg"));
        assert!(!wildcard_match(b"left*.jpg", b"right01.jpg"));
        assert!(!wildcard_match(b"left?.jpg", b"left01.jpg"));
        assert!(wildcard_match(b"*", b"anything"));
    }
}
