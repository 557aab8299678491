//! Tip localisation error on the simulated world: fused, vision-only and kinematics-only,
//! median and 95th percentile over N fresh frames.
//!
//! `cargo run -p dissect-control --example tip_error -- --frames 200 --seed 1 [--no-disparity]`
//!
//! `--params '{"disparity_sd_px": 3.0}'`: fusion parameters other than the defaults.
//! `--disparity-rate R --disparity-sd PX --disparity-bias PX --tissue-behind R`: the stand-in
//! tip disparity (defaults 0.6, 0.5, 0, 0.1); SGM on rendered frames
//! (`examples/tip_disparity_probe.rs`) looks more like `1.0 0.15 0.25 0`.
//! `--no-disparity`: no tip disparity at all (the thin hook never matched): the depth is then
//! the kinematics' alone.

#[path = "../tests/support/tip_sim.rs"]
mod tip_sim;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut frames = 200;
    let mut seed = 1;
    let mut no_disparity = false;
    let mut params = control::TipParams::default();
    let mut cfg_edits: Vec<(&str, f64)> = Vec::new();
    let mut args = std::env::args().skip(1);
    while let Some(arg) = args.next() {
        let mut value = |name: &str| -> Result<u64, Box<dyn std::error::Error>> {
            let v = args.next().ok_or(format!("{name} needs a value"))?;
            Ok(v.parse().map_err(|e| format!("{name} = {v}: {e}"))?)
        };
        match arg.as_str() {
            "--frames" => frames = value("--frames")? as usize,
            "--seed" => seed = value("--seed")?,
            "--no-disparity" => no_disparity = true,
            "--disparity-rate" => cfg_edits.push(("rate", next_f64(&mut args, &arg)?)),
            "--disparity-sd" => cfg_edits.push(("sd", next_f64(&mut args, &arg)?)),
            "--disparity-bias" => cfg_edits.push(("bias", next_f64(&mut args, &arg)?)),
            "--tissue-behind" => cfg_edits.push(("behind", next_f64(&mut args, &arg)?)),
            "--params" => {
                let v = args.next().ok_or("--params needs a JSON object")?;
                params = serde_json::from_str(&v).map_err(|e| format!("--params {v}: {e}"))?;
            }
            other => {
                return Err(
                    format!("unknown argument {other} (--frames N --seed S --no-disparity --params JSON --disparity-rate R --disparity-sd PX --disparity-bias PX --tissue-behind R)").into(),
                )
            }
        }
    }
    let mut cfg = tip_sim::SimTipConfig::new(seed, frames);
    if no_disparity {
        cfg.disparity_rate = 0.0;
    }
    for (what, v) in cfg_edits {
        match what {
            "rate" => cfg.disparity_rate = v,
            "sd" => cfg.disparity_sd_px = v,
            "bias" => cfg.disparity_bias_px = v,
            _ => cfg.tissue_behind_rate = v,
        }
    }
    params.validate()?;
    let report = tip_sim::run(&cfg, &params)?;
    println!("seed {seed}, {frames} frames");
    println!("{}", report.lines());
    Ok(())
}

fn next_f64(args: &mut impl Iterator<Item = String>, name: &str) -> Result<f64, Box<dyn std::error::Error>> {
    let v = args.next().ok_or(format!("{name} needs a value"))?;
    Ok(v.parse().map_err(|e| format!("{name} = {v}: {e}"))?)
}
