//! The simulated world: procedural tissue scenes, a stereo endoscope renderer with ground
//! truth, arms whose true kinematics differ from nominal, and energy effects on tissue.
//!
//! The simulator is honest: the controller only sees images and joint readings; ground truth
//! (depth, disparity, labels, keypoints, the boundary line, true poses) is for metrics and
//! tests.
//!
//! ```
//! use sim::{camera::{RigOptions, StereoRig}, render::{render, RawMaps, RenderOptions}};
//! use sim::scene::{Scene, SceneKind, SceneOptions};
//! use sim::world::{Setup, SetupOptions};
//! use sim::instrument::InstrumentKind;
//!
//! let rig = StereoRig::new(&RigOptions { width: 160, height: 128, ..RigOptions::default() }, 1);
//! let scene = Scene::generate(SceneKind::Liver, 1, &SceneOptions { step_m: 0.001, ..SceneOptions::default() });
//! let fov = (rig.width as f64 / 2.0 / rig.rectified.fx, rig.height as f64 / 2.0 / rig.rectified.fy);
//! let setup = Setup::draw(&scene, Some(InstrumentKind::Pch), rig.baseline_m, fov, &SetupOptions::default(), 1);
//! let frame = render(&scene, &rig, &RawMaps::new(&rig), &setup.g_wc(), &setup.instruments(), &RenderOptions::default(), 1);
//! assert_eq!(frame.left_rect.data.len(), 160 * 128 * 3);
//! assert!(frame.depth_m.iter().any(|z| z.is_finite()));
//! ```

// Colour and geometry loops index several arrays by channel or axis; ranges read clearer.
#![allow(clippy::needless_range_loop)]

pub mod camera;
pub mod instrument;
pub mod noise;
pub mod render;
pub mod robot;
pub mod scene;
pub mod world;
