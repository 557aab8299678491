//! Boundary extraction against the simulator's TRUE boundary: the rendered pair matched by
//! SGM, the TRUE tissue labels (so perception's errors stay out), the planner, and each goal
//! point's distance to the true boundary line in C.

mod common;

use planning::{extract_boundary, extract_boundary_refined, BoundaryParams, RectifiedPair};
use sim::scene::SceneKind;

/// Plans on one frame (matching edge points again on the pair when `refined`) and checks the
/// goals against the true boundary.
fn check(kind: SceneKind, seed: u64, refined: bool, max_mean_mm: f64, max_mm: f64) {
    let case = common::case(kind, seed);
    let params = BoundaryParams::default();
    let pair = RectifiedPair {
        left: &case.left,
        right: &case.right,
    };
    let path = if refined {
        extract_boundary_refined(
            &case.labels,
            common::TISSUES,
            &case.disparity,
            &case.camera,
            Some(pair),
            &params,
        )
    } else {
        extract_boundary(&case.labels, common::TISSUES, &case.disparity, &case.camera, &params)
    }
    .expect("a boundary path");
    let s = common::score(&case, &path, params.spacing_m);
    let (baseline_mean, baseline_max) = common::baseline(&case);
    eprintln!(
        "{kind:?} seed {seed} refined {refined}: {} goals, mean {:.3} mm, max {:.3} mm, coverage {:.0} %; \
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

// The targets (issue 25): mean <= 0.5 mm, none beyond 2 mm. Measured on seed 1 with the
// pair: liver 0.15 / 0.80 mm, chicken 0.13 / 0.35 mm (the example prints more seeds).

#[test]
fn liver_boundary_matches_the_truth() {
    check(SceneKind::Liver, 1, true, 0.5, 2.0);
}

#[test]
fn chicken_boundary_matches_the_truth() {
    check(SceneKind::Chicken, 1, true, 0.5, 2.0);
}

// From SGM's disparity alone (no pair): SGM pulls the crest's disparity towards the tissue
// behind, so the liver misses the mean target (0.50 / 1.21 mm; chicken 0.33 / 0.90 mm).
#[test]
fn without_the_pair_the_boundary_is_still_within_2_mm() {
    check(SceneKind::Liver, 1, false, 0.55, 2.0);
    check(SceneKind::Chicken, 1, false, 0.5, 2.0);
}
