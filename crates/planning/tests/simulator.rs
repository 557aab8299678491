//! Boundary extraction against the simulator's TRUE boundary: the rendered pair matched by
//! SGM, the TRUE tissue labels (so perception's errors stay out), the planner, and each goal
//! point's distance to the true boundary line in C.

mod common;

use planning::{extract_boundary, BoundaryParams};
use sim::scene::SceneKind;

fn check(kind: SceneKind, seed: u64, max_mean_mm: f64, max_mm: f64) {
    let case = common::case(kind, seed);
    let params = BoundaryParams::default();
    let path = extract_boundary(&case.labels, common::TISSUES, &case.disparity, &case.camera, &params)
        .expect("a boundary path");
    let s = common::score(&case, &path, params.spacing_m);
    let (baseline_mean, baseline_max) = common::baseline(&case);
    eprintln!(
        "{kind:?} seed {seed}: {} goals, mean {:.3} mm, max {:.3} mm, coverage {:.0} %; \
         baseline (10x10 mean at the true boundary) {baseline_mean:.2} / {baseline_max:.2} mm; {:?}",
        s.points,
        s.mean_mm,
        s.max_mm,
        s.coverage * 100.0,
        path.rejected
    );
    assert!(s.points >= 10, "{kind:?}: only {} goal points", s.points);
    assert!(s.mean_mm <= max_mean_mm, "{kind:?}: mean {:.3} mm", s.mean_mm);
    assert!(s.max_mm <= max_mm, "{kind:?}: worst {:.3} mm", s.max_mm);
    // Not by rejecting everything: most of the visible boundary has a goal near it.
    assert!(s.coverage >= 0.85, "{kind:?}: coverage {:.2}", s.coverage);
    // Ordered: the goals follow the true line in one direction (their nearest true samples,
    // 0.5 mm apart, never step back by more than 1 mm).
    let along: Vec<i64> = path
        .points
        .iter()
        .map(|g| {
            let d = |t: &[f64; 3]| (0..3).map(|k| (g.xyz_c[k] - t[k]).powi(2)).sum::<f64>();
            (0..case.truth_xyz.len())
                .min_by(|&i, &j| d(&case.truth_xyz[i]).total_cmp(&d(&case.truth_xyz[j])))
                .unwrap_or(0) as i64
        })
        .collect();
    let sign = (along[along.len() - 1] - along[0]).signum();
    for pair in along.windows(2) {
        assert!(
            (pair[1] - pair[0]) * sign >= -2,
            "{kind:?}: out of order along the boundary: {along:?}"
        );
    }
    for g in &path.points {
        assert!((0.0..=1.0).contains(&g.confidence));
    }
}

#[test]
fn liver_boundary_matches_the_truth() {
    check(SceneKind::Liver, 1, 0.55, 2.0);
}

#[test]
fn chicken_boundary_matches_the_truth() {
    check(SceneKind::Chicken, 1, 0.5, 2.0);
}
