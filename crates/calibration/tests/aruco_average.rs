//! Averaging a marker pose over frames.

use calibration::aruco::{
    average_marker_over_frames, average_markers_over_frames, average_poses, AverageOptions, MarkerPose,
};
use geometry::{rotation_angle_between, so3_exp, Pose};
use nalgebra::Vector3;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

fn truth() -> Pose {
    Pose::new(so3_exp(&Vector3::new(2.5, -0.4, 0.3)), Vector3::new(0.05, -0.02, 0.4))
}

fn noisy(n: usize, pos_sigma: f64, rot_sigma: f64, seed: u64) -> Vec<Pose> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let np = Normal::new(0.0, pos_sigma).unwrap();
    let nr = Normal::new(0.0, rot_sigma).unwrap();
    let g = truth();
    (0..n)
        .map(|_| {
            let w = Vector3::new(nr.sample(&mut rng), nr.sample(&mut rng), nr.sample(&mut rng));
            let t = Vector3::new(np.sample(&mut rng), np.sample(&mut rng), np.sample(&mut rng));
            Pose::new(so3_exp(&w) * g.rotation, g.translation + t)
        })
        .collect()
}

#[test]
fn ten_noisy_frames_average_close_to_the_truth() {
    let poses = noisy(10, 5e-4, 0.01, 1);
    let avg = average_poses(&poses, &AverageOptions::default()).unwrap();
    let g = truth();
    assert_eq!(avg.inliers.len(), 10);
    // Averaging 10 frames shrinks the noise by about sqrt(10).
    assert!(
        (avg.pose.translation - g.translation).norm() < 5e-4,
        "{}",
        (avg.pose.translation - g.translation).norm()
    );
    assert!(rotation_angle_between(&avg.pose.rotation, &g.rotation) < 0.01);
    assert!(avg.position_rms > 2e-4 && avg.position_rms < 2e-3);
    assert!(avg.angle_rms_rad > 0.005 && avg.angle_rms_rad < 0.05);
    // Exact for identical poses, and the rotation is orthonormal.
    let same = average_poses(&[g; 10], &AverageOptions::default()).unwrap();
    assert!((same.pose.translation - g.translation).norm() < 1e-12);
    assert!(rotation_angle_between(&same.pose.rotation, &g.rotation) < 1e-9);
    assert!((same.pose.rotation.transpose() * same.pose.rotation - nalgebra::Matrix3::identity()).norm() < 1e-12);
}

#[test]
fn outliers_are_rejected() {
    let mut poses = noisy(10, 3e-4, 0.005, 2);
    let g = truth();
    // A jump in position, a flipped marker (the planar ambiguity) and one far off in both.
    poses[2].translation += Vector3::new(0.02, 0.0, 0.0);
    poses[5].rotation = so3_exp(&Vector3::new(0.0, 0.6, 0.0)) * poses[5].rotation;
    poses[8] = Pose::new(so3_exp(&Vector3::new(1.0, 0.0, 0.0)) * g.rotation, g.translation * 2.0);
    let avg = average_poses(&poses, &AverageOptions::default()).unwrap();
    assert_eq!(avg.inliers, vec![0, 1, 3, 4, 6, 7, 9]);
    assert!((avg.pose.translation - g.translation).norm() < 5e-4);
    assert!(rotation_angle_between(&avg.pose.rotation, &g.rotation) < 0.01);
}

#[test]
fn averaging_over_frames_picks_the_marker() {
    let poses = noisy(10, 3e-4, 0.005, 3);
    let frames: Vec<Vec<MarkerPose>> = poses
        .iter()
        .enumerate()
        .map(|(f, p)| {
            let mut frame = vec![MarkerPose {
                id: 7,
                g_cm: Pose::identity(),
                rms_px: 0.1,
            }];
            if f != 4 {
                frame.push(MarkerPose {
                    id: 23,
                    g_cm: *p,
                    rms_px: 0.1,
                });
            }
            frame
        })
        .collect();
    let avg = average_marker_over_frames(&frames, 23, &AverageOptions::default()).unwrap();
    assert_eq!(avg.inliers, vec![0, 1, 2, 3, 5, 6, 7, 8, 9]);
    assert!((avg.pose.translation - truth().translation).norm() < 5e-4);
    let all = average_markers_over_frames(&frames, 10, &AverageOptions::default()).unwrap();
    assert_eq!(all.iter().map(|(id, _)| *id).collect::<Vec<_>>(), vec![7]);
    let all = average_markers_over_frames(&frames, 9, &AverageOptions::default()).unwrap();
    assert_eq!(all.iter().map(|(id, _)| *id).collect::<Vec<_>>(), vec![7, 23]);
    assert_eq!(all[1].1, avg);
    let e = average_marker_over_frames(&frames, 40, &AverageOptions::default()).unwrap_err();
    assert!(e.to_string().contains("marker 40"), "{e}");
    assert!(average_poses(&[], &AverageOptions::default()).is_err());
    let bad = AverageOptions {
        outlier_factor: f64::NAN,
        ..AverageOptions::default()
    };
    assert!(average_poses(&poses, &bad)
        .unwrap_err()
        .to_string()
        .contains("outlier_factor"));
}
