//! Energy is delivered, logged and marked only when it is on AND the tip touches tissue.

use devices::{wait_while_busy, Arm, Clock, DeviceError, EnergyMode, EnergySwitch};
use geometry::Vector3;
use sim::robot::{SimArm, SimArmConfig, SimClock, SimEnergyConfig, SimEnergySwitch};

const DT_S: f64 = 0.001;

fn switch() -> SimEnergySwitch {
    SimEnergySwitch::new(SimEnergyConfig::default()).unwrap()
}

/// Ticks `n` times from `*t_s`, with the tip at `tip(k)` and distance `dist(k)`.
fn ticks(
    energy: &mut SimEnergySwitch,
    t_s: &mut f64,
    n: usize,
    tip: impl Fn(usize) -> Vector3<f64>,
    dist: impl Fn(usize) -> f64,
) {
    for k in 0..n {
        energy.tick(*t_s, tip(k), dist(k));
        *t_s += DT_S;
    }
}

#[test]
fn nothing_is_delivered_with_energy_off_or_out_of_contact() {
    let mut energy = switch();
    let tip = |_| Vector3::new(0.01, 0.02, 0.1);
    let mut t = 0.0;
    ticks(&mut energy, &mut t, 500, tip, |_| 0.0);
    assert!(energy.deliveries().is_empty() && energy.marks().is_empty());
    assert_eq!(energy.on_s(), 0.0);

    energy.set(Some(EnergyMode::Monopolar)).unwrap();
    assert_eq!(energy.state().unwrap(), Some(EnergyMode::Monopolar));
    ticks(&mut energy, &mut t, 500, tip, |_| 0.0011);
    ticks(&mut energy, &mut t, 10, tip, |_| f64::NAN);
    assert!(energy.deliveries().is_empty() && energy.marks().is_empty());
    // the last tick's sample is counted once the next tick closes its interval
    assert!((energy.on_s() - 0.509).abs() < 1e-9, "{}", energy.on_s());
    assert_eq!(energy.delivering_s(), 0.0);

    // exactly at the contact distance counts
    ticks(&mut energy, &mut t, 2, tip, |_| 0.001);
    assert_eq!(energy.deliveries().len(), 1);
}

#[test]
fn deliveries_are_merged_per_contact_with_true_position_and_duration() {
    let mut energy = switch();
    energy.set(Some(EnergyMode::Monopolar)).unwrap();
    let at = Vector3::new(0.01, -0.02, 0.12);
    let mut t = 0.0;
    // 100 ticks above, 200 in contact, 100 above, 50 in contact (pressed in), 10 above
    ticks(&mut energy, &mut t, 100, |_| at, |_| 0.004);
    ticks(&mut energy, &mut t, 200, |_| at, |_| 0.0005);
    ticks(&mut energy, &mut t, 100, |_| at, |_| 0.004);
    ticks(&mut energy, &mut t, 50, |_| at, |_| -0.0002);
    ticks(&mut energy, &mut t, 10, |_| at, |_| 0.004);
    let d = energy.deliveries();
    assert_eq!(d.len(), 2, "{d:?}");
    assert!((d[0].start_s - 0.1).abs() < 1e-9 && (d[0].duration_s - 0.2).abs() < 1e-9);
    assert!((d[1].start_s - 0.4).abs() < 1e-9 && (d[1].duration_s - 0.05).abs() < 1e-9);
    for delivery in d {
        assert!((Vector3::from(delivery.position_tissue) - at).norm() < 1e-12);
        assert_eq!(delivery.mode, EnergyMode::Monopolar);
        assert_eq!(delivery.path_length_m, 0.0);
    }
    assert!((energy.delivering_s() - 0.25).abs() < 1e-9);
    assert!((energy.on_s() - 0.459).abs() < 1e-9);
    // a stationary touch leaves one mark per contact, grown by its dwell
    let marks = energy.marks();
    assert_eq!(marks.len(), 2);
    let c = energy.config();
    let grown = |dwell: f64, dist: f64| {
        (c.mark_radius_m + c.spread_m_per_sqrt_s * dwell.sqrt()).min(c.max_mark_radius_m) + dist
    };
    assert!((marks[0].dwell_s - 0.2).abs() < 1e-9);
    assert!((marks[0].radius_m - grown(0.2, 0.0005)).abs() < 1e-9, "{marks:?}");
    assert!((marks[1].radius_m - grown(0.05, 0.0)).abs() < 1e-9, "{marks:?}");

    // switching mode while in contact starts a new delivery
    energy.set(Some(EnergyMode::Bipolar)).unwrap();
    ticks(&mut energy, &mut t, 20, |_| at, |_| 0.0);
    energy.set(Some(EnergyMode::Monopolar)).unwrap();
    ticks(&mut energy, &mut t, 20, |_| at, |_| 0.0);
    energy.set(None).unwrap();
    ticks(&mut energy, &mut t, 5, |_| at, |_| 0.0);
    let modes: Vec<_> = energy.deliveries().iter().map(|d| d.mode).collect();
    use EnergyMode::{Bipolar, Monopolar};
    assert_eq!(modes, [Monopolar, Monopolar, Bipolar, Monopolar]);
    assert!((energy.deliveries()[3].duration_s - 0.02).abs() < 1e-9);
}

#[test]
fn a_moving_stroke_is_one_delivery_with_a_trail_of_marks() {
    let mut energy = switch();
    energy.set(Some(EnergyMode::Monopolar)).unwrap();
    // 10 mm/s along x for 0.5 s on the surface
    let tip = |k: usize| Vector3::new(0.010 * k as f64 * DT_S, 0.0, 0.1);
    let mut t = 0.0;
    ticks(&mut energy, &mut t, 501, tip, |_| 0.0);
    ticks(&mut energy, &mut t, 1, tip, |_| 0.01);
    let d = energy.deliveries();
    assert_eq!(d.len(), 1);
    assert!((d[0].path_length_m - 0.005).abs() < 1e-9, "{}", d[0].path_length_m);
    assert!(
        (d[0].position_tissue[0] - 0.0025).abs() < 1e-9,
        "mean position {:?}",
        d[0].position_tissue
    );
    assert!((d[0].duration_s - 0.501).abs() < 1e-9);
    let marks = energy.marks();
    let spacing = 0.5 * energy.config().mark_radius_m;
    assert!(marks.len() >= 9 && marks.len() <= 11, "{} marks", marks.len());
    for pair in marks.windows(2) {
        let gap = (Vector3::from(pair[1].center_tissue) - Vector3::from(pair[0].center_tissue)).norm();
        assert!(gap <= spacing + 1e-4, "{gap}");
    }
    let dwell: f64 = marks.iter().map(|m| m.dwell_s).sum();
    assert!((dwell - 0.501).abs() < 1e-9);
}

#[test]
fn a_faulted_switch_stays_off() {
    let mut energy = switch();
    energy.set(Some(EnergyMode::Bipolar)).unwrap();
    energy.inject_fault("generator alarm");
    assert_eq!(energy.state().unwrap(), None);
    assert_eq!(energy.fault().as_deref(), Some("generator alarm"));
    assert!(matches!(
        energy.set(Some(EnergyMode::Monopolar)),
        Err(DeviceError::Fault { .. })
    ));
    energy.set(None).unwrap();
    let mut t = 0.0;
    ticks(&mut energy, &mut t, 100, |_| Vector3::zeros(), |_| 0.0);
    assert!(energy.deliveries().is_empty());
    energy.clear_fault();
    energy.set(Some(EnergyMode::Monopolar)).unwrap();
    ticks(&mut energy, &mut t, 100, |_| Vector3::zeros(), |_| 0.0);
    assert_eq!(energy.deliveries().len(), 1);
    assert!(SimEnergySwitch::new(SimEnergyConfig {
        contact_distance_m: f64::NAN,
        ..SimEnergyConfig::default()
    })
    .is_err());
}

#[test]
fn the_arm_touching_a_plane_delivers_at_its_true_tip() {
    // The hook goes down through a plane 20 mm below its start; the log holds the true tip
    // position, which nominal FK of the readings would place elsewhere.
    let clock = SimClock::new();
    let config = SimArmConfig::psm("PSM1", 31);
    let nominal = config.nominal_model();
    let mut arm = SimArm::new(config, clock.clone()).unwrap();
    arm.enable().unwrap();
    arm.home().unwrap();
    wait_while_busy(&mut arm, &clock, 0.01, 10.0).unwrap();
    let q_top = [0.2, -0.1, 0.1, 0.0, 0.0, 0.0];
    arm.move_jp(&q_top).unwrap();
    wait_while_busy(&mut arm, &clock, 0.01, 10.0).unwrap();
    clock.advance(0.3);
    let plane_z = arm.true_tip_pose().translation.z - 0.02;
    let mut energy = switch();
    energy.set(Some(EnergyMode::Monopolar)).unwrap();
    arm.move_jp(&[0.2, -0.1, 0.13, 0.0, 0.0, 0.0]).unwrap();
    let mut first_contact_s = None;
    for _ in 0..1500 {
        clock.advance(DT_S);
        let tip_tissue = arm.true_tip_pose().translation;
        let distance = tip_tissue.z - plane_z;
        if distance <= 0.001 && first_contact_s.is_none() {
            first_contact_s = Some(clock.now_s());
        }
        energy.tick(clock.now_s(), tip_tissue, distance);
    }
    let d = energy.deliveries();
    assert_eq!(d.len(), 1, "{d:?}");
    assert_eq!(Some(d[0].start_s), first_contact_s);
    assert!(d[0].position_tissue[2] < plane_z + 0.001);
    let q = arm.measured_js().unwrap().position;
    let nominal_tip = nominal.fk(&q).translation;
    let last_mark = energy.marks().last().unwrap().center_tissue;
    let true_tip = arm.true_tip_pose().translation;
    assert!((Vector3::from(last_mark) - true_tip).norm() < 0.0006);
    assert!((nominal_tip - true_tip).norm() > 0.002);
}
