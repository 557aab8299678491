//! The firmware's protocol core, compiled with the system C compiler: its own unit tests, and the
//! driver against it through a pseudo-terminal (`firmware/host/sim_arduino.c`), the same C code
//! the Arduino runs.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

use devices::{DeviceError, EnergyMode, EnergySwitch};
use energy::protocol::{self, FirmwareFault};
use energy::{bench, Protocol, SerialEnergySwitch, SerialOptions};

fn firmware_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../firmware")
}

struct Built {
    unit_tests: PathBuf,
    simulator: PathBuf,
}

/// Compiles `sources` with the core into `out`, strictly; panics with the compiler's message.
fn compile(out: &Path, sources: &[PathBuf]) {
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let core = firmware_dir().join("core/src");
    let result = Command::new(&cc)
        .args(["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O1"])
        .arg("-I")
        .arg(&core)
        .arg(core.join("de_protocol.c"))
        .args(sources)
        .arg("-o")
        .arg(out)
        .output()
        .unwrap_or_else(|e| panic!("cannot run the C compiler {cc:?} ({e}): install a C compiler (cc) or set CC"));
    assert!(
        result.status.success(),
        "{cc} failed to build {}:\n{}",
        out.display(),
        String::from_utf8_lossy(&result.stderr)
    );
}

fn built() -> &'static Built {
    static BUILT: OnceLock<Built> = OnceLock::new();
    BUILT.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("energy-firmware");
        std::fs::create_dir_all(&dir).expect("create the firmware build folder");
        let fw = firmware_dir();
        let built = Built {
            unit_tests: dir.join("test_core"),
            simulator: dir.join("sim_arduino"),
        };
        compile(&built.unit_tests, &[fw.join("tests/test_core.c")]);
        compile(&built.simulator, &[fw.join("host/sim_arduino.c")]);
        built
    })
}

/// A simulated Arduino on its own pty; stderr lines (its output changes) are collected.
struct Sim {
    child: Child,
    path: String,
    log: Arc<Mutex<Vec<String>>>,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
}

impl Sim {
    fn start(args: &[&str]) -> Sim {
        let mut child = Command::new(&built().simulator)
            .args(args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start the simulated Arduino");
        let stdin = child.stdin.take().expect("simulator stdin");
        let mut line = String::new();
        let mut stdout = BufReader::new(child.stdout.take().expect("simulator stdout"));
        stdout.read_line(&mut line).expect("read the simulator's pty path");
        let mut stderr = child.stderr.take().expect("simulator stderr");
        if line.trim().is_empty() {
            let mut why = String::new();
            let _ = stderr.read_to_string(&mut why);
            panic!("the simulated Arduino did not start (it needs a pseudo-terminal, /dev/ptmx): {why}");
        }
        let log = Arc::new(Mutex::new(Vec::new()));
        let sink = log.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                sink.lock().unwrap().push(line);
            }
        });
        Sim {
            child,
            path: line.trim().to_string(),
            log,
            stdin,
            stdout,
        }
    }

    /// Moves a `--manual-clock` simulator's time on by `ms` and waits until it has ticked.
    fn advance(&mut self, ms: u32) {
        writeln!(self.stdin, "advance {ms}").expect("write to the simulator's clock");
        let mut line = String::new();
        self.stdout.read_line(&mut line).expect("read the simulator's clock");
        assert!(line.starts_with("now "), "simulator clock answered {line:?}");
    }

    /// The firmware's output changes so far, as its log shows them (ground truth).
    fn log(&self) -> Vec<String> {
        // The log thread may lag the pty by a moment.
        std::thread::sleep(Duration::from_millis(30));
        self.log.lock().unwrap().clone()
    }

    fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        self.kill();
    }
}

fn options(path: &str, protocol: Protocol) -> SerialOptions {
    SerialOptions {
        // Generous: the test machine may be busy; nothing here measures speed.
        reply_timeout: Duration::from_millis(2000),
        open_timeout: Duration::from_millis(2000),
        // Tests that are not about the watchdog must not trip it when the machine stalls.
        watchdog: Duration::from_millis(1000),
        ..SerialOptions::new(path, protocol)
    }
}

#[test]
fn firmware_core_unit_tests_pass() {
    let run = Command::new(&built().unit_tests)
        .output()
        .expect("run the firmware unit tests");
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "firmware unit tests failed:\n{stdout}{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(stdout.contains(", 0 failed"), "{stdout}");
}

#[test]
fn safe_protocol_switches_each_mode_and_reports_status() {
    let sim = Sim::start(&["--pedal"]);
    let mut switch = SerialEnergySwitch::open(options(&sim.path, Protocol::Safe)).unwrap();
    let status = switch.status().unwrap();
    assert!(status.pedal_pressed && status.output_reported);
    assert_eq!(
        (status.output, status.fault, status.watchdog_ms),
        (None, None, Some(1000))
    );

    switch.set(Some(EnergyMode::Monopolar)).unwrap();
    assert_eq!(switch.state().unwrap(), Some(EnergyMode::Monopolar));
    // Changing mode goes through off: the firmware would fault on both at once.
    switch.set(Some(EnergyMode::Bipolar)).unwrap();
    assert_eq!(switch.state().unwrap(), Some(EnergyMode::Bipolar));
    switch.set(None).unwrap();
    assert_eq!(switch.state().unwrap(), None);
    assert_eq!(switch.fault(), None);
    assert_eq!(
        sim.log(),
        [
            "sim_arduino: monopolar=1 bipolar=0 fault=0",
            "sim_arduino: monopolar=0 bipolar=0 fault=0",
            "sim_arduino: monopolar=0 bipolar=1 fault=0",
            "sim_arduino: monopolar=0 bipolar=0 fault=0",
        ]
    );
}

/// The watchdog tests run the simulator on a clock they move themselves: the firmware sees
/// exactly the gaps the test makes, however busy the machine is.
fn manual_clock_switch() -> (Sim, SerialEnergySwitch) {
    let sim = Sim::start(&["--manual-clock"]);
    let mut opts = options(&sim.path, Protocol::Safe);
    opts.watchdog = Duration::from_millis(100);
    let switch = SerialEnergySwitch::open(opts).unwrap();
    (sim, switch)
}

#[test]
fn safe_watchdog_switches_off_when_refreshes_stop() {
    let (mut sim, mut switch) = manual_clock_switch();
    assert_eq!(switch.status().unwrap().watchdog_ms, Some(100));
    switch.set(Some(EnergyMode::Monopolar)).unwrap();
    // The control loop stalls: no refresh.
    sim.advance(99);
    assert_eq!(switch.state().unwrap(), Some(EnergyMode::Monopolar));
    sim.advance(1);
    assert_eq!(switch.state().unwrap(), None);
    let fault = switch.fault().expect("a watchdog fault");
    assert!(fault.contains("watchdog"), "{fault}");
    assert_eq!(switch.last_status().unwrap().fault, Some(FirmwareFault::Watchdog));
    assert!(sim.log().last().unwrap().ends_with("monopolar=0 bipolar=0 fault=2"));

    // Latched: on is refused, off still works, until the fault is cleared.
    assert!(matches!(
        switch.set(Some(EnergyMode::Bipolar)),
        Err(DeviceError::Fault { .. })
    ));
    switch.set(None).unwrap();
    switch.clear_fault().unwrap();
    assert_eq!(switch.fault(), None);
    switch.set(Some(EnergyMode::Bipolar)).unwrap();
    assert_eq!(switch.state().unwrap(), Some(EnergyMode::Bipolar));
}

#[test]
fn safe_refreshes_keep_energy_on_past_the_watchdog() {
    let (mut sim, mut switch) = manual_clock_switch();
    switch.set(Some(EnergyMode::Monopolar)).unwrap();
    // 30 control cycles of 90 ms against a 100 ms watchdog: 27 watchdog times.
    for _ in 0..30 {
        sim.advance(90);
        switch.refresh().unwrap();
    }
    assert_eq!(switch.state().unwrap(), Some(EnergyMode::Monopolar));
    assert_eq!(switch.fault(), None);
    assert_eq!(sim.log(), ["sim_arduino: monopolar=1 bipolar=0 fault=0"]);
    // Status queries are no refresh: off 100 ms after the last refresh.
    sim.advance(50);
    assert_eq!(switch.state().unwrap(), Some(EnergyMode::Monopolar));
    sim.advance(50);
    assert_eq!(switch.state().unwrap(), None);
}

#[test]
fn malformed_frame_through_the_pty_switches_off() {
    let sim = Sim::start(&[]);
    let mut port = serialport::new(&sim.path, energy::DEFAULT_BAUD)
        .timeout(Duration::from_millis(500))
        .open()
        .unwrap();
    let mut exchange = |frame: Vec<u8>, seq: u8| {
        port.write_all(&frame).unwrap();
        let mut buf = Vec::new();
        let mut chunk = [0u8; 32];
        loop {
            if let Some(status) = protocol::take_status(&mut buf, seq) {
                return status;
            }
            let n = port.read(&mut chunk).expect("a status reply");
            buf.extend_from_slice(&chunk[..n]);
        }
    };
    let status = exchange(protocol::encode_command(40, protocol::Command::Hello), 40);
    assert_eq!(status.fault, None);
    let status = exchange(protocol::encode_command(41, protocol::Command::MonopolarOn), 41);
    assert_eq!(status.output, Some(EnergyMode::Monopolar));
    let mut corrupt = protocol::encode_command(42, protocol::Command::MonopolarOn);
    corrupt[5] ^= 0x40;
    let status = exchange(corrupt, 42);
    assert_eq!((status.output, status.fault), (None, Some(FirmwareFault::BadChecksum)));
    assert!(sim.log().last().unwrap().ends_with("monopolar=0 bipolar=0 fault=3"));
}

#[test]
fn sitl_speaks_the_seed_protocol() {
    let sim = Sim::start(&["--pedal"]);
    let mut switch = SerialEnergySwitch::open(options(&sim.path, Protocol::Sitl)).unwrap();
    assert_eq!(switch.state().unwrap(), None);
    assert!(switch.pedal_pressed().unwrap());
    switch.set(Some(EnergyMode::Monopolar)).unwrap();
    let status = switch.status().unwrap();
    assert_eq!(
        (status.output, status.output_reported),
        (Some(EnergyMode::Monopolar), false)
    );
    assert!(sim.log().last().unwrap().ends_with("monopolar=1 bipolar=0 fault=1"));
    let refused = switch.set(Some(EnergyMode::Bipolar)).unwrap_err();
    assert!(refused.to_string().contains("needs the safe protocol"), "{refused}");
    switch.set(None).unwrap();
    assert!(sim
        .log()
        .last()
        .unwrap()
        .starts_with("sim_arduino: monopolar=0 bipolar=0"));
}

/// A stable name for the device, like `/dev/serial/by-id/...`, re-pointed when it comes back.
fn point(link: &Path, sim: &Sim) {
    std::os::unix::fs::symlink(&sim.path, link).unwrap();
}

fn lost_port_then_recovery(protocol: Protocol) {
    let link = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("ttyENERGY-{protocol:?}-{}", std::process::id()));
    let link_name = link.to_str().unwrap().to_string();
    let _ = std::fs::remove_file(&link);
    let mut sim = Sim::start(&[]);
    point(&link, &sim);
    let mut switch = SerialEnergySwitch::open(options(&link_name, protocol)).unwrap();
    switch.set(Some(EnergyMode::Monopolar)).unwrap();

    // Unplugged: the device and its stable name vanish (the name must not lead to another
    // test's pty, which may get the same /dev/pts number).
    sim.kill();
    std::fs::remove_file(&link).unwrap();
    let error = switch.set(Some(EnergyMode::Monopolar)).unwrap_err();
    let message = error.to_string();
    eprintln!("{protocol:?} after unplugging: {message}");
    assert!(
        matches!(error, DeviceError::Link { .. } | DeviceError::Timeout { .. }),
        "{error:?}"
    );
    assert!(
        message.contains(&link_name) && message.contains("energy treated as off"),
        "{message}"
    );
    assert!(!switch.is_connected());
    assert!(switch.fault().unwrap().contains(&link_name));
    // Still gone: every call says so, and nothing is reported on.
    let error = switch.state().unwrap_err();
    eprintln!("{protocol:?} while gone: {error}");
    assert_eq!(switch.last_known(), None);
    assert!(error.to_string().contains(&link_name), "{error}");
    assert!(switch.set(None).is_err());

    // Plugged in again: off and status work at once, on only once the fault is cleared.
    let sim = Sim::start(&[]);
    point(&link, &sim);
    assert_eq!(switch.state().unwrap(), None);
    assert!(switch.is_connected());
    assert!(matches!(
        switch.set(Some(EnergyMode::Monopolar)),
        Err(DeviceError::Fault { .. })
    ));
    switch.set(None).unwrap();
    switch.clear_fault().unwrap();
    switch.set(Some(EnergyMode::Monopolar)).unwrap();
    assert_eq!(switch.status().unwrap().output, Some(EnergyMode::Monopolar));
    assert!(sim.log().last().unwrap().contains("monopolar=1 bipolar=0"));
    drop(switch);
    assert!(
        sim.log().last().unwrap().contains("monopolar=0 bipolar=0"),
        "drop switches off"
    );
    let _ = std::fs::remove_file(&link);
}

#[test]
fn safe_driver_recovers_from_a_lost_port() {
    lost_port_then_recovery(Protocol::Safe);
}

#[test]
fn sitl_driver_recovers_from_a_lost_port() {
    lost_port_then_recovery(Protocol::Sitl);
}

#[test]
fn bench_actions_against_the_simulator() {
    for protocol in [Protocol::Safe, Protocol::Sitl] {
        let sim = Sim::start(&["--pedal"]);
        let opts = options(&sim.path, protocol);
        let report = bench::test(&opts).unwrap();
        let text = report.to_string();
        assert!(text.contains("Monopolar on for 200 ms: output Monopolar"), "{text}");
        if protocol == Protocol::Safe {
            assert!(
                text.contains("Bipolar on for 200 ms: output Bipolar (reported)"),
                "{text}"
            );
            assert!(text.contains("fault: firmware: watchdog"), "{text}");
            let cleared = &report.steps.last().unwrap().status;
            assert_eq!((cleared.fault.as_deref(), cleared.watchdog_ms), (None, Some(1000)));
        }
        let report = bench::on(&opts, EnergyMode::Monopolar, Duration::from_millis(150)).unwrap();
        assert_eq!(report.steps[0].status.output, Some(EnergyMode::Monopolar));
        assert_eq!(report.steps[1].status.output, None);
        assert_eq!(bench::off(&opts).unwrap().steps[0].status.output, None);
        assert!(bench::status(&opts).unwrap().steps[0].status.pedal_pressed);
        assert!(sim.log().last().unwrap().contains("monopolar=0 bipolar=0"));
    }
}

#[test]
fn open_waits_for_a_booting_board() {
    for protocol in [Protocol::Safe, Protocol::Sitl] {
        let sim = Sim::start(&["--boot-ms", "300"]);
        let mut opts = options(&sim.path, protocol);
        opts.reply_timeout = Duration::from_millis(50);
        opts.open_timeout = Duration::from_millis(3000);
        let mut switch = SerialEnergySwitch::open(opts).unwrap();
        assert_eq!(switch.state().unwrap(), None);
        assert_eq!(switch.fault(), None);
    }
    // A board that never answers: a clear error once the open timeout has passed.
    let sim = Sim::start(&["--boot-ms", "60000"]);
    let mut opts = options(&sim.path, Protocol::Safe);
    opts.reply_timeout = Duration::from_millis(50);
    opts.open_timeout = Duration::from_millis(200);
    let error = SerialEnergySwitch::open(opts).unwrap_err();
    assert!(matches!(error, DeviceError::Timeout { .. }), "{error:?}");
    assert!(error.to_string().contains(&sim.path), "{error}");
}

#[test]
fn bad_options_are_named() {
    let mut opts = SerialOptions::new("/dev/null-energy", Protocol::Safe);
    opts.watchdog = Duration::from_millis(5);
    let error = SerialEnergySwitch::open(opts).unwrap_err().to_string();
    assert!(error.contains("watchdog") && error.contains("5 ms"), "{error}");
    let error = SerialEnergySwitch::open(SerialOptions::new("/nonexistent/ttyACM9", Protocol::Safe))
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("/nonexistent/ttyACM9") && error.contains("cannot open"),
        "{error}"
    );
    assert_eq!("safe".parse::<Protocol>(), Ok(Protocol::Safe));
    assert!("fast".parse::<Protocol>().unwrap_err().contains("\"fast\""));
}
