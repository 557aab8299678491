//! The simulated energy switch, and what energy does to tissue: every delivery (energy on with
//! the hook tip within contact distance of the tissue surface) is logged with its true 3D
//! position and duration, and leaves cautery marks the renderer draws darker.
//!
//! The switch knows nothing about the scene: whoever owns the world calls
//! [`SimEnergySwitch::tick`] with the time, the true tip position in the tissue's frame (the
//! world's when the tissue is still: a mark stays where it was burnt on tissue that moves)
//! and the tip's distance to the tissue surface. Ticks are samples: the state seen at one tick holds
//! until the next.

use devices::{DeviceError, EnergyMode, EnergySwitch};
use geometry::Vector3;
use serde::{Deserialize, Serialize};

/// How deliveries are detected and how marks grow.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimEnergyConfig {
    pub name: String,
    /// The tip delivers energy when it is at most this far from the surface, metres.
    pub contact_distance_m: f64,
    /// Radius of a mark left by a brief touch, metres.
    pub mark_radius_m: f64,
    /// Thermal spread: a mark's radius grows by this much times the square root of the time
    /// energy dwelt on it (m / sqrt(s)). A simple model of our choosing, not a measurement.
    pub spread_m_per_sqrt_s: f64,
    /// Largest radius a mark grows to, metres.
    pub max_mark_radius_m: f64,
}

impl Default for SimEnergyConfig {
    fn default() -> Self {
        Self {
            name: "energy".into(),
            contact_distance_m: 0.001,
            mark_radius_m: 0.001,
            spread_m_per_sqrt_s: 0.0015,
            max_mark_radius_m: 0.003,
        }
    }
}

/// One continuous delivery: energy on and the tip in contact, tick after tick, in one mode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Delivery {
    pub start_s: f64,
    pub duration_s: f64,
    /// Mean true tip position over the delivery's ticks, tissue frame.
    pub position_tissue: [f64; 3],
    /// Distance the tip travelled while delivering, metres.
    pub path_length_m: f64,
    pub mode: EnergyMode,
}

/// A cauterised spot: tissue within `radius_m` of `center_tissue` renders darker from then on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CauteryMark {
    /// True tip position where the mark was made, tissue frame.
    pub center_tissue: [f64; 3],
    /// Includes the tip's distance to the surface, so the mark reaches the surface.
    pub radius_m: f64,
    /// Time energy dwelt on this mark, seconds.
    pub dwell_s: f64,
    pub mode: EnergyMode,
}

/// The sample seen at the last tick.
#[derive(Clone, Debug, PartialEq)]
struct Sample {
    t_s: f64,
    tip_tissue: Vector3<f64>,
    active: Option<EnergyMode>,
    delivering: bool,
}

/// The delivery in progress: running sums behind its mean position.
#[derive(Clone, Debug, PartialEq)]
struct Open {
    sum_tissue: Vector3<f64>,
    ticks: usize,
    /// Distance to the surface at the current mark's closest approach.
    mark_distance_m: f64,
}

/// A simulated energy switch that logs where it delivers. See the module documentation.
#[derive(Clone, Debug)]
pub struct SimEnergySwitch {
    config: SimEnergyConfig,
    active: Option<EnergyMode>,
    fault: Option<String>,
    last: Option<Sample>,
    open: Option<Open>,
    deliveries: Vec<Delivery>,
    marks: Vec<CauteryMark>,
    on_s: f64,
    delivering_s: f64,
}

impl SimEnergySwitch {
    pub fn new(config: SimEnergyConfig) -> Result<Self, DeviceError> {
        for (field, v) in [
            ("contact_distance_m", config.contact_distance_m),
            ("mark_radius_m", config.mark_radius_m),
            ("spread_m_per_sqrt_s", config.spread_m_per_sqrt_s),
            ("max_mark_radius_m", config.max_mark_radius_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(DeviceError::Config {
                    device: config.name.clone(),
                    field: field.into(),
                    message: format!("{v} must be finite and >= 0"),
                });
            }
        }
        Ok(Self {
            config,
            active: None,
            fault: None,
            last: None,
            open: None,
            deliveries: vec![],
            marks: vec![],
            on_s: 0.0,
            delivering_s: 0.0,
        })
    }

    pub fn config(&self) -> &SimEnergyConfig {
        &self.config
    }

    /// Fault injection: the switch turns energy off and refuses to turn it on until
    /// [`SimEnergySwitch::clear_fault`].
    pub fn inject_fault(&mut self, reason: impl Into<String>) {
        self.fault = Some(reason.into());
        self.active = None;
    }

    pub fn clear_fault(&mut self) {
        self.fault = None;
    }

    /// Samples the world at `now_s`: the true tip position `tip_tissue` (tissue frame) and its
    /// distance to the tissue surface (negative inside the tissue; NaN for "no surface").
    /// Call it every physics or camera tick, with non-decreasing times.
    pub fn tick(&mut self, now_s: f64, tip_tissue: Vector3<f64>, surface_distance_m: f64) {
        // The interval since the last tick is attributed to the last tick's sample.
        if let Some(last) = &self.last {
            let dt = (now_s - last.t_s).max(0.0);
            if last.active.is_some() {
                self.on_s += dt;
            }
            if last.delivering {
                self.delivering_s += dt;
                if let Some(d) = self.deliveries.last_mut() {
                    d.duration_s = now_s - d.start_s;
                }
                if let Some(mark) = self.marks.last_mut() {
                    mark.dwell_s += dt;
                }
                self.refresh_mark_radius();
            }
        }
        let delivering = self.active.is_some()
            && surface_distance_m.is_finite()
            && surface_distance_m <= self.config.contact_distance_m;
        match (delivering, self.active) {
            (true, Some(mode)) => self.deliver(now_s, tip_tissue, surface_distance_m.max(0.0), mode),
            _ => self.open = None,
        }
        self.refresh_mark_radius();
        self.last = Some(Sample {
            t_s: now_s,
            tip_tissue,
            active: self.active,
            delivering,
        });
    }

    fn deliver(&mut self, now_s: f64, tip_tissue: Vector3<f64>, distance_m: f64, mode: EnergyMode) {
        let continues = self.open.is_some() && self.deliveries.last().is_some_and(|d| d.mode == mode);
        if !continues {
            self.deliveries.push(Delivery {
                start_s: now_s,
                duration_s: 0.0,
                position_tissue: tip_tissue.into(),
                path_length_m: 0.0,
                mode,
            });
            self.open = Some(Open {
                sum_tissue: Vector3::zeros(),
                ticks: 0,
                mark_distance_m: distance_m,
            });
            self.push_mark(tip_tissue, mode);
        } else if let (Some(last), Some(d)) = (&self.last, self.deliveries.last_mut()) {
            d.path_length_m += (tip_tissue - last.tip_tissue).norm();
        }
        let spacing_m = 0.5 * self.config.mark_radius_m;
        let moved_off = self
            .marks
            .last()
            .is_none_or(|m| (Vector3::from(m.center_tissue) - tip_tissue).norm() > spacing_m);
        if continues && moved_off {
            self.push_mark(tip_tissue, mode);
            if let Some(open) = &mut self.open {
                open.mark_distance_m = distance_m;
            }
        }
        if let (Some(open), Some(d)) = (&mut self.open, self.deliveries.last_mut()) {
            open.sum_tissue += tip_tissue;
            open.ticks += 1;
            open.mark_distance_m = open.mark_distance_m.min(distance_m);
            d.position_tissue = (open.sum_tissue / open.ticks as f64).into();
        }
    }

    fn push_mark(&mut self, tip_tissue: Vector3<f64>, mode: EnergyMode) {
        self.marks.push(CauteryMark {
            center_tissue: tip_tissue.into(),
            radius_m: self.config.mark_radius_m,
            dwell_s: 0.0,
            mode,
        });
    }

    /// Radius of the mark under the tip: footprint grown by dwell, plus the tip's distance.
    fn refresh_mark_radius(&mut self) {
        let (Some(open), Some(mark)) = (&self.open, self.marks.last_mut()) else {
            return;
        };
        let c = &self.config;
        let footprint = (c.mark_radius_m + c.spread_m_per_sqrt_s * mark.dwell_s.sqrt()).min(c.max_mark_radius_m);
        mark.radius_m = footprint.max(c.mark_radius_m) + open.mark_distance_m;
    }

    /// Every delivery so far, in time order; the last one may still be going on.
    pub fn deliveries(&self) -> &[Delivery] {
        &self.deliveries
    }

    /// Cautery marks so far, in the order they were made.
    pub fn marks(&self) -> &[CauteryMark] {
        &self.marks
    }

    /// Total time energy was on, seconds (on but not delivering is energy in the air).
    pub fn on_s(&self) -> f64 {
        self.on_s
    }

    /// Total time energy was delivered into tissue, seconds.
    pub fn delivering_s(&self) -> f64 {
        self.delivering_s
    }
}

impl EnergySwitch for SimEnergySwitch {
    fn name(&self) -> &str {
        &self.config.name
    }

    fn set(&mut self, mode: Option<EnergyMode>) -> Result<(), DeviceError> {
        if mode.is_some() {
            if let Some(reason) = &self.fault {
                return Err(DeviceError::Fault {
                    device: self.config.name.clone(),
                    reason: reason.clone(),
                });
            }
        }
        self.active = mode;
        Ok(())
    }

    fn state(&mut self) -> Result<Option<EnergyMode>, DeviceError> {
        Ok(self.active)
    }

    fn fault(&mut self) -> Option<String> {
        self.fault.clone()
    }
}
