//! `dissect sim render|dataset|serve`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Subcommand;
use sim::instrument::InstrumentKind;
use sim::scene::SceneKind;

#[derive(Subcommand, Debug)]
pub enum SimCommand {
    /// Render one stereo frame of the simulated world with its ground truth.
    ///
    /// Writes left.png, right.png (raw), left_rect.png, right_rect.png, disparity.pfm,
    /// depth.pfm, labels.png (16-bit instance ids) and scene.json.
    Render {
        /// liver or chicken.
        #[arg(long)]
        scene: String,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value_t = 640)]
        width: usize,
        #[arg(long, default_value_t = 512)]
        height: usize,
        /// pch, lnd, fbf or none.
        #[arg(long, default_value = "pch")]
        instrument: String,
        #[arg(long)]
        out: PathBuf,
    },
    /// Write a COCO dataset of simulated frames with depth and disparity ground truth.
    ///
    /// DIR/images/NNNNNN.png (rectified left views), NNNNNN_depth.pfm, NNNNNN_disparity.pfm,
    /// and DIR/annotations.json.
    Dataset {
        /// liver, chicken or both.
        #[arg(long, default_value = "both")]
        scene: String,
        #[arg(long)]
        count: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value_t = 640)]
        width: usize,
        #[arg(long, default_value_t = 512)]
        height: usize,
        #[arg(long)]
        out: PathBuf,
    },
    /// Serve the simulator as a dVRK-compatible ROS 2 graph until Ctrl-C.
    ///
    /// PSM1 and ECM on dVRK's CRTK topics (the same names, types, QoS and state machine:
    /// measured_js, setpoint_js, operating_state, measured_cp, servo_jp, move_jp,
    /// state_command, hold) at 100 Hz, and the stereo endoscope's raw views on
    /// /ecm/left|right/image_raw (rgb8, best effort) with camera_info. The simulated clock runs
    /// in real time; stamps are wall-clock time. Point `dissect run --config dvrk.toml` or any
    /// ROS 2 tool (same ROS_DOMAIN_ID) at it.
    Serve {
        /// Serve over ROS 2 (DDS); the only transport there is, so it must be given.
        #[arg(long)]
        ros2: bool,
        /// liver or chicken.
        #[arg(long, default_value = "liver")]
        scene: String,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// ROS_DOMAIN_ID (0 to 232).
        #[arg(long, default_value_t = 0)]
        domain_id: u16,
        #[arg(long, default_value_t = 640)]
        width: usize,
        #[arg(long, default_value_t = 512)]
        height: usize,
        /// Stereo pairs per second (at most; a slow render lowers it).
        #[arg(long, default_value_t = 15.0)]
        rate_hz: f64,
        /// pch, lnd, fbf or none (none: no PSM1).
        #[arg(long, default_value = "pch")]
        instrument: String,
        /// Enable and home the arms before serving, as an operator does at the dVRK console
        /// (without it they start disabled, as a powered-up dVRK does).
        #[arg(long)]
        ready: bool,
    },
}

/// What `sim serve` takes, parsed.
struct ServeRequest {
    ros2: bool,
    render: app::sim_render::RenderRequest,
    domain_id: u16,
    rate_hz: f64,
    ready: bool,
}

fn to_ros_pose(pose: &geometry::Pose) -> dvrk::msg::Pose {
    let q = geometry::quaternion_from_rotation(&pose.rotation);
    let t = pose.translation;
    dvrk::msg::Pose {
        position: dvrk::msg::Point { x: t.x, y: t.y, z: t.z },
        orientation: dvrk::msg::Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        },
    }
}

/// Left and right camera_info of the simulated rig: raw intrinsics and plumb_bob distortion,
/// the rotation into the rectified frame, the rectified projection (right: Tx = -fx * baseline).
fn camera_infos(rig: &sim::camera::StereoRig) -> (dvrk::msg::CameraInfo, dvrk::msg::CameraInfo) {
    let rectified = [rig.rectified.fx, rig.rectified.fy, rig.rectified.cx, rig.rectified.cy];
    let side = |raw: &sim::camera::RawCamera, x_m: f64, frame: &str| {
        let (k, r) = (raw.intrinsics, raw.r_rect_raw);
        let mut info = dvrk::msg::CameraInfo::plumb_bob(
            rig.width as u32,
            rig.height as u32,
            [k.fx, k.fy, k.cx, k.cy],
            raw.distortion.coefficients(),
            std::array::from_fn(|i| r[(i / 3, i % 3)]),
            rectified,
            x_m,
        );
        info.header.frame_id = frame.into();
        info
    };
    (
        side(&rig.left, 0.0, "ecm_left"),
        side(&rig.right, rig.baseline_m, "ecm_right"),
    )
}

fn serve(request: ServeRequest) -> Result<()> {
    use dvrk::serve::{ArmServer, ServeRates, SimServer, StereoServer};
    use dvrk::{DvrkArmConfig, DvrkStereoConfig};
    if !request.ros2 {
        anyhow::bail!("--ros2: ROS 2 is the only transport `sim serve` has; run `dissect sim serve --ros2`");
    }
    let domain_id = request.domain_id;
    if domain_id > 232 {
        anyhow::bail!("--domain-id: {domain_id} is not a ROS_DOMAIN_ID (0 to 232)");
    }
    let rates = ServeRates {
        camera_hz: request.rate_hz,
        ..ServeRates::default()
    };
    rates.validate().context("--rate-hz")?;
    let world = sim::world::SimWorld::new(&request.render.world_options()?)?;
    let rig = world.camera.rig().clone();
    let mut server = SimServer::new(world.clock.clone(), rates)?;
    let arms = [
        world.psm.clone().map(|arm| (arm, DvrkArmConfig::psm("PSM1"))),
        Some((world.ecm.clone(), DvrkArmConfig::ecm("ECM"))),
    ];
    for (mut arm, config) in arms.into_iter().flatten() {
        if request.ready {
            use devices::Arm;
            arm.enable()
                .with_context(|| format!("--ready: enabling {}", config.arm))?;
            arm.home().with_context(|| format!("--ready: homing {}", config.arm))?;
            devices::wait_while_busy(&mut arm, &world.clock, 0.01, 20.0)
                .with_context(|| format!("--ready: homing {}", config.arm))?;
        }
        let model = arm.with(|a| a.config().nominal_model());
        let base = format!("{}_base", config.arm);
        let config = DvrkArmConfig { domain_id, ..config };
        let served = ArmServer::new(arm, config)?.with_measured_cp(base, move |q| Some(to_ros_pose(&model.fk(q))))?;
        server.add_arm(served);
    }
    let (left, right) = camera_infos(&rig);
    let stereo = DvrkStereoConfig {
        domain_id,
        ..DvrkStereoConfig::rig("/ecm")
    };
    server.set_stereo(StereoServer::new(world.camera, stereo, left, right)?);

    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || flag.store(true, std::sync::atomic::Ordering::SeqCst))
        .map_err(|e| anyhow::anyhow!("installing the Ctrl-C handler: {e}"))?;
    let scene = &request.render;
    println!(
        "Serving the simulated {:?} scene (seed {}, {}x{} at {} Hz) on ROS_DOMAIN_ID {domain_id}, until Ctrl-C:",
        scene.scene, scene.seed, scene.width, scene.height, request.rate_hz
    );
    for topic in server.topics() {
        println!("  {topic}");
    }
    let summary = server.run(&stop, |line| eprintln!("refused: {line}"))?;
    eprintln!(
        "stopped: served {:.1} s, {} arm cycles, {} stereo pairs, {} commands refused",
        summary.served_s,
        summary.arm_cycles,
        summary.frames,
        summary.refused.len()
    );
    Ok(())
}

fn scene_choice(name: &str) -> Result<app::sim_dataset::SceneChoice> {
    app::sim_dataset::SceneChoice::parse(name)
        .with_context(|| format!("--scene: '{name}' is not liver, chicken or both"))
}

pub fn scene_kind(name: &str) -> Result<SceneKind> {
    SceneKind::parse(name).with_context(|| format!("--scene: '{name}' is not liver or chicken"))
}

pub fn instrument(name: &str) -> Result<Option<InstrumentKind>> {
    if name == "none" {
        return Ok(None);
    }
    InstrumentKind::parse(name)
        .map(Some)
        .with_context(|| format!("--instrument: '{name}' is not pch, lnd, fbf or none"))
}

pub fn run(cmd: SimCommand) -> Result<()> {
    match cmd {
        SimCommand::Serve {
            ros2,
            scene,
            seed,
            domain_id,
            width,
            height,
            rate_hz,
            instrument: inst,
            ready,
        } => serve(ServeRequest {
            ros2,
            render: app::sim_render::RenderRequest {
                scene: scene_kind(&scene)?,
                seed,
                width,
                height,
                instrument: instrument(&inst)?,
            },
            domain_id,
            rate_hz,
            ready,
        }),
        SimCommand::Dataset {
            scene,
            count,
            seed,
            width,
            height,
            out,
        } => {
            if count == 0 {
                anyhow::bail!("--count: 0 images is no dataset");
            }
            let request = app::sim_dataset::DatasetRequest {
                scenes: scene_choice(&scene)?,
                count,
                seed,
                width,
                height,
            };
            // Validate the size before rendering anything.
            app::sim_render::RenderRequest {
                scene: SceneKind::Liver,
                seed,
                width,
                height,
                instrument: None,
            }
            .world_options()?;
            let start = Instant::now();
            let dataset = app::sim_dataset::write_dataset(&out, &request)?;
            eprintln!(
                "{} images, {} annotations in {:.1} s; written to {}",
                dataset.images.len(),
                dataset.annotations.len(),
                start.elapsed().as_secs_f64(),
                out.display()
            );
            Ok(())
        }
        SimCommand::Render {
            scene,
            seed,
            width,
            height,
            instrument: inst,
            out,
        } => {
            let request = app::sim_render::RenderRequest {
                scene: scene_kind(&scene)?,
                seed,
                width,
                height,
                instrument: instrument(&inst)?,
            };
            let start = Instant::now();
            let mut rendered = app::sim_render::render_request(&request)?;
            let ms = start.elapsed().as_secs_f64() * 1e3;
            app::sim_render::write_rendered(&out, &mut rendered)?;
            eprintln!(
                "rendered {width}x{height} {scene} scene {seed} in {ms:.1} ms (world setup included); written to {}",
                out.display()
            );
            Ok(())
        }
    }
}
