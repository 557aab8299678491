//! The renderer's ground truth is self-consistent and deterministic.

use geometry::{Pose, Vector3};
use sim::camera::{RigOptions, StereoRig};
use sim::instrument::InstrumentKind;
use sim::render::{Frame, BACKGROUND_TISSUE_ID, FIRST_INSTRUMENT_ID, RAISED_TISSUE_ID};
use sim::scene::SceneKind;
use sim::world::{SimWorld, WorldOptions};

struct Rendered {
    rig: StereoRig,
    world: SimWorld,
    frame: Frame,
}

fn world(kind: SceneKind, seed: u64, instrument: Option<InstrumentKind>) -> SimWorld {
    let mut options = WorldOptions::new(kind, seed);
    options.rig = RigOptions {
        width: 320,
        height: 256,
        ..RigOptions::default()
    };
    options.instrument = instrument;
    SimWorld::new(&options).unwrap()
}

fn rendered(kind: SceneKind, seed: u64, instrument: Option<InstrumentKind>) -> Rendered {
    let mut world = world(kind, seed, instrument);
    let frame = world.camera.render_now();
    Rendered {
        rig: world.camera.rig().clone(),
        world,
        frame,
    }
}

fn grey(img: &sim::render::RgbImage, u: usize, v: usize) -> f32 {
    let p = img.get(u, v);
    (p[0] as f32 + p[1] as f32 + p[2] as f32) / 3.0
}

#[test]
fn same_seed_same_bytes() {
    let a = rendered(SceneKind::Liver, 11, Some(InstrumentKind::Pch)).frame;
    let b = rendered(SceneKind::Liver, 11, Some(InstrumentKind::Pch)).frame;
    let c = rendered(SceneKind::Liver, 12, Some(InstrumentKind::Pch)).frame;
    assert_eq!(a.left_raw, b.left_raw);
    assert!(a.left_raw.is_some());
    assert_eq!(a.right_rect, b.right_rect);
    assert_eq!(
        a.disparity_px.iter().map(|d| d.to_bits()).collect::<Vec<_>>(),
        b.disparity_px.iter().map(|d| d.to_bits()).collect::<Vec<_>>()
    );
    assert_eq!(a.labels, b.labels);
    assert_ne!(a.left_rect, c.left_rect);
}

#[test]
fn warping_the_right_view_by_true_disparity_reproduces_the_left_view() {
    for (kind, seed) in [(SceneKind::Liver, 3), (SceneKind::Chicken, 4)] {
        let r = rendered(kind, seed, Some(InstrumentKind::Lnd));
        let f = &r.frame;
        let (w, h) = (r.rig.width, r.rig.height);
        let mut diffs = Vec::new();
        let mut shifted = Vec::new();
        for v in 0..h {
            for u in 0..w {
                let d = f.disparity_px[v * w + u];
                if !d.is_finite() {
                    continue;
                }
                let xr = u as f32 - d;
                let x0 = xr.floor() as i64;
                if x0 < 1 || x0 + 2 >= w as i64 {
                    continue;
                }
                let t = xr - x0 as f32;
                let sample = |x: i64| {
                    grey(&f.right_rect, x as usize, v) * (1.0 - t) + grey(&f.right_rect, x as usize + 1, v) * t
                };
                diffs.push((grey(&f.left_rect, u, v) - sample(x0)).abs());
                shifted.push((grey(&f.left_rect, u, v) - sample(x0 - 1)).abs());
            }
        }
        assert!(
            diffs.len() > w * h / 2,
            "{kind:?}: only {} pixels with disparity",
            diffs.len()
        );
        let mean = diffs.iter().sum::<f32>() / diffs.len() as f32;
        let mean_shifted = shifted.iter().sum::<f32>() / shifted.len() as f32;
        // Two independent noise draws of sigma 2 levels differ by ~2.3 levels on average;
        // view-dependent highlights add a little.
        assert!(mean < 4.0, "{kind:?}: mean |left - warped right| = {mean}");
        assert!(
            mean_shifted > mean * 1.2,
            "{kind:?}: a 1 px error is not visible ({mean_shifted} vs {mean})"
        );
    }
}

#[test]
fn disparity_depth_and_labels_agree() {
    let r = rendered(SceneKind::Liver, 5, Some(InstrumentKind::Pch));
    let f = &r.frame;
    let fxb = (r.rig.rectified.fx * r.rig.baseline_m) as f32;
    let mut tissue = [0usize; 2];
    for i in 0..f.labels.len() {
        if f.disparity_px[i].is_finite() {
            assert!((f.disparity_px[i] * f.depth_m[i] - fxb).abs() < 1e-3 * fxb);
        }
        if f.labels[i] == 0 {
            assert!(f.depth_m[i].is_infinite());
        }
        match f.labels[i] {
            BACKGROUND_TISSUE_ID => tissue[0] += 1,
            RAISED_TISSUE_ID => tissue[1] += 1,
            _ => {}
        }
        // 50-120 mm from the endoscope
        if f.depth_m[i].is_finite() && f.labels[i] < FIRST_INSTRUMENT_ID {
            assert!((0.04..0.13).contains(&f.depth_m[i]), "tissue depth {}", f.depth_m[i]);
        }
    }
    assert!(tissue[0] > 1000 && tissue[1] > 1000, "{tissue:?}");
}

#[test]
fn visible_keypoints_project_inside_their_instrument() {
    let mut seen = 0;
    for seed in 20..25 {
        for kind in [InstrumentKind::Pch, InstrumentKind::Lnd, InstrumentKind::Fbf] {
            let r = rendered(SceneKind::Chicken, seed, Some(kind));
            let w = r.rig.width;
            for set in &r.frame.keypoints {
                assert_eq!(set.instrument, kind.category());
                for (uv, visible) in set.uv.iter().zip(&set.visible) {
                    if *visible {
                        let i = uv[1].round() as usize * w + uv[0].round() as usize;
                        assert_eq!(r.frame.labels[i], set.instance_id, "seed {seed} {kind:?} {uv:?}");
                        seen += 1;
                    }
                }
            }
        }
    }
    assert!(seen > 25, "only {seen} visible keypoints");
}

#[test]
fn boundary_lies_on_the_surface_and_on_the_label_edge() {
    for (kind, seed) in [(SceneKind::Liver, 6), (SceneKind::Chicken, 7)] {
        let r = rendered(kind, seed, None);
        let f = &r.frame;
        let (w, h) = (r.rig.width, r.rig.height);
        assert!(
            f.boundary.uv.len() > 20,
            "{kind:?}: {} boundary points",
            f.boundary.uv.len()
        );
        let mut checked = 0;
        for (uv, xyz) in f.boundary.uv.iter().zip(&f.boundary.xyz_c) {
            let (u, v) = (uv[0].round() as usize, uv[1].round() as usize);
            if u < 2 || v < 2 || u + 2 >= w || v + 2 >= h {
                continue;
            }
            let z = f.depth_m[v * w + u] as f64;
            assert!(
                (z - xyz[2]).abs() < 0.0005,
                "{kind:?}: depth {z} vs boundary {}",
                xyz[2]
            );
            let mut ids = std::collections::BTreeSet::new();
            for dv in -2i64..=2 {
                for du in -2i64..=2 {
                    ids.insert(f.labels[(v as i64 + dv) as usize * w + (u as i64 + du) as usize]);
                }
            }
            assert!(
                ids.contains(&BACKGROUND_TISSUE_ID) && ids.contains(&RAISED_TISSUE_ID),
                "{kind:?} {uv:?}: {ids:?}"
            );
            checked += 1;
        }
        assert!(checked > 20);
    }
}

#[test]
fn raw_views_need_rectification() {
    let r = rendered(SceneKind::Liver, 8, None);
    assert_ne!(r.frame.left_raw.as_ref(), Some(&r.frame.left_rect));
    // The same scene point sits on different rows in the two raw views.
    let p = Vector3::new(0.003, 0.002, 0.08);
    let row = |cam: &sim::camera::RawCamera, g_c_cam: Pose| {
        let q = g_c_cam.inverse().transform_point(&p);
        let (_, yd) = cam.distortion.apply(q.x / q.z, q.y / q.z);
        cam.intrinsics.fy * yd + cam.intrinsics.cy
    };
    let vl = row(&r.rig.left, Pose::from_rotation(r.rig.left.r_rect_raw));
    let vr = row(
        &r.rig.right,
        r.rig.g_c_right() * Pose::from_rotation(r.rig.right.r_rect_raw),
    );
    assert!((vl - vr).abs() > 0.3);
}

#[test]
fn energy_marks_the_tissue_only_where_the_tip_touched_with_energy_on() {
    use devices::{Arm, EnergyMode, EnergySwitch, StereoCamera};
    let mut world = world(SceneKind::Liver, 9, Some(InstrumentKind::Pch));
    let before = world.camera.render_now();
    // The tip hovers 2-8 mm above the tissue: energy on there marks nothing.
    world.energy.set(Some(EnergyMode::Monopolar)).unwrap();
    world.camera.capture().unwrap();
    assert!(world.energy.with(|e| e.deliveries().is_empty()));
    world.energy.set(None).unwrap();
    // Lower the tip onto the tissue along the shaft (insertion), energy still off: no mark.
    let mut psm = world.psm.clone().unwrap();
    psm.enable().unwrap();
    psm.home().unwrap();
    devices::wait_while_busy(&mut psm, &world.clock, 0.01, 5.0).unwrap();
    let touch = |world: &mut SimWorld, psm: &mut sim::world::SharedArm| {
        let start = psm.measured_js().unwrap().position;
        for k in 1..=400 {
            let mut q = start.clone();
            q[2] += 0.00005 * k as f64;
            psm.servo_jp(&q).unwrap();
            world.clock.advance(0.002);
            world.camera.tick_energy();
            let tip = world.camera.tip_in_tissue().unwrap();
            if tip.z - world.camera.scene().shape.height(tip.x, tip.y) < 0.0003 {
                break;
            }
        }
    };
    touch(&mut world, &mut psm);
    assert!(
        world.energy.with(|e| e.deliveries().is_empty()),
        "a mark without energy"
    );
    // Back off, switch energy on, touch again: exactly one delivery, where the tip is.
    let q_touch = psm.measured_js().unwrap().position;
    let mut q_back = q_touch.clone();
    q_back[2] -= 0.006;
    psm.move_jp(&q_back).unwrap();
    devices::wait_while_busy(&mut psm, &world.clock, 0.01, 5.0).unwrap();
    world.energy.set(Some(EnergyMode::Monopolar)).unwrap();
    touch(&mut world, &mut psm);
    for _ in 0..50 {
        world.clock.advance(0.002);
        world.camera.tick_energy();
    }
    world.energy.set(None).unwrap();
    let deliveries = world.energy.with(|e| e.deliveries().to_vec());
    assert_eq!(deliveries.len(), 1, "{deliveries:?}");
    let tip = world.camera.tip_in_tissue().unwrap();
    let d = &deliveries[0];
    assert!(
        (Vector3::from(d.position_tissue) - tip).norm() < 0.002,
        "{d:?} vs {tip:?}"
    );
    assert!(d.duration_s > 0.05, "{d:?}");
    // The tissue is darker there from then on, and unchanged far away.
    let after = world.camera.render_now();
    let g_tc = world.camera.g_tissue_c();
    let p = g_tc.inv_mul(&Pose::from_translation(tip)).translation;
    let (u, v) = world.camera.rig().project_rectified(&p);
    let (u, v) = (u.round() as usize, v.round() as usize);
    let w = world.camera.rig().width;
    // Compare albedo-driven brightness next to the tip (the instrument itself may cover it).
    let mut darker = 0;
    let mut compared = 0;
    for dv in -4i64..=4 {
        for du in -4i64..=4 {
            let (x, y) = ((u as i64 + du) as usize, (v as i64 + dv) as usize);
            let i = y * w + x;
            if after.labels[i] < FIRST_INSTRUMENT_ID && before.labels[i] < FIRST_INSTRUMENT_ID {
                compared += 1;
                if grey(&after.left_rect, x, y) < 0.8 * grey(&before.left_rect, x, y) {
                    darker += 1;
                }
            }
        }
    }
    assert!(
        compared > 10 && darker * 3 > compared,
        "{darker} of {compared} pixels darker"
    );
}

#[test]
fn cautery_darkens_only_where_it_was_applied() {
    let mut r = rendered(SceneKind::Liver, 9, None);
    let (w, h) = (r.rig.width, r.rig.height);
    let g_wc = r.world.camera.g_tissue_c();
    // Burn the tissue seen at the image centre.
    let (u, v) = (w / 2, h / 2);
    let z = r.frame.depth_m[v * w + u] as f64;
    let ray = Vector3::new(
        (u as f64 - r.rig.rectified.cx) / r.rig.rectified.fx,
        (v as f64 - r.rig.rectified.cy) / r.rig.rectified.fy,
        1.0,
    );
    let p_w = g_wc.transform_point(&(ray * z));
    r.world.camera.scene_mut().cauterise(p_w.x, p_w.y, 0.002);
    let after = r.world.camera.render_now();
    let before = &r.frame;
    let window = |img: &sim::render::RgbImage| {
        let mut sum = 0.0;
        for dv in 0..5 {
            for du in 0..5 {
                sum += grey(img, u - 2 + du, v - 2 + dv);
            }
        }
        sum / 25.0
    };
    let (b, a) = (window(&before.left_rect), window(&after.left_rect));
    assert!(a < 0.75 * b, "cautery did not darken the tissue: {b} -> {a}");
    // Far away (the same noise seed): unchanged.
    assert_eq!(after.left_rect.pixel(5, 5), before.left_rect.pixel(5, 5));
}

#[test]
fn tissue_motion_moves_the_boundary_in_the_camera_frame() {
    use sim::world::TissueMotion;
    let mut options = WorldOptions::new(SceneKind::Liver, 13);
    options.rig = RigOptions {
        width: 160,
        height: 128,
        ..RigOptions::default()
    };
    options.instrument = None;
    options.motion = Some(TissueMotion {
        amplitude_m: [0.002, 0.0, 0.0],
        period_s: 4.0,
    });
    let mut world = SimWorld::new(&options).unwrap();
    let at_rest = world.camera.render_now();
    world.clock.advance(1.0); // a quarter period: displaced by the full amplitude
    let moved = world.camera.render_now();
    let g_tc = world.camera.g_tissue_c();
    assert!(at_rest.boundary.xyz_c.len() > 5 && moved.boundary.xyz_c.len() > 5);
    // The same tissue point, seen from the camera, moved by the amplitude along world x.
    let shift = g_tc.rotation.transpose() * Vector3::new(0.002, 0.0, 0.0);
    let p0 = Vector3::from(at_rest.boundary.xyz_c[0]);
    let nearest = moved
        .boundary
        .xyz_c
        .iter()
        .map(|p| (Vector3::from(*p) - (p0 + shift)).norm())
        .fold(f64::INFINITY, f64::min);
    assert!(nearest < 0.0004, "boundary did not follow the tissue: {nearest}");
    assert_ne!(at_rest.left_rect, moved.left_rect);
}
