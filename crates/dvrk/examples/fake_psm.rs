//! Serves the simulator's PSM1 on dVRK's CRTK topics for a while, so that other ROS 2 / DDS
//! tools can be pointed at it. Run it inside a loopback-only network namespace, e.g.
//!
//! ```text
//! unshare --net -- sh -c 'ip link set lo up && exec cargo run -p dissect-dvrk --example fake_psm -- 0 20'
//! ```
//!
//! Arguments: domain id (default 0) and seconds to serve (default 10).

use std::time::{Duration, Instant};

use devices::SimClock;
use dvrk::serve::ArmServer;
use dvrk::DvrkArmConfig;
use sim::robot::{SimArm, SimArmConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let domain_id: u16 = args.next().map(|a| a.parse()).transpose()?.unwrap_or(0);
    let serve_s: f64 = args.next().map(|a| a.parse()).transpose()?.unwrap_or(10.0);
    let clock = SimClock::new();
    let mut config = SimArmConfig::psm("PSM1", 7);
    config.initial_q = vec![0.3, -0.2, 0.05, 0.1, 0.0, 0.0];
    let arm = SimArm::new(config, clock.clone())?;
    let mut node = ArmServer::new(
        arm,
        DvrkArmConfig {
            domain_id,
            ..DvrkArmConfig::psm("PSM1")
        },
    )?;
    let start = Instant::now();
    let mut reported = 0;
    while start.elapsed().as_secs_f64() < serve_s {
        clock.advance(0.01);
        node.step()?;
        for e in &node.errors()[reported..] {
            eprintln!("refused: {e}");
        }
        reported = node.errors().len();
        std::thread::sleep(Duration::from_millis(10));
    }
    Ok(())
}
