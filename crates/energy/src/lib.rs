//! Serial driver for the energy switch: an Arduino (sketch and protocol core in `firmware/`)
//! wired in parallel with the surgeon's monopolar and bipolar pedals.
//!
//! [`SerialEnergySwitch`] implements [`devices::EnergySwitch`] over two protocols:
//!
//! - [`Protocol::Sitl`]: the seed authors' single bytes at 57600 baud: `R` asks for the pedal
//!   (`1` pressed, `0` not), `H` switches on, `L` off. No checksum, no acknowledgement and no
//!   watchdog: if the host dies with energy on, it stays on. For compatibility only; `H` means
//!   [`SerialOptions::legacy_mode`] (monopolar in our firmware).
//! - [`Protocol::Safe`]: framed, checksummed and sequence-numbered commands, a status reply to
//!   every frame, and a firmware watchdog.
//!
//! # The safe protocol
//!
//! Every frame, in both directions:
//!
//! ```text
//! 0xA5 | seq | cmd | len | payload[len] | crc_hi | crc_lo      (len <= 8)
//! ```
//!
//! `crc` is CRC-16/CCITT-FALSE (polynomial 0x1021, initial 0xFFFF) over `seq`, `cmd`, `len` and
//! the payload. Commands ([`protocol::Command`]): `0x01` HELLO, `0x02` STATUS, `0x10` OFF,
//! `0x11` MONOPOLAR_ON, `0x12` BIPOLAR_ON (no payload), `0x20` SET_WATCHDOG (`u16` milliseconds,
//! little-endian, 10..=1000). The firmware answers every complete frame with STATUS `0x80`,
//! echoing `seq`, payload `pedal (0/1) | outputs (bit 0 monopolar, bit 1 bipolar) | fault code |
//! watchdog_ms (u16 LE)`.
//!
//! The firmware switches energy off, and latches a fault that refuses ON until the next HELLO:
//! - at power-up (fault "power-up": every session starts with HELLO);
//! - when no ON refresh of the mode that is on arrives within the watchdog time (default 100 ms);
//!   STATUS does not refresh, so a monitor cannot keep energy on;
//! - on any malformed frame: bad checksum, length over 8 or wrong for the command, unknown
//!   command, a frame not complete 20 ms after its sync byte, a byte outside a frame, or a
//!   sequence number other than the last one plus one (mod 256) — HELLO alone takes any number
//!   and resynchronises; after a sequence fault only HELLO is accepted;
//! - when ON for one mode arrives while the other is on (one mode at a time: changing modes goes
//!   through OFF, which the driver does for you);
//! - on a SET_WATCHDOG outside 10..=1000 ms.
//!
//! The first valid frame ends legacy mode until power-up: the seed's bytes are stray from then on.
//!
//! # Refreshing: the control loop does it
//!
//! Energy stays on only while the caller keeps calling [`EnergySwitch::set`] with the same mode
//! (or [`SerialEnergySwitch::refresh`]) faster than the watchdog time: every such call sends the
//! ON command again. There is no background refresh thread on purpose: if the control loop
//! stalls, energy goes off within one watchdog time, which is the point of the watchdog.
//!
//! # A lost port
//!
//! An I/O error, a closed port or a missing reply drops the port, makes the driver report energy
//! off and hold a fault naming the port, and returns [`DeviceError::Link`] (or `Timeout`). The
//! next call reopens the port (a fresh session: HELLO, energy off; it may block up to
//! `open_timeout` while a board boots): `set(None)` and `state()` work
//! again as soon as the device is back; `set(Some(_))` is refused until
//! [`SerialEnergySwitch::clear_fault`].
//!
//! # Example
//!
//! The frames are plain bytes (this runs without a device):
//!
//! ```
//! use energy::protocol::{crc16, encode_command, Command};
//!
//! let frame = encode_command(7, Command::MonopolarOn);
//! assert_eq!(&frame[..4], &[0xA5, 7, 0x11, 0]);
//! assert_eq!(u16::from_be_bytes([frame[4], frame[5]]), crc16(&[7, 0x11, 0]));
//! ```
//!
//! With a device:
//!
//! ```no_run
//! use devices::{EnergyMode, EnergySwitch};
//! use energy::{Protocol, SerialEnergySwitch, SerialOptions};
//!
//! let mut switch = SerialEnergySwitch::open(SerialOptions::new("/dev/ttyACM0", Protocol::Safe))?;
//! for _cycle in 0..30 {
//!     switch.set(Some(EnergyMode::Monopolar))?; // every control cycle: also the refresh
//!     std::thread::sleep(std::time::Duration::from_millis(33));
//! }
//! switch.set(None)?;
//! # Ok::<(), devices::DeviceError>(())
//! ```

pub mod bench;
pub mod protocol;

use std::io::{ErrorKind, Read, Write};
use std::time::{Duration, Instant};

use devices::{DeviceError, EnergyMode, EnergySwitch};
use protocol::{Command, Status};
use serialport::{ClearBuffer, SerialPort};

/// The seed's baud rate, also ours.
pub const DEFAULT_BAUD: u32 = 57_600;

/// Which protocol the firmware speaks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Protocol {
    /// The seed authors' single bytes (`R`, `H`, `L`): compatibility only, no watchdog.
    Sitl,
    /// Framed, checksummed, sequence-numbered, with a firmware watchdog.
    Safe,
}

impl std::str::FromStr for Protocol {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "sitl" => Ok(Protocol::Sitl),
            "safe" => Ok(Protocol::Safe),
            other => Err(format!(
                "unknown energy protocol {other:?}: expected \"sitl\" or \"safe\""
            )),
        }
    }
}

/// How to reach the switch.
#[derive(Clone, Debug, PartialEq)]
pub struct SerialOptions {
    /// Device name in errors and logs.
    pub name: String,
    /// Serial port, e.g. `/dev/ttyACM0` (a stable `/dev/serial/by-id/..` link survives replugging).
    pub path: String,
    pub baud: u32,
    pub protocol: Protocol,
    /// Longest wait for one reply before the link counts as lost.
    pub reply_timeout: Duration,
    /// How long opening may keep retrying: an Arduino resets when its port opens and its boot
    /// loader ignores the first second or two of bytes.
    pub open_timeout: Duration,
    /// Firmware watchdog (safe protocol), 10..=1000 ms; set at every (re)open.
    pub watchdog: Duration,
    /// The output the seed's `H` switches on (the legacy protocol has one).
    pub legacy_mode: EnergyMode,
}

impl SerialOptions {
    pub fn new(path: impl Into<String>, protocol: Protocol) -> Self {
        Self {
            name: "energy".into(),
            path: path.into(),
            baud: DEFAULT_BAUD,
            protocol,
            reply_timeout: Duration::from_millis(100),
            open_timeout: Duration::from_millis(2500),
            watchdog: Duration::from_millis(u64::from(protocol::WATCHDOG_DEFAULT_MS)),
            legacy_mode: EnergyMode::Monopolar,
        }
    }

    fn watchdog_ms(&self) -> Result<u16, DeviceError> {
        let ms = self.watchdog.as_millis();
        u16::try_from(ms)
            .ok()
            .filter(|ms| (protocol::WATCHDOG_MIN_MS..=protocol::WATCHDOG_MAX_MS).contains(ms))
            .ok_or_else(|| self.config_error("watchdog", format!("{ms} ms is outside 10..=1000 ms")))
    }

    fn validate(&self) -> Result<(), DeviceError> {
        if self.path.is_empty() {
            return Err(self.config_error("path", "empty; give the serial port, e.g. /dev/ttyACM0".into()));
        }
        if self.baud == 0 {
            return Err(self.config_error("baud", "0; the firmware uses 57600".into()));
        }
        if self.reply_timeout.is_zero() {
            return Err(self.config_error("reply_timeout", "0 s; allow at least a few milliseconds".into()));
        }
        self.watchdog_ms().map(|_| ())
    }

    fn config_error(&self, field: &str, message: String) -> DeviceError {
        DeviceError::Config {
            device: self.name.clone(),
            field: field.into(),
            message,
        }
    }
}

/// What the switch reports.
#[derive(Clone, Debug, PartialEq)]
pub struct SwitchStatus {
    pub pedal_pressed: bool,
    /// The output that is on: reported by the firmware with the safe protocol, the last command
    /// sent with the legacy one (which cannot report it).
    pub output: Option<EnergyMode>,
    /// Whether `output` comes from the device.
    pub output_reported: bool,
    /// The firmware's latched fault, or the driver's own (a lost link).
    pub fault: Option<String>,
    /// The firmware's watchdog (safe protocol only).
    pub watchdog_ms: Option<u16>,
}

/// The energy switch on a serial port. See the crate documentation.
pub struct SerialEnergySwitch {
    options: SerialOptions,
    port: Option<Box<dyn SerialPort>>,
    seq: u8,
    /// What is on as far as we know; `None` whenever the link is lost.
    on: Option<EnergyMode>,
    fault: Option<String>,
    last_status: Option<Status>,
    /// Opening: a missing reply is retried on the same port instead of dropping it.
    connecting: bool,
}

impl std::fmt::Debug for SerialEnergySwitch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SerialEnergySwitch")
            .field("options", &self.options)
            .field("connected", &self.port.is_some())
            .field("on", &self.on)
            .field("fault", &self.fault)
            .finish()
    }
}

impl SerialEnergySwitch {
    /// Opens the port and starts a session (energy off). Fails if the device does not answer
    /// within `open_timeout`.
    pub fn open(options: SerialOptions) -> Result<Self, DeviceError> {
        options.validate()?;
        let mut switch = Self {
            options,
            port: None,
            seq: 0,
            on: None,
            fault: None,
            last_status: None,
            connecting: false,
        };
        switch.connect()?;
        Ok(switch)
    }

    pub fn options(&self) -> &SerialOptions {
        &self.options
    }

    /// Whether the port is open (it reopens on the next call when not).
    pub fn is_connected(&self) -> bool {
        self.port.is_some()
    }

    /// What the driver believes is on, without asking: `None` after a lost link.
    pub fn last_known(&self) -> Option<EnergyMode> {
        self.on
    }

    /// Sends the ON command of the mode that is on again (a watchdog refresh); nothing when off.
    pub fn refresh(&mut self) -> Result<(), DeviceError> {
        match self.on {
            Some(mode) => self.set(Some(mode)),
            None => Ok(()),
        }
    }

    /// Clears a latched fault: reopens the port if needed and starts a fresh session (energy
    /// off, our watchdog time set again). With the legacy protocol only the driver's own fault
    /// exists.
    pub fn clear_fault(&mut self) -> Result<(), DeviceError> {
        if self.port.is_some() && self.options.protocol == Protocol::Safe {
            self.start_session()?;
        } else {
            self.ensure_port()?;
        }
        self.fault = None;
        Ok(())
    }

    /// Asks the device for its state (does not refresh the watchdog).
    pub fn status(&mut self) -> Result<SwitchStatus, DeviceError> {
        self.ensure_port()?;
        match self.options.protocol {
            Protocol::Safe => {
                let status = self.transact(Command::Status)?;
                Ok(SwitchStatus {
                    pedal_pressed: status.pedal_pressed,
                    output: status.output,
                    output_reported: true,
                    fault: self.fault.clone(),
                    watchdog_ms: Some(status.watchdog_ms),
                })
            }
            Protocol::Sitl => {
                let pedal_pressed = self.legacy_read_pedal()?;
                Ok(SwitchStatus {
                    pedal_pressed,
                    output: self.on,
                    output_reported: false,
                    fault: self.fault.clone(),
                    watchdog_ms: None,
                })
            }
        }
    }

    /// Whether the surgeon's pedal is pressed.
    pub fn pedal_pressed(&mut self) -> Result<bool, DeviceError> {
        self.status().map(|s| s.pedal_pressed)
    }

    /// The last status reply of the safe protocol, without asking again.
    pub fn last_status(&self) -> Option<Status> {
        self.last_status
    }

    fn device(&self) -> String {
        self.options.name.clone()
    }

    fn ensure_port(&mut self) -> Result<(), DeviceError> {
        if self.port.is_none() {
            self.connect()?;
        }
        Ok(())
    }

    /// Opens the port and starts a session, retrying until `open_timeout` on the same open port
    /// (reopening would reset an Arduino again). A fault held from before stays.
    fn connect(&mut self) -> Result<(), DeviceError> {
        self.port = None;
        self.on = None;
        let held_fault = self.fault.clone();
        let port = serialport::new(&self.options.path, self.options.baud)
            .timeout(self.options.reply_timeout)
            .open()
            .map_err(|e| self.link_error(format!("cannot open: {e}")))?;
        self.port = Some(port);
        self.connecting = true;
        let deadline = Instant::now() + self.options.open_timeout;
        let result = loop {
            let attempt = match self.options.protocol {
                Protocol::Safe => self.start_session(),
                Protocol::Sitl => self
                    .legacy_write(b"L")
                    .and_then(|()| self.legacy_read_pedal().map(|_| ())),
            };
            match attempt {
                Err(DeviceError::Timeout { .. }) if Instant::now() < deadline && self.port.is_some() => {}
                other => break other,
            }
        };
        self.connecting = false;
        match result {
            Ok(()) => {
                self.fault = held_fault;
                Ok(())
            }
            Err(e) => Err(self.lost(e)),
        }
    }

    fn start_session(&mut self) -> Result<(), DeviceError> {
        self.transact(Command::Hello)?;
        let ms = self.options.watchdog_ms()?;
        if ms != protocol::WATCHDOG_DEFAULT_MS {
            let status = self.transact(Command::SetWatchdog { ms })?;
            if status.watchdog_ms != ms {
                return Err(self.fault_error(format!(
                    "asked for a {ms} ms watchdog, firmware has {}",
                    status.watchdog_ms
                )));
            }
        }
        Ok(())
    }

    fn link_error(&self, message: String) -> DeviceError {
        DeviceError::Link {
            device: self.device(),
            message: format!("port {}: {message}; energy treated as off", self.options.path),
        }
    }

    fn fault_error(&self, reason: String) -> DeviceError {
        DeviceError::Fault {
            device: self.device(),
            reason,
        }
    }

    /// The link is gone: energy counts as off, a fault holds until cleared.
    fn lost(&mut self, error: DeviceError) -> DeviceError {
        if self.connecting && matches!(error, DeviceError::Timeout { .. }) {
            return error;
        }
        self.port = None;
        self.on = None;
        self.fault = Some(error.to_string());
        error
    }

    fn port(&mut self) -> Result<&mut Box<dyn SerialPort>, DeviceError> {
        let error = self.link_error("not open".into());
        self.port.as_mut().ok_or(error)
    }

    fn write_bytes(&mut self, bytes: &[u8]) -> Result<(), DeviceError> {
        let port = self.port()?;
        let result = port
            .clear(ClearBuffer::Input)
            .map_err(std::io::Error::from)
            .and_then(|()| port.write_all(bytes))
            .and_then(|()| port.flush());
        result.map_err(|e| {
            let error = self.link_error(format!("write failed: {e} (unplugged? the next call reopens the port)"));
            self.lost(error)
        })
    }

    /// Reads whatever arrives until `done` finds what it waits for, or the reply timeout.
    fn read_until<T>(&mut self, what: &str, mut done: impl FnMut(&mut Vec<u8>) -> Option<T>) -> Result<T, DeviceError> {
        let timeout = self.options.reply_timeout;
        let deadline = Instant::now() + timeout;
        let mut buf = Vec::new();
        loop {
            if let Some(found) = done(&mut buf) {
                return Ok(found);
            }
            let now = Instant::now();
            if now >= deadline {
                let error = DeviceError::Timeout {
                    device: self.device(),
                    what: format!("{what} on {} (energy treated as off)", self.options.path),
                    waited_s: timeout.as_secs_f64(),
                };
                return Err(self.lost(error));
            }
            let mut chunk = [0u8; 64];
            let port = self.port()?;
            let read = port
                .set_timeout(deadline - now)
                .map_err(std::io::Error::from)
                .and_then(|()| port.read(&mut chunk));
            match read {
                Ok(0) => {
                    let error = self.link_error("closed by the device".into());
                    return Err(self.lost(error));
                }
                Ok(n) => buf.extend_from_slice(&chunk[..n]),
                Err(e) if e.kind() == ErrorKind::TimedOut || e.kind() == ErrorKind::Interrupted => {}
                Err(e) => {
                    let error =
                        self.link_error(format!("read failed: {e} (unplugged? the next call reopens the port)"));
                    return Err(self.lost(error));
                }
            }
        }
    }

    /// Sends one safe frame and waits for its status reply.
    fn transact(&mut self, command: Command) -> Result<Status, DeviceError> {
        let seq = self.seq;
        self.seq = self.seq.wrapping_add(1);
        self.write_bytes(&protocol::encode_command(seq, command))?;
        let status = self.read_until("a status reply", |buf| protocol::take_status(buf, seq))?;
        self.last_status = Some(status);
        self.on = status.output;
        if let Some(fault) = status.fault {
            if self.fault.is_none() {
                self.fault = Some(format!("firmware: {fault}"));
            }
        }
        Ok(status)
    }

    fn legacy_write(&mut self, bytes: &[u8]) -> Result<(), DeviceError> {
        self.write_bytes(bytes)
    }

    /// `R`, answered by `1` or `0` (line ends skipped).
    fn legacy_read_pedal(&mut self) -> Result<bool, DeviceError> {
        self.legacy_write(b"R")?;
        let pressed = self.read_until("the pedal reply to R", |buf| {
            let found = buf.iter().position(|b| *b == b'0' || *b == b'1')?;
            Some(buf[found] == b'1')
        })?;
        Ok(pressed)
    }

    fn set_safe(&mut self, mode: Option<EnergyMode>) -> Result<(), DeviceError> {
        let Some(mode) = mode else {
            let status = self.transact(Command::Off)?;
            return match status.output {
                None => Ok(()),
                Some(on) => Err(self.fault_error(format!("asked for off, firmware reports {on:?} on"))),
            };
        };
        if let Some(other) = self.on.filter(|&on| on != mode) {
            // One mode at a time: the firmware faults on ON while the other mode is on.
            let status = self.transact(Command::Off)?;
            if status.output.is_some() {
                return Err(self.fault_error(format!("could not switch {other:?} off before {mode:?}")));
            }
        }
        let status = self.transact(Command::on(mode))?;
        if status.output == Some(mode) {
            return Ok(());
        }
        let reason = match status.fault {
            Some(fault) => format!("firmware refused {mode:?}: {fault}"),
            None => format!("firmware refused {mode:?} without a fault code"),
        };
        Err(self.fault_error(reason))
    }

    fn set_legacy(&mut self, mode: Option<EnergyMode>) -> Result<(), DeviceError> {
        match mode {
            None => {
                self.on = None;
                self.legacy_write(b"L")?;
            }
            Some(mode) if mode != self.options.legacy_mode => {
                return Err(self.options.config_error(
                    "protocol",
                    format!(
                        "the legacy protocol switches {:?} only (H); {mode:?} needs the safe protocol",
                        self.options.legacy_mode
                    ),
                ));
            }
            Some(mode) => {
                self.legacy_write(b"H")?;
                self.on = Some(mode);
            }
        }
        // The seed's protocol acknowledges nothing: a pedal read proves the board is there.
        self.legacy_read_pedal().map(|_| ())
    }
}

impl EnergySwitch for SerialEnergySwitch {
    fn name(&self) -> &str {
        &self.options.name
    }

    fn set(&mut self, mode: Option<EnergyMode>) -> Result<(), DeviceError> {
        self.ensure_port()?;
        if mode.is_some() {
            if let Some(reason) = &self.fault {
                return Err(self.fault_error(reason.clone()));
            }
        }
        match self.options.protocol {
            Protocol::Safe => self.set_safe(mode),
            Protocol::Sitl => self.set_legacy(mode),
        }
    }

    fn state(&mut self) -> Result<Option<EnergyMode>, DeviceError> {
        self.status().map(|s| s.output)
    }

    fn fault(&mut self) -> Option<String> {
        self.fault.clone()
    }
}

impl Drop for SerialEnergySwitch {
    /// Energy off on the way out, if the device is still there.
    fn drop(&mut self) {
        if self.port.is_some() {
            let _ = self.set(None);
        }
    }
}
