//! The simulated world: procedural tissue scenes, a stereo endoscope renderer with ground
//! truth, arms whose true kinematics differ from nominal, and energy effects on tissue.
//!
//! The simulator is honest: the controller only sees images and joint readings; ground truth
//! (depth, disparity, labels, keypoints, the boundary line, true poses) is for metrics and
//! tests.
//!
//! ```
//! use devices::{Arm, StereoCamera};
//! use sim::camera::RigOptions;
//! use sim::scene::{SceneKind, SceneOptions};
//! use sim::world::{SimWorld, WorldOptions};
//!
//! let mut options = WorldOptions::new(SceneKind::Liver, 1);
//! options.rig = RigOptions { width: 160, height: 128, ..RigOptions::default() };
//! options.scene_options = Some(SceneOptions { step_m: 0.001, ..SceneOptions::default() });
//! let mut world = SimWorld::new(&options).unwrap();
//! // What the controller sees: raw stereo frames and joint readings...
//! let frame = world.camera.capture().unwrap();
//! assert_eq!(frame.left.data().len(), 160 * 128 * 3);
//! let q = world.psm.as_mut().unwrap().measured_js().unwrap().position;
//! assert_eq!(q.len(), 6);
//! // ...and what only metrics may read: the ground truth of that frame.
//! let truth = world.camera.truth().unwrap();
//! assert!(truth.depth_m.iter().any(|z| z.is_finite()));
//! ```

// Colour and geometry loops index several arrays by channel or axis; ranges read clearer.
#![allow(clippy::needless_range_loop)]

pub mod camera;
pub mod chessboard;
pub mod instrument;
pub mod markers;
pub mod noise;
pub mod render;
pub mod robot;
pub mod scene;
pub mod world;
