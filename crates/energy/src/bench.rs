//! Bench checks behind `dissect energy --port DEV --protocol sitl|safe test|on|off|status`: one
//! function per action, each opening the port (which starts a session: energy off), doing its
//! steps and leaving energy off.

use std::time::{Duration, Instant};

use devices::{DeviceError, EnergyMode, EnergySwitch};

use crate::{Protocol, SerialEnergySwitch, SerialOptions, SwitchStatus};

/// One step of a bench check and the status read after it.
#[derive(Clone, Debug, PartialEq)]
pub struct BenchStep {
    pub what: String,
    pub status: SwitchStatus,
}

/// What a bench check did, step by step, for the CLI to print.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BenchReport {
    pub steps: Vec<BenchStep>,
}

impl std::fmt::Display for BenchStep {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = &self.status;
        let output = match s.output {
            Some(mode) => format!("{mode:?}"),
            None => "off".into(),
        };
        let source = if s.output_reported { "reported" } else { "last command" };
        write!(
            f,
            "{}: output {output} ({source}), pedal {}",
            self.what,
            if s.pedal_pressed { "pressed" } else { "released" }
        )?;
        if let Some(ms) = s.watchdog_ms {
            write!(f, ", watchdog {ms} ms")?;
        }
        if let Some(fault) = &s.fault {
            write!(f, ", fault: {fault}")?;
        }
        Ok(())
    }
}

impl std::fmt::Display for BenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for step in &self.steps {
            writeln!(f, "{step}")?;
        }
        Ok(())
    }
}

impl BenchReport {
    fn record(
        &mut self,
        switch: &mut SerialEnergySwitch,
        what: impl Into<String>,
    ) -> Result<SwitchStatus, DeviceError> {
        let status = switch.status()?;
        self.steps.push(BenchStep {
            what: what.into(),
            status: status.clone(),
        });
        Ok(status)
    }
}

/// `status`: the pedal, the output and any fault.
pub fn status(options: &SerialOptions) -> Result<BenchReport, DeviceError> {
    let mut switch = SerialEnergySwitch::open(options.clone())?;
    let mut report = BenchReport::default();
    report.record(&mut switch, "status")?;
    Ok(report)
}

/// `off`: energy off, confirmed by a status read.
pub fn off(options: &SerialOptions) -> Result<BenchReport, DeviceError> {
    let mut switch = SerialEnergySwitch::open(options.clone())?;
    switch.set(None)?;
    let mut report = BenchReport::default();
    report.record(&mut switch, "off")?;
    Ok(report)
}

/// `on`: `mode` on for `hold`, refreshed every quarter watchdog, then off again (so a bench
/// check never leaves energy on, whatever the protocol).
pub fn on(options: &SerialOptions, mode: EnergyMode, hold: Duration) -> Result<BenchReport, DeviceError> {
    let mut switch = SerialEnergySwitch::open(options.clone())?;
    let mut report = BenchReport::default();
    hold_on(&mut switch, &mut report, mode, hold)?;
    switch.set(None)?;
    report.record(&mut switch, "off")?;
    Ok(report)
}

fn hold_on(
    switch: &mut SerialEnergySwitch,
    report: &mut BenchReport,
    mode: EnergyMode,
    hold: Duration,
) -> Result<SwitchStatus, DeviceError> {
    let period = switch.options().watchdog / 4;
    let until = Instant::now() + hold;
    switch.set(Some(mode))?;
    while Instant::now() < until {
        std::thread::sleep(period.min(until.saturating_duration_since(Instant::now())));
        switch.set(Some(mode))?;
    }
    report.record(switch, format!("{mode:?} on for {} ms", hold.as_millis()))
}

/// `test`: every mode the protocol has on and off, checked against what the device reports,
/// and with the safe protocol, the firmware watchdog: refreshes stop and energy must go off.
pub fn test(options: &SerialOptions) -> Result<BenchReport, DeviceError> {
    let mut switch = SerialEnergySwitch::open(options.clone())?;
    let mut report = BenchReport::default();
    let device = options.name.clone();
    let failed = |reason: String| DeviceError::Fault {
        device: device.clone(),
        reason: format!("bench test failed: {reason}"),
    };
    report.record(&mut switch, "opened")?;
    let modes = match options.protocol {
        Protocol::Safe => vec![EnergyMode::Monopolar, EnergyMode::Bipolar],
        Protocol::Sitl => vec![options.legacy_mode],
    };
    for mode in modes {
        let status = hold_on(&mut switch, &mut report, mode, Duration::from_millis(200))?;
        if status.output != Some(mode) {
            return Err(failed(format!("{mode:?} on, device reports {:?}", status.output)));
        }
        switch.set(None)?;
        let status = report.record(&mut switch, "off")?;
        if status.output.is_some() {
            return Err(failed(format!("off, device reports {:?}", status.output)));
        }
    }
    if options.protocol == Protocol::Safe {
        switch.set(Some(EnergyMode::Monopolar))?;
        std::thread::sleep(options.watchdog * 3);
        let status = report.record(&mut switch, "refreshes stopped for 3 watchdog times")?;
        if status.output.is_some() || status.fault.is_none() {
            return Err(failed(format!(
                "watchdog: energy {:?}, fault {:?} after refreshes stopped",
                status.output, status.fault
            )));
        }
        switch.clear_fault()?;
        report.record(&mut switch, "fault cleared")?;
    }
    switch.set(None)?;
    Ok(report)
}
