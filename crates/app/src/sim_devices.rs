//! The simulated world as the procedure drives it: its devices behind the devices traits
//! ([`crate::procedure::Devices`]) and its ground truth behind
//! [`crate::procedure::GroundTruth`], which only the report reads.
//!
//! The simulated endoscope is both a camera (the loop's) and the keeper of the scene's truth
//! (the report's), so the two share it: a run is one thread, and each borrow lasts one call.

use std::cell::RefCell;
use std::rc::Rc;

use devices::{DeviceError, EnergySwitch, StereoCamera, StereoFrame};
use geometry::{Pose, Vector3};
use sim::world::{SharedArm, SharedEnergy, SimCamera, SimWorld};

use crate::procedure::{Devices, GroundTruth, TrueMark};

/// The simulated endoscope, shared between the loop and the truth.
struct SharedCamera(Rc<RefCell<SimCamera>>);

impl StereoCamera for SharedCamera {
    fn name(&self) -> &str {
        "simulated endoscope"
    }
    fn capture(&mut self) -> Result<StereoFrame, DeviceError> {
        self.0.borrow_mut().capture()
    }
}

/// What the simulator knows and the loop may not.
pub struct SimTruth {
    camera: Rc<RefCell<SimCamera>>,
    energy: SharedEnergy,
    clock: devices::SimClock,
}

impl GroundTruth for SimTruth {
    fn tip_sim(&mut self) -> Option<Vector3<f64>> {
        let mut camera = self.camera.borrow_mut();
        let tip = camera.tip_in_tissue()?;
        Some(camera.g_tissue_c().inverse().transform_point(&tip))
    }
    fn g_tissue_sim(&mut self) -> Pose {
        self.camera.borrow_mut().g_tissue_c()
    }
    fn boundary_sim(&self) -> Vec<[f64; 3]> {
        self.camera
            .borrow()
            .truth()
            .map(|t| t.boundary.xyz_c.clone())
            .unwrap_or_default()
    }
    fn let_time_pass(&mut self, dt_s: f64) {
        self.clock.advance(dt_s);
        self.camera.borrow_mut().tick_energy();
    }
    fn energy_off(&mut self) -> bool {
        self.camera.borrow_mut().tick_energy();
        self.energy.with(|e| matches!(EnergySwitch::state(e), Ok(None)))
    }
    fn energy_marks(&mut self) -> (Vec<TrueMark>, f64) {
        // One more tick so the switch logs the last interval.
        self.camera.borrow_mut().tick_energy();
        let camera = self.camera.borrow();
        self.energy.with(|e| {
            let marks = e
                .marks()
                .iter()
                .map(|m| {
                    let [x, y, z] = m.center_tissue;
                    TrueMark {
                        center_tissue: m.center_tissue,
                        dwell_s: m.dwell_s,
                        height_m: camera.scene().shape.distance_to_surface(x, y, z),
                    }
                })
                .collect();
            (marks, e.on_s())
        })
    }
}

/// A simulated world's PSM, endoscope, energy switch and clock, and its truth.
pub struct SimDevices {
    camera: SharedCamera,
    psm: SharedArm,
    energy: SharedEnergy,
    clock: devices::SimClock,
    truth: SimTruth,
}

impl SimDevices {
    /// The world's devices, with `psm` (the world's, made ready) as the arm.
    pub fn new(world: SimWorld, psm: SharedArm) -> SimDevices {
        let SimWorld {
            camera, energy, clock, ..
        } = world;
        let camera = Rc::new(RefCell::new(camera));
        SimDevices {
            camera: SharedCamera(camera.clone()),
            psm,
            energy: energy.clone(),
            clock: clock.clone(),
            truth: SimTruth { camera, energy, clock },
        }
    }

    /// The devices for the procedure and the truth for its report.
    pub fn split(&mut self) -> (Devices<'_>, &mut SimTruth) {
        let SimDevices {
            camera,
            psm,
            energy,
            clock,
            truth,
        } = self;
        (
            Devices {
                camera,
                psm,
                energy,
                clock,
            },
            truth,
        )
    }
}
