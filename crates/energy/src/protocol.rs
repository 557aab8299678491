//! The safe protocol's frames, byte for byte as `firmware/core/src/de_protocol.c` reads and writes
//! them. Pure functions: no I/O.

use devices::EnergyMode;

/// First byte of every frame (not an ASCII character, so never a legacy command).
pub const SYNC: u8 = 0xA5;
/// Largest payload a frame may carry.
pub const MAX_PAYLOAD: usize = 8;
/// Sync, sequence number, command, length, two CRC bytes.
pub const FRAME_OVERHEAD: usize = 6;
/// The firmware's watchdog after power-up and after HELLO.
pub const WATCHDOG_DEFAULT_MS: u16 = 100;
/// The range SET_WATCHDOG accepts; anything else is a fault.
pub const WATCHDOG_MIN_MS: u16 = 10;
pub const WATCHDOG_MAX_MS: u16 = 1000;
/// Command code of the firmware's one reply.
pub const REPLY_STATUS: u8 = 0x80;
/// Payload length of the status reply.
pub const STATUS_LEN: usize = 5;

/// A command from the host to the firmware.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Command {
    /// Start of a session: energy off, fault cleared, watchdog back to its default, and the
    /// sequence number resynchronised to this frame's.
    Hello,
    /// Asks for a status reply; changes nothing and does not refresh the watchdog.
    Status,
    /// Energy off; never refused.
    Off,
    /// Monopolar on, or, when it is on already, a watchdog refresh.
    MonopolarOn,
    /// Bipolar on, or, when it is on already, a watchdog refresh.
    BipolarOn,
    /// Sets the watchdog, milliseconds (little-endian `u16` payload).
    SetWatchdog { ms: u16 },
}

impl Command {
    pub fn code(self) -> u8 {
        match self {
            Command::Hello => 0x01,
            Command::Status => 0x02,
            Command::Off => 0x10,
            Command::MonopolarOn => 0x11,
            Command::BipolarOn => 0x12,
            Command::SetWatchdog { .. } => 0x20,
        }
    }

    /// The command that switches `mode` on.
    pub fn on(mode: EnergyMode) -> Self {
        match mode {
            EnergyMode::Monopolar => Command::MonopolarOn,
            EnergyMode::Bipolar => Command::BipolarOn,
        }
    }

    fn payload(self) -> Vec<u8> {
        match self {
            Command::SetWatchdog { ms } => ms.to_le_bytes().to_vec(),
            _ => vec![],
        }
    }
}

/// CRC-16/CCITT-FALSE (polynomial 0x1021, initial value 0xFFFF, no reflection, no final xor).
pub fn crc16(data: &[u8]) -> u16 {
    let mut crc: u16 = 0xFFFF;
    for &byte in data {
        crc ^= u16::from(byte) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
        }
    }
    crc
}

/// One frame with any command code (tests use it to send what the driver never would), or
/// `None` when the payload is longer than [`MAX_PAYLOAD`].
pub fn encode_frame(seq: u8, code: u8, payload: &[u8]) -> Option<Vec<u8>> {
    let len = u8::try_from(payload.len())
        .ok()
        .filter(|&n| usize::from(n) <= MAX_PAYLOAD)?;
    let mut frame = Vec::with_capacity(FRAME_OVERHEAD + payload.len());
    frame.extend_from_slice(&[SYNC, seq, code, len]);
    frame.extend_from_slice(payload);
    let crc = crc16(&frame[1..]);
    frame.extend_from_slice(&crc.to_be_bytes());
    Some(frame)
}

/// The frame for `command` with sequence number `seq`.
pub fn encode_command(seq: u8, command: Command) -> Vec<u8> {
    let payload = command.payload();
    // Every command's payload is at most two bytes, so this always fits.
    encode_frame(seq, command.code(), &payload).unwrap_or_default()
}

/// Why the firmware forced energy off. It keeps the first reason until HELLO.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FirmwareFault {
    PowerUp,
    Watchdog,
    BadChecksum,
    BadLength,
    UnknownCommand,
    Sequence,
    BothModes,
    BadValue,
    Truncated,
    StrayByte,
    /// A code this driver does not know (a newer firmware).
    Other(u8),
}

impl FirmwareFault {
    /// `None` for code 0 (no fault).
    pub fn from_code(code: u8) -> Option<Self> {
        Some(match code {
            0 => return None,
            1 => Self::PowerUp,
            2 => Self::Watchdog,
            3 => Self::BadChecksum,
            4 => Self::BadLength,
            5 => Self::UnknownCommand,
            6 => Self::Sequence,
            7 => Self::BothModes,
            8 => Self::BadValue,
            9 => Self::Truncated,
            10 => Self::StrayByte,
            other => Self::Other(other),
        })
    }
}

impl std::fmt::Display for FirmwareFault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::PowerUp => write!(f, "powered up, no session yet (send HELLO)"),
            Self::Watchdog => write!(f, "watchdog: no refresh arrived in time"),
            Self::BadChecksum => write!(f, "malformed frame: bad checksum"),
            Self::BadLength => write!(f, "malformed frame: bad length"),
            Self::UnknownCommand => write!(f, "malformed frame: unknown command"),
            Self::Sequence => write!(f, "malformed frame: sequence number out of order"),
            Self::BothModes => write!(f, "both modes requested"),
            Self::BadValue => write!(f, "watchdog time out of range"),
            Self::Truncated => write!(f, "malformed frame: truncated"),
            Self::StrayByte => write!(f, "stray byte outside a frame"),
            Self::Other(code) => write!(f, "fault code {code}"),
        }
    }
}

/// The firmware's status reply.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Status {
    /// Echo of the sequence number of the frame it answers.
    pub seq: u8,
    pub pedal_pressed: bool,
    pub output: Option<EnergyMode>,
    pub fault: Option<FirmwareFault>,
    pub watchdog_ms: u16,
}

/// Takes the first status reply with sequence number `seq` out of `buf`, dropping whatever
/// comes before it (noise, frames with a bad checksum, replies to earlier frames). Leaves a
/// partial frame in `buf` for more bytes to complete.
pub fn take_status(buf: &mut Vec<u8>, seq: u8) -> Option<Status> {
    loop {
        let start = buf.iter().position(|&b| b == SYNC)?;
        buf.drain(..start);
        if buf.len() < 4 {
            return None;
        }
        let len = usize::from(buf[3]);
        if len > MAX_PAYLOAD {
            buf.drain(..1);
            continue;
        }
        let total = FRAME_OVERHEAD + len;
        if buf.len() < total {
            return None;
        }
        let frame: Vec<u8> = buf.drain(..total).collect();
        let crc = u16::from_be_bytes([frame[total - 2], frame[total - 1]]);
        if crc16(&frame[1..total - 2]) != crc {
            // Maybe the sync byte was noise: look again from the byte after it.
            buf.splice(0..0, frame[1..].iter().copied());
            continue;
        }
        if frame[1] != seq || frame[2] != REPLY_STATUS || len != STATUS_LEN {
            continue;
        }
        let p = &frame[4..4 + STATUS_LEN];
        let output = match p[1] {
            0 => None,
            1 => Some(EnergyMode::Monopolar),
            2 => Some(EnergyMode::Bipolar),
            // Both at once cannot happen in our firmware; reading it as a reply we do not
            // understand makes the caller time out and treat energy as off.
            _ => continue,
        };
        return Some(Status {
            seq: frame[1],
            pedal_pressed: p[0] != 0,
            output,
            fault: FirmwareFault::from_code(p[2]),
            watchdog_ms: u16::from_le_bytes([p[3], p[4]]),
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_matches_the_ccitt_false_check_value() {
        assert_eq!(crc16(b"123456789"), 0x29B1);
        assert_eq!(crc16(b""), 0xFFFF);
    }

    #[test]
    fn set_watchdog_frame_layout() {
        let frame = encode_command(3, Command::SetWatchdog { ms: 300 });
        assert_eq!(&frame[..6], &[0xA5, 3, 0x20, 2, 0x2C, 0x01]);
        assert_eq!(u16::from_be_bytes([frame[6], frame[7]]), crc16(&frame[1..6]));
        assert!(encode_frame(0, 0x02, &[0; 9]).is_none());
    }

    fn status_frame(seq: u8, payload: [u8; 5]) -> Vec<u8> {
        encode_frame(seq, REPLY_STATUS, &payload).unwrap()
    }

    #[test]
    fn status_is_found_after_noise_and_stale_replies() {
        let mut buf = vec![0x00, 0xA5, 0x13];
        buf.extend(status_frame(4, [0, 0, 0, 100, 0]));
        let mut corrupt = status_frame(5, [1, 1, 0, 100, 0]);
        corrupt[5] ^= 0x02;
        buf.extend(corrupt);
        buf.extend(status_frame(5, [1, 2, 2, 0x2C, 0x01]));
        let status = take_status(&mut buf, 5).unwrap();
        assert_eq!(
            status,
            Status {
                seq: 5,
                pedal_pressed: true,
                output: Some(EnergyMode::Bipolar),
                fault: Some(FirmwareFault::Watchdog),
                watchdog_ms: 300
            }
        );
        assert!(buf.is_empty());
    }

    #[test]
    fn partial_status_waits_for_more_bytes() {
        let frame = status_frame(9, [0, 1, 0, 100, 0]);
        let mut buf = frame[..7].to_vec();
        assert!(take_status(&mut buf, 9).is_none());
        buf.extend_from_slice(&frame[7..]);
        assert_eq!(take_status(&mut buf, 9).unwrap().output, Some(EnergyMode::Monopolar));
    }

    #[test]
    fn both_outputs_on_is_not_a_status() {
        let mut buf = status_frame(1, [0, 3, 0, 100, 0]);
        assert!(take_status(&mut buf, 1).is_none());
    }
}
