//! Parsing of command-line values and input files shared by the subcommands.

use std::path::Path;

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
