//! `dissect energy --port DEV --protocol sitl|safe test|on|off|status`: bench checks of the
//! energy switch (the `energy` crate's `bench` functions; each leaves energy off).

use std::time::Duration;

use anyhow::{bail, Result};
use clap::{Args, Subcommand};
use devices::EnergyMode;

/// Bench checks of the serial energy switch.
#[derive(Args, Debug)]
pub struct EnergyArgs {
    /// Serial port of the switch, e.g. /dev/ttyACM0.
    #[arg(long)]
    port: String,
    /// `safe` (framed, checksummed, firmware watchdog) or `sitl` (the seed authors' single bytes).
    #[arg(long, default_value = "safe")]
    protocol: String,
    /// Baud rate.
    #[arg(long, default_value_t = energy::DEFAULT_BAUD)]
    baud: u32,
    #[command(subcommand)]
    action: EnergyAction,
}

#[derive(Subcommand, Debug)]
enum EnergyAction {
    /// Each mode on and off, checked against what the switch reports (and, with `safe`, the
    /// firmware watchdog switching off when refreshes stop).
    Test,
    /// Holds a mode on, refreshing, then switches off.
    On {
        /// `monopolar` or `bipolar`.
        #[arg(long, default_value = "monopolar")]
        mode: String,
        /// How long to hold it on, seconds (at most 10).
        #[arg(long, default_value_t = 1.0)]
        hold_s: f64,
    },
    /// Switches energy off.
    Off,
    /// Reads the pedal, output and fault state.
    Status,
}

pub fn run(args: EnergyArgs) -> Result<()> {
    let protocol: energy::Protocol = match args.protocol.parse() {
        Ok(p) => p,
        Err(_) => bail!("--protocol: {:?} is not sitl or safe", args.protocol),
    };
    let mut options = energy::SerialOptions::new(args.port, protocol);
    options.baud = args.baud;
    let report = match args.action {
        EnergyAction::Test => energy::bench::test(&options)?,
        EnergyAction::Off => energy::bench::off(&options)?,
        EnergyAction::Status => energy::bench::status(&options)?,
        EnergyAction::On { mode, hold_s } => {
            let mode = match mode.as_str() {
                "monopolar" => EnergyMode::Monopolar,
                "bipolar" => EnergyMode::Bipolar,
                other => bail!("--mode: {other:?} is not monopolar or bipolar"),
            };
            if !(hold_s.is_finite() && hold_s > 0.0 && hold_s <= 10.0) {
                bail!("--hold-s: {hold_s} must be in (0, 10] seconds");
            }
            energy::bench::on(&options, mode, Duration::from_secs_f64(hold_s))?
        }
    };
    println!("{report}");
    Ok(())
}
