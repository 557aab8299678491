//! Placing the endoscope and the instrument in a scene from arms' TRUE kinematics.
//!
//! The left rectified camera pose comes from the ECM: `g_wc = g_w_ecm * fk_ecm(q) * g_ec`,
//! where `g_ec` turns dVRK's camera convention (x left, y up, z away) into ours (x right,
//! y down, z forward) and moves to the left lens. A setup draws a desired view from its seed
//! and places the arm bases so that the arms, at their drawn joint readings, produce it.

use geometry::{so3_exp, Pose, Vector3};
use kinematics::PoeModel;
use nalgebra::Matrix3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::instrument::{Instrument, InstrumentKind, PartMaterial};
use crate::scene::Scene;

/// How far above the tissue a randomly placed end effector is at least (it may touch, not
/// go in).
const END_EFFECTOR_CLEARANCE_M: f64 = 0.0005;

/// The left rectified camera in the ECM's tip frame E.
pub fn g_ec(baseline_m: f64) -> Pose {
    Pose::new(
        Matrix3::new(-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0),
        Vector3::new(0.5 * baseline_m, 0.0, 0.0),
    )
}

/// The rotation taking unit vector `a` onto unit vector `b` (the shortest one).
fn rotation_between(a: &Vector3<f64>, b: &Vector3<f64>) -> Matrix3<f64> {
    let axis = a.cross(b);
    let s = axis.norm();
    let c = a.dot(b);
    if s < 1e-12 {
        if c > 0.0 {
            return Matrix3::identity();
        }
        let (perp, _) = geometry::tangent_basis(a);
        return so3_exp(&(perp * std::f64::consts::PI));
    }
    so3_exp(&(axis / s * s.atan2(c)))
}

/// An arm placed in the world: its true model, base pose and joint readings.
#[derive(Clone, Debug)]
pub struct PlacedArm {
    pub true_model: PoeModel,
    pub g_wb: Pose,
    pub q: Vec<f64>,
}

/// A drawn scene setup: the ECM holding the camera, and optionally a PSM with an instrument.
#[derive(Clone, Debug)]
pub struct Setup {
    pub ecm: PlacedArm,
    pub psm: Option<(InstrumentKind, PlacedArm, f64)>,
    pub baseline_m: f64,
}

/// Options of [`Setup::draw`].
#[derive(Clone, Debug, PartialEq)]
pub struct SetupOptions {
    /// Camera distance to the tissue at the image centre, metres (drawn in this range).
    pub distance_m: (f64, f64),
    /// Where the instrument tip is aimed, as a fraction of the half field of view (1 = edge).
    pub tip_spread: f64,
}

impl Default for SetupOptions {
    fn default() -> Self {
        Self {
            distance_m: (0.065, 0.09),
            tip_spread: 0.5,
        }
    }
}

impl Setup {
    /// Draws a camera view of `scene` and an instrument pose (if a PSM is given) from `seed`,
    /// and places the arms (with their TRUE models) so that they produce them.
    pub fn draw(
        scene: &Scene,
        ecm_true: &PoeModel,
        psm_true: Option<(InstrumentKind, &PoeModel)>,
        baseline_m: f64,
        fov_half_tan: (f64, f64),
        options: &SetupOptions,
        seed: u64,
    ) -> Setup {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0005_E70F);
        // Camera: above a point near the boundary, looking down with a little tilt and roll.
        let along = rng.random_range(-0.01..0.01);
        let [bx, by, _] = scene.shape.boundary_point(along);
        let (cx, cy) = (
            bx + rng.random_range(-0.006..0.006),
            by + rng.random_range(-0.006..0.006),
        );
        let ground = scene.shape.height(cx, cy);
        let distance = rng.random_range(options.distance_m.0..options.distance_m.1);
        let look_down = Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
        let tilt = so3_exp(&Vector3::new(
            rng.random_range(-0.15..0.15),
            rng.random_range(-0.15..0.15),
            0.0,
        ));
        let roll = so3_exp(&Vector3::new(0.0, 0.0, rng.random_range(-0.5..0.5)));
        let rotation = tilt * look_down * roll;
        let centre = Vector3::new(cx, cy, ground);
        let g_wc = Pose::new(rotation, centre - rotation.column(2) * distance);

        let ecm_true = ecm_true.clone();
        let q_ecm = vec![
            rng.random_range(-0.3..0.3),
            rng.random_range(-0.3..0.3),
            rng.random_range(0.06..0.12),
            rng.random_range(-0.3..0.3),
        ];
        let g_be = ecm_true.fk(&q_ecm);
        let g_w_ecm = g_wc * (g_be * g_ec(baseline_m)).inverse();
        let ecm = PlacedArm {
            true_model: ecm_true,
            g_wb: g_w_ecm,
            q: q_ecm,
        };

        let psm = psm_true.map(|(kind, model)| {
            let model = model.clone();
            let lim = &model.limits;
            let q: Vec<f64> = (0..6)
                .map(|i| {
                    let (lo, hi) = (lim.lower[i], lim.upper[i]);
                    match i {
                        2 => rng.random_range(0.09..0.16),
                        3 => rng.random_range(-1.5..1.5),
                        _ => rng.random_range(0.6 * lo..0.6 * hi),
                    }
                })
                .collect();
            let jaw = match kind {
                InstrumentKind::Pch => 0.0,
                _ => rng.random_range(0.0..0.8),
            };
            // Aim the tip at a point in view, a few millimetres above the tissue.
            let fu = rng.random_range(-1.0..1.0) * options.tip_spread * fov_half_tan.0;
            let fv = rng.random_range(-1.0..1.0) * options.tip_spread * fov_half_tan.1;
            let ray_w = rotation * Vector3::new(fu, fv, 1.0);
            let mut t = distance;
            for _ in 0..20 {
                let p = g_wc.translation + ray_w * t;
                let dz = p.z - scene.shape.height(p.x, p.y);
                t += dz / (-ray_w.z).max(0.2) * 0.8;
            }
            let hit = g_wc.translation + ray_w * t;
            let target = hit + Vector3::new(0.0, 0.0, rng.random_range(0.002..0.008));
            // Shaft direction: coming down from the side, 25-60 degrees from vertical.
            let azimuth: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let polar: f64 = rng.random_range(0.45..1.05);
            let shaft_w = Vector3::new(polar.sin() * azimuth.cos(), polar.sin() * azimuth.sin(), -polar.cos());
            let rcm = model.rcm_point().expect("a PSM has an RCM");
            let end = model.shaft_end_point(&q).expect("a PSM has a shaft");
            let shaft_b = (end - rcm).normalize();
            let spin = so3_exp(&(shaft_w * rng.random_range(-3.1..3.1)));
            let r_wb = spin * rotation_between(&shaft_b, &shaft_w);
            let tip_b = model.clone().with_tip_offset(Pose::identity()).fk(&q).translation;
            let mut g_wb = Pose::new(r_wb, target - r_wb * tip_b);
            // The wrist is aimed a few millimetres above the tissue, but jaws or a hook
            // pointing down from there would go into it, which no real instrument does (and
            // no image can show): lift the arm until the end effector clears the surface.
            if let Some(instrument) = Instrument::from_arm(kind, &model, &q, &g_wb, jaw) {
                let clearance = instrument
                    .parts
                    .iter()
                    .filter(|part| part.material == PartMaterial::Metal)
                    .flat_map(|part| [(part.a, part.radius_m), (part.b, part.radius_m)])
                    .map(|(p, r)| p.z - r - scene.shape.height(p.x, p.y))
                    .fold(f64::INFINITY, f64::min);
                if clearance < END_EFFECTOR_CLEARANCE_M {
                    g_wb.translation.z += END_EFFECTOR_CLEARANCE_M - clearance;
                }
            }
            (
                kind,
                PlacedArm {
                    true_model: model,
                    g_wb,
                    q,
                },
                jaw,
            )
        });
        Setup { ecm, psm, baseline_m }
    }

    /// The left rectified camera pose from the ECM's true kinematics.
    pub fn g_wc(&self) -> Pose {
        self.ecm.g_wb * self.ecm.true_model.fk(&self.ecm.q) * g_ec(self.baseline_m)
    }
}

/// A slow periodic displacement of the whole tissue (off by default), so that later work can
/// track a moving boundary.
#[derive(Clone, Debug, PartialEq)]
pub struct TissueMotion {
    pub amplitude_m: [f64; 3],
    pub period_s: f64,
}

impl TissueMotion {
    /// Pose of the tissue in the world at time `t_s`.
    pub fn g_w_tissue(&self, t_s: f64) -> Pose {
        let s = (std::f64::consts::TAU * t_s / self.period_s).sin();
        Pose::from_translation(Vector3::new(self.amplitude_m[0], self.amplitude_m[1], self.amplitude_m[2]) * s)
    }
}

/// Everything that defines a simulated world.
#[derive(Clone, Debug)]
pub struct WorldOptions {
    pub scene: crate::scene::SceneKind,
    pub seed: u64,
    pub rig: crate::camera::RigOptions,
    /// The tissue map; `None` chooses one fine enough for the rig.
    pub scene_options: Option<crate::scene::SceneOptions>,
    pub instrument: Option<InstrumentKind>,
    pub setup: SetupOptions,
    pub render: crate::render::RenderOptions,
    pub motion: Option<TissueMotion>,
    pub energy: crate::robot::SimEnergyConfig,
}

impl WorldOptions {
    pub fn new(scene: crate::scene::SceneKind, seed: u64) -> Self {
        Self {
            scene,
            seed,
            rig: crate::camera::RigOptions::default(),
            scene_options: None,
            instrument: Some(InstrumentKind::Pch),
            setup: SetupOptions::default(),
            render: crate::render::RenderOptions::default(),
            motion: None,
            energy: crate::robot::SimEnergyConfig::default(),
        }
    }
}

/// A tissue map fine enough for a rig (one grid step per 2 pixels at 80 mm, at most 0.25 mm)
/// covering what the
/// camera at `g_wc` sees (render margin included) plus 15 mm for motion.
pub fn scene_options_for(
    rig: &crate::camera::StereoRig,
    scene: &Scene,
    g_wc: &Pose,
    render: &crate::render::RenderOptions,
) -> crate::scene::SceneOptions {
    let k = &rig.rectified;
    let margin = render.margin_frac as f64 * rig.width as f64 + 2.0;
    let (u0, v0) = (-margin, -margin);
    let (u1, v1) = (rig.width as f64 + margin, rig.height as f64 + margin);
    let ground = scene.shape.height(g_wc.translation.x, g_wc.translation.y) - 0.03;
    let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for (u, v) in [(u0, v0), (u1, v0), (u0, v1), (u1, v1), (k.cx, k.cy)] {
        let ray = g_wc.rotation * Vector3::new((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0);
        // Where the ray meets a plane below the tissue (capped for near-horizontal rays).
        let t = ((g_wc.translation.z - ground) / (-ray.z).max(0.2)).min(0.3);
        let p = g_wc.translation + ray * t;
        x0 = x0.min(p.x);
        y0 = y0.min(p.y);
        x1 = x1.max(p.x);
        y1 = y1.max(p.y);
    }
    let pad = 0.015;
    crate::scene::SceneOptions {
        centre_m: [0.5 * (x0 + x1), 0.5 * (y0 + y1)],
        half_extent_m: [0.5 * (x1 - x0) + pad, 0.5 * (y1 - y0) + pad],
        // Fine enough for the relief too: the ridge along the boundary is 1-2 mm wide.
        step_m: (2.0 * 0.08 / rig.rectified.fx).clamp(0.0001, 0.00025),
    }
}

type Shared<T> = std::sync::Arc<std::sync::Mutex<T>>;

fn lock<T>(shared: &Shared<T>) -> std::sync::MutexGuard<'_, T> {
    // A panic while holding the lock leaves the device as it was; keep using it.
    shared.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A simulated arm shared between the controller (through [`devices::Arm`]) and the camera
/// that draws it.
#[derive(Clone, Debug)]
pub struct SharedArm(Shared<crate::robot::SimArm>);

impl SharedArm {
    /// GROUND TRUTH access for metrics and tests.
    pub fn with<R>(&self, f: impl FnOnce(&mut crate::robot::SimArm) -> R) -> R {
        f(&mut lock(&self.0))
    }
}

impl devices::Arm for SharedArm {
    fn name(&self) -> &str {
        "simulated arm"
    }
    fn dof(&self) -> usize {
        lock(&self.0).dof()
    }
    fn measured_js(&mut self) -> Result<devices::JointState, devices::DeviceError> {
        lock(&self.0).measured_js()
    }
    fn setpoint_js(&mut self) -> Result<devices::JointState, devices::DeviceError> {
        lock(&self.0).setpoint_js()
    }
    fn servo_jp(&mut self, goal: &[f64]) -> Result<(), devices::DeviceError> {
        lock(&self.0).servo_jp(goal)
    }
    fn move_jp(&mut self, goal: &[f64]) -> Result<(), devices::DeviceError> {
        lock(&self.0).move_jp(goal)
    }
    fn operating_state(&mut self) -> Result<devices::OperatingState, devices::DeviceError> {
        lock(&self.0).operating_state()
    }
    fn enable(&mut self) -> Result<(), devices::DeviceError> {
        lock(&self.0).enable()
    }
    fn disable(&mut self) -> Result<(), devices::DeviceError> {
        lock(&self.0).disable()
    }
    fn home(&mut self) -> Result<(), devices::DeviceError> {
        lock(&self.0).home()
    }
    fn hold(&mut self) -> Result<(), devices::DeviceError> {
        lock(&self.0).hold()
    }
}

/// The simulated energy switch, shared between the controller and the world.
#[derive(Clone, Debug)]
pub struct SharedEnergy(Shared<crate::robot::SimEnergySwitch>);

impl SharedEnergy {
    /// GROUND TRUTH access (the delivery log) for metrics and tests.
    pub fn with<R>(&self, f: impl FnOnce(&mut crate::robot::SimEnergySwitch) -> R) -> R {
        f(&mut lock(&self.0))
    }
}

impl devices::EnergySwitch for SharedEnergy {
    fn name(&self) -> &str {
        "simulated energy switch"
    }
    fn set(&mut self, mode: Option<devices::EnergyMode>) -> Result<(), devices::DeviceError> {
        lock(&self.0).set(mode)
    }
    fn state(&mut self) -> Result<Option<devices::EnergyMode>, devices::DeviceError> {
        lock(&self.0).state()
    }
    fn fault(&mut self) -> Option<String> {
        lock(&self.0).fault()
    }
}

/// The simulated endoscope: renders what the arms' true states show, applies cautery to the
/// tissue, and keeps the ground truth of the last frame for metrics.
pub struct SimCamera {
    scene: Scene,
    rig: crate::camera::StereoRig,
    /// Computed on first use: datasets of rectified views never need them.
    maps: std::sync::OnceLock<crate::render::RawMaps>,
    ecm: SharedArm,
    g_w_ecm: Pose,
    psm: Option<(InstrumentKind, SharedArm, Pose, f64)>,
    energy: SharedEnergy,
    clock: devices::SimClock,
    render: crate::render::RenderOptions,
    motion: Option<TissueMotion>,
    /// Radius at which each energy mark was last applied to the tissue.
    applied_marks: Vec<f64>,
    truth: Option<crate::render::Frame>,
}

/// Everything a simulated run needs: the devices and the clock they share.
pub struct SimWorld {
    pub camera: SimCamera,
    pub ecm: SharedArm,
    pub psm: Option<SharedArm>,
    pub energy: SharedEnergy,
    pub clock: devices::SimClock,
}

impl SimWorld {
    /// Builds the world from `options`; deterministic in `options.seed`.
    pub fn new(options: &WorldOptions) -> Result<SimWorld, devices::DeviceError> {
        use crate::robot::{SimArm, SimArmConfig, SimEnergySwitch};
        let rig = crate::camera::StereoRig::new(&options.rig, options.seed);
        let mut scene = Scene::describe(options.scene, options.seed);
        let clock = devices::SimClock::new();
        let mut ecm_config = SimArmConfig::ecm("ECM", options.seed.wrapping_mul(3).wrapping_add(1));
        let mut psm_config = options.instrument.map(|kind| {
            let mut c = SimArmConfig::psm("PSM1", options.seed.wrapping_mul(3).wrapping_add(2));
            c.tool = kind.tool();
            c
        });
        let fov = (
            rig.width as f64 / 2.0 / rig.rectified.fx,
            rig.height as f64 / 2.0 / rig.rectified.fy,
        );
        let ecm_true = ecm_config.true_model();
        let psm_true = psm_config.as_ref().map(|c| c.true_model());
        let setup = Setup::draw(
            &scene,
            &ecm_true,
            options.instrument.zip(psm_true.as_ref()),
            rig.baseline_m,
            fov,
            &options.setup,
            options.seed,
        );
        let scene_options = match &options.scene_options {
            Some(o) => o.clone(),
            None => scene_options_for(&rig, &scene, &setup.g_wc(), &options.render),
        };
        scene.sample(&scene_options);
        ecm_config.initial_q = setup.ecm.q.clone();
        ecm_config.home_q = setup.ecm.q.clone();
        let ecm = SharedArm(std::sync::Arc::new(std::sync::Mutex::new(SimArm::new(
            ecm_config,
            clock.clone(),
        )?)));
        let psm = match (setup.psm.as_ref(), psm_config.as_mut()) {
            (Some((kind, placed, jaw)), Some(config)) => {
                config.initial_q = placed.q.clone();
                config.home_q = placed.q.clone();
                let arm = SharedArm(std::sync::Arc::new(std::sync::Mutex::new(SimArm::new(
                    config.clone(),
                    clock.clone(),
                )?)));
                Some((*kind, arm, placed.g_wb, *jaw))
            }
            _ => None,
        };
        let energy = SharedEnergy(std::sync::Arc::new(std::sync::Mutex::new(SimEnergySwitch::new(
            options.energy.clone(),
        )?)));
        let camera = SimCamera {
            maps: std::sync::OnceLock::new(),
            scene,
            rig,
            ecm: ecm.clone(),
            g_w_ecm: setup.ecm.g_wb,
            psm: psm.clone(),
            energy: energy.clone(),
            clock: clock.clone(),
            render: options.render.clone(),
            motion: options.motion.clone(),
            applied_marks: Vec::new(),
            truth: None,
        };
        Ok(SimWorld {
            camera,
            ecm,
            psm: psm.map(|(_, arm, _, _)| arm),
            energy,
            clock,
        })
    }
}

impl SimCamera {
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// The scene, to change it (e.g. cauterise by hand in tests).
    pub fn scene_mut(&mut self) -> &mut Scene {
        &mut self.scene
    }

    pub fn rig(&self) -> &crate::camera::StereoRig {
        &self.rig
    }

    /// The tissue's pose in the world now.
    fn g_w_tissue(&self) -> Pose {
        self.motion
            .as_ref()
            .map_or(Pose::identity(), |m| m.g_w_tissue(devices::Clock::now_s(&self.clock)))
    }

    /// GROUND TRUTH: the left rectified camera pose in the tissue frame, from the ECM's
    /// true kinematics.
    pub fn g_tissue_c(&mut self) -> Pose {
        let q = self
            .ecm
            .with(|arm| devices::Arm::measured_js(arm).map(|js| js.position));
        let q = q.unwrap_or_else(|_| self.ecm.with(|arm| arm.config().initial_q.clone()));
        let g_wc = self.g_w_ecm * self.ecm.with(|arm| arm.true_model().fk(&q)) * g_ec(self.rig.baseline_m);
        self.g_w_tissue().inv_mul(&g_wc)
    }

    /// GROUND TRUTH: the PSM base in the tissue frame.
    pub fn psm_base_in_tissue(&self) -> Option<Pose> {
        let (_, _, g_wb, _) = self.psm.as_ref()?;
        Some(self.g_w_tissue().inv_mul(g_wb))
    }

    /// GROUND TRUTH: the PSM tip (working point) in the tissue frame.
    pub fn tip_in_tissue(&mut self) -> Option<Vector3<f64>> {
        let (_, arm, g_wb, _) = self.psm.as_ref()?;
        let g_wt = *g_wb * arm.with(|a| a.true_tip_pose());
        Some(self.g_w_tissue().inv_mul(&g_wt).translation)
    }

    /// Lets the energy switch see where the tip is (distance to the tissue surface along the
    /// vertical, scaled by the surface normal), and burns new or grown marks into the tissue.
    pub fn tick_energy(&mut self) {
        let now = devices::Clock::now_s(&self.clock);
        if let Some(tip) = self.tip_in_tissue() {
            let distance = self.scene.shape.distance_to_surface(tip.x, tip.y, tip.z);
            self.energy.with(|e| e.tick(now, tip, distance));
            let marks = self.energy.with(|e| e.marks().to_vec());
            for (k, mark) in marks.iter().enumerate() {
                let applied = self.applied_marks.get(k).copied().unwrap_or(0.0);
                if mark.radius_m > applied + 1e-4 {
                    let [x, y, _] = mark.center_tissue;
                    self.scene.cauterise(x, y, mark.radius_m);
                    if k < self.applied_marks.len() {
                        self.applied_marks[k] = mark.radius_m;
                    } else {
                        self.applied_marks.push(mark.radius_m);
                    }
                }
            }
        }
    }

    /// Renders the current state of the world (ground truth included), raw views too.
    pub fn render_now(&mut self) -> crate::render::Frame {
        self.render_with(true)
    }

    /// Renders the current state, the raw views only when `raw_views`.
    pub fn render_with(&mut self, raw_views: bool) -> crate::render::Frame {
        let g_tc = self.g_tissue_c();
        let g_w_tissue = self.g_w_tissue();
        let instruments: Vec<Instrument> = match &self.psm {
            Some((kind, arm, g_wb, jaw)) => {
                let (model, q) = arm.with(|a| {
                    let q = devices::Arm::measured_js(a).map(|js| js.position).unwrap_or_default();
                    (a.true_model().clone(), q)
                });
                let g_tissue_b = g_w_tissue.inv_mul(g_wb);
                Instrument::from_arm(*kind, &model, &q, &g_tissue_b, *jaw)
                    .into_iter()
                    .collect()
            }
            None => Vec::new(),
        };
        // Sensor noise is a function of the scene and the capture time: re-rendering the same
        // instant gives the same bytes, and a run is reproducible from its seed.
        let seed = crate::noise::hash64(self.scene.seed ^ crate::noise::hash64(self.clock.now_ns()));
        let maps = raw_views.then(|| self.maps.get_or_init(|| crate::render::RawMaps::new(&self.rig)));
        crate::render::render(&self.scene, &self.rig, maps, &g_tc, &instruments, &self.render, seed)
    }

    /// Ground truth of the last captured frame.
    pub fn truth(&self) -> Option<&crate::render::Frame> {
        self.truth.as_ref()
    }
}

impl devices::StereoCamera for SimCamera {
    fn name(&self) -> &str {
        "simulated endoscope"
    }

    fn capture(&mut self) -> Result<devices::StereoFrame, devices::DeviceError> {
        self.tick_energy();
        let frame = self.render_now();
        let stamp_s = devices::Clock::now_s(&self.clock);
        let image = |img: &Option<crate::render::RgbImage>| match img {
            Some(img) => Ok(img.clone()),
            None => Err(devices::DeviceError::Link {
                device: "simulated endoscope".into(),
                message: "rendered without raw views".into(),
            }),
        };
        let out = devices::StereoFrame {
            stamp_s,
            left: image(&frame.left_raw)?,
            right: image(&frame.right_raw)?,
        };
        self.truth = Some(frame);
        Ok(out)
    }
}
