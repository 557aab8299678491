//! Why our end-to-end stereo baseline on the OpenCV sample set differs from OpenCV's:
//! compares our chessboard corners with OpenCV's (`tests/data/stereo_calib/opencv_corners.json`)
//! corner by corner, and calibrates several corner sets side by side.
//!
//! ```text
//! cargo run --release -p dissect-calibration --example corner_study
//! ```

use std::path::PathBuf;

use calibration::camera::{
    calibrate_camera, calibrate_stereo_points, find_chessboard, BoardSize, CalibrationOptions, ChessboardOptions,
    StereoOptions,
};
use nalgebra::Vector2;

type Corners = Vec<Vec<Vector2<f64>>>;
const IDS: [u32; 13] = [1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14];

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/stereo_calib")
}

fn opencv() -> (Corners, Corners) {
    let text = std::fs::read_to_string(dir().join("opencv_corners.json")).unwrap();
    let j: serde_json::Value = serde_json::from_str(&text).unwrap();
    let get = |k: &str| -> Corners {
        j[k].as_array()
            .unwrap()
            .iter()
            .map(|v| {
                v.as_array()
                    .unwrap()
                    .iter()
                    .map(|p| Vector2::new(p[0].as_f64().unwrap(), p[1].as_f64().unwrap()))
                    .collect()
            })
            .collect()
    };
    (get("left"), get("right"))
}

fn ours(opts: &ChessboardOptions) -> (Corners, Corners) {
    let b = BoardSize::new(9, 6).unwrap();
    let side = |s: &str| -> Corners {
        IDS.iter()
            .map(|i| {
                let p = dir().join(format!("{s}{i:02}.jpg"));
                find_chessboard(&imaging::read_gray(&p).unwrap(), b, opts, s).unwrap()
            })
            .collect()
    };
    (side("left"), side("right"))
}

/// OpenCV's corners put in our order (nearest of ours).
fn reorder(cv: &Corners, ours: &Corners) -> Corners {
    cv.iter()
        .zip(ours)
        .map(|(c, o)| {
            o.iter()
                .map(|p| {
                    *c.iter()
                        .min_by(|a, b| (*a - p).norm().total_cmp(&(*b - p).norm()))
                        .unwrap()
                })
                .collect()
        })
        .collect()
}

fn summary(name: &str, l: &Corners, r: &Corners, drop_outliers: bool) -> f64 {
    let b = BoardSize::new(9, 6).unwrap();
    let mut o = StereoOptions::default();
    if !drop_outliers {
        o.calibration.outlier_median_factor = None;
    }
    let cal = calibrate_stereo_points(b, 1.0, l, r, 640, 480, &o).unwrap();
    println!(
        "{name:<44} rms {:.4} {:.4} {:.4}  baseline {:.5} ({:+.2}% vs 3.345)  fx {:.2} {:.2} pairs {}",
        cal.rms_left_px,
        cal.rms_right_px,
        cal.rms_stereo_px,
        cal.baseline_m(),
        100.0 * (cal.baseline_m() / 3.345 - 1.0),
        cal.left.fx,
        cal.right.fx,
        cal.pairs_used.len()
    );
    cal.baseline_m()
}

/// Per-corner reprojection residuals of a set under its own single-camera calibration.
fn residuals(views: &Corners) -> Vec<Vec<f64>> {
    let b = BoardSize::new(9, 6).unwrap();
    let obj = b.object_points(1.0);
    let o = CalibrationOptions {
        outlier_median_factor: None,
        ..CalibrationOptions::default()
    };
    let cal = calibrate_camera(&obj, views, 640, 480, &o).unwrap();
    views
        .iter()
        .zip(&cal.poses)
        .map(|(v, g)| {
            v.iter()
                .zip(&obj)
                .map(|(p, x)| (cal.camera.project(&(g.rotation * x + g.translation)).unwrap() - p).norm())
                .collect()
        })
        .collect()
}

fn main() {
    let (cl, cr) = opencv();
    let (ol, or) = ours(&ChessboardOptions::default());
    let (cl, cr) = (reorder(&cl, &ol), reorder(&cr, &or));
    let (rcl, rcr, rol, ror) = (residuals(&cl), residuals(&cr), residuals(&ol), residuals(&or));
    println!("per view: |ours - opencv| mean / max px, and the corners more than 0.5 px apart");
    println!("          with each set's reprojection residual under its own calibration");
    for (side, c, o, rc, ro) in [("left", &cl, &ol, &rcl, &rol), ("right", &cr, &or, &rcr, &ror)] {
        for (v, id) in IDS.iter().enumerate() {
            let d: Vec<f64> = c[v].iter().zip(&o[v]).map(|(a, b)| (a - b).norm()).collect();
            let mean = d.iter().sum::<f64>() / d.len() as f64;
            let max = d.iter().copied().fold(0.0, f64::max);
            let far: Vec<String> = d
                .iter()
                .enumerate()
                .filter(|(_, x)| **x > 0.5)
                .map(|(k, x)| {
                    format!(
                        "#{k}(r{} c{}) {x:.2}: res cv {:.2} ours {:.2}",
                        k / 9,
                        k % 9,
                        rc[v][k],
                        ro[v][k]
                    )
                })
                .collect();
            println!("{side}{id:02}: mean {mean:.3} max {max:.3}  {}", far.join("; "));
        }
    }
    let all = |r: &[Vec<f64>]| {
        let f: Vec<f64> = r.iter().flatten().copied().collect();
        (
            (f.iter().map(|x| x * x).sum::<f64>() / f.len() as f64).sqrt(),
            f.iter().copied().fold(0.0, f64::max),
        )
    };
    for (n, r) in [
        ("opencv left", &rcl),
        ("opencv right", &rcr),
        ("ours left", &rol),
        ("ours right", &ror),
    ] {
        let (rms, max) = all(r);
        println!("{n:<13} own-fit residual rms {rms:.4} max {max:.3}");
    }
    // Our refinement started from OpenCV's position of each disputed corner: where does it go?
    let mut back = Vec::new();
    for (side, c, o) in [("left", &cl, &ol), ("right", &cr, &or)] {
        for (v, id) in IDS.iter().enumerate() {
            let img = imaging::read_gray(dir().join(format!("{side}{id:02}.jpg"))).unwrap();
            for (a, b) in c[v].iter().zip(&o[v]) {
                if (a - b).norm() > 1.0 {
                    let mut q = [*a];
                    calibration::camera::refine_corners(&img, &mut q, 5, 40, 0.001);
                    back.push(((a - b).norm(), (q[0] - b).norm()));
                }
            }
        }
    }
    let worst = back.iter().map(|x| x.1).fold(0.0, f64::max);
    let home = back.iter().filter(|x| x.1 < 0.05).count();
    println!("  {home} of them converge to within 0.05 px of ours; (start, end) px: {back:.2?}");
    println!(
        "{} corners more than 1 px apart; our refinement (11x11) started at OpenCV's position ends \
         within {worst:.3} px of our corner (start {:.2}-{:.2} px away)",
        back.len(),
        back.iter().map(|x| x.0).fold(f64::INFINITY, f64::min),
        back.iter().map(|x| x.0).fold(0.0, f64::max)
    );
    println!();
    summary("opencv corners, all pairs", &cl, &cr, false);
    summary("opencv corners, outlier pairs dropped", &cl, &cr, true);
    summary("ours, all pairs", &ol, &or, false);
    // Hybrid: OpenCV's corners, but ours where the two differ by more than 0.5 px.
    let hybrid = |c: &Corners, o: &Corners, tol: f64| -> Corners {
        c.iter()
            .zip(o)
            .map(|(cv, ov)| {
                cv.iter()
                    .zip(ov)
                    .map(|(a, b)| if (a - b).norm() > tol { *b } else { *a })
                    .collect()
            })
            .collect()
    };
    for tol in [2.0, 1.0, 0.5, 0.3] {
        summary(
            &format!("opencv, ours where they differ > {tol} px"),
            &hybrid(&cl, &ol, tol),
            &hybrid(&cr, &or, tol),
            false,
        );
    }
    summary("ours left, opencv right", &ol, &cr, false);
    summary("opencv left, ours right", &cl, &or, false);
    // Leave one pair out.
    for (k, id) in IDS.iter().enumerate() {
        let drop = |c: &Corners| -> Corners {
            c.iter()
                .enumerate()
                .filter(|(i, _)| *i != k)
                .map(|(_, v)| v.clone())
                .collect()
        };
        summary(&format!("ours without pair {id:02}"), &drop(&ol), &drop(&or), false);
        summary(&format!("opencv without pair {id:02}"), &drop(&cl), &drop(&cr), false);
    }
    for half in [3, 4, 5, 6, 7] {
        let (l, r) = ours(&ChessboardOptions {
            subpixel_half_window: half,
            ..ChessboardOptions::default()
        });
        summary(&format!("ours, refinement half window {half}"), &l, &r, false);
    }
    let (l, r) = ours(&ChessboardOptions {
        subpixel: false,
        ..ChessboardOptions::default()
    });
    summary("ours, no refinement (calib-targets' corners)", &l, &r, false);
    println!();
    // Own-fit residuals (left, right) of the corners worst after rectification, and where
    // they lie in the images.
    for (v, k) in [(7usize, 53usize), (2, 26), (4, 28), (10, 37), (4, 35), (2, 18)] {
        println!(
            "pair {:02} corner {k}: residual left {:.2} right {:.2} px; at left {:.0?} right {:.0?}",
            IDS[v], rol[v][k], ror[v][k], ol[v][k], or[v][k]
        );
    }
    rectified_dy("ours", &ol, &or);
    rectified_dy("opencv", &cl, &cr);
    for half in [3, 4, 6, 7, 8] {
        let (l, r) = ours(&ChessboardOptions {
            subpixel_half_window: half,
            ..ChessboardOptions::default()
        });
        rectified_dy(&format!("ours, refinement half window {half}"), &l, &r);
    }
}

/// Vertical disparity of matched corners after rectification with the calibration of the same
/// corners: rms, share below 0.5 px, worst, and the worst corners.
pub fn rectified_dy(name: &str, l: &Corners, r: &Corners) {
    use stereo::rectify_points;
    let b = BoardSize::new(9, 6).unwrap();
    let cal = calibrate_stereo_points(b, 1.0, l, r, 640, 480, &StereoOptions::default()).unwrap();
    let rect = &cal.rectification;
    if name == "ours" {
        println!("stereo per-pair rms px: {:.3?}", cal.per_pair_rms_px);
        // Each pair's own relative pose (from the two single-camera board poses) against the
        // common R, T: a pair whose board moved between the two exposures stands out.
        let obj = b.object_points(1.0);
        let o = CalibrationOptions {
            outlier_median_factor: None,
            ..CalibrationOptions::default()
        };
        let right_aligned: Corners = (0..l.len())
            .map(|v| {
                let dy = |a: &[Vector2<f64>], b: &[Vector2<f64>]| {
                    a.iter().zip(b).map(|(p, q)| (p.y - q.y).abs()).sum::<f64>()
                };
                let rev: Vec<_> = r[v].iter().rev().copied().collect();
                if dy(&l[v], &rev) < dy(&l[v], &r[v]) {
                    rev
                } else {
                    r[v].clone()
                }
            })
            .collect();
        let cl = calibrate_camera(&obj, l, 640, 480, &o).unwrap();
        let cr = calibrate_camera(&obj, &right_aligned, 640, 480, &o).unwrap();
        let g = cal.g_rl();
        for (v, id) in IDS.iter().enumerate().take(l.len()) {
            let gv = cr.poses[v].compose(&cl.poses[v].inverse());
            let angle = geometry::so3_log(&(g.rotation.transpose() * gv.rotation))
                .norm()
                .to_degrees();
            println!(
                "  pair {id:02}: own relative pose vs common: rotation {angle:.3} deg, translation {:.4} squares",
                (gv.translation - g.translation).norm()
            );
        }
    }
    let mut all = Vec::new();
    for v in 0..l.len() {
        let mut rv = r[v].clone();
        let dy = |a: &[Vector2<f64>], b: &[Vector2<f64>]| a.iter().zip(b).map(|(p, q)| (p.y - q.y).abs()).sum::<f64>();
        let rev: Vec<_> = rv.iter().rev().copied().collect();
        if dy(&l[v], &rev) < dy(&l[v], &rv) {
            rv = rev;
        }
        let rl = rectify_points(&cal.left, &rect.r1(), &rect.p1(), &l[v]);
        let rr = rectify_points(&cal.right, &rect.r2(), &rect.p2(), &rv);
        for (k, (p, q)) in rl.iter().zip(&rr).enumerate() {
            all.push(((p.y - q.y).abs(), IDS[v], k));
        }
        if name == "ours" {
            let d: Vec<f64> = rl.iter().zip(&rr).map(|(p, q)| p.y - q.y).collect();
            let mean = d.iter().sum::<f64>() / d.len() as f64;
            let sd = (d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / d.len() as f64).sqrt();
            let (lo, hi) = d.iter().fold((f64::MAX, f64::MIN), |(a, b), x| (a.min(*x), b.max(*x)));
            println!(
                "  pair {:02}: dy mean {mean:+.3} sd {sd:.3} range {lo:+.2}..{hi:+.2}",
                IDS[v]
            );
        }
    }
    let n = all.len() as f64;
    let rms = (all.iter().map(|x| x.0 * x.0).sum::<f64>() / n).sqrt();
    let below = all.iter().filter(|x| x.0 < 0.5).count() as f64 / n;
    all.sort_by(|a, b| b.0.total_cmp(&a.0));
    let worst: Vec<String> = all
        .iter()
        .take_while(|x| x.0 > 0.5)
        .take(12)
        .map(|(d, id, k)| format!("{id:02}#{k}(r{} c{}) {d:.2}", k / 9, k % 9))
        .collect();
    println!(
        "{name:<44} rectified |dy| rms {rms:.3} px, {:.1}% < 0.5 px, above 0.5 px: {}",
        100.0 * below,
        worst.join(", ")
    );
}
