//! IK convergence, limits, unreachable targets and FK/IK round trips.

use geometry::{Pose, Vector3};
use kinematics::{
    ik_statistics, psm_nominal, random_ik_cases, solve_ik, IkObjective, IkOptions, KinematicsError, PsmTool,
};
use proptest::prelude::*;

fn hook_model() -> kinematics::PoeModel {
    let [x, y, z] = kinematics::HOOK_WORKING_POINT_M;
    psm_nominal(PsmTool::Hook)
        .to_poe()
        .with_tip_offset(Pose::from_translation(Vector3::new(x, y, z)))
}

#[test]
fn nearby_seeds_converge_at_least_999_in_1000() {
    let model = hook_model();
    let options = IkOptions::default();
    let cases = random_ik_cases(&model, &options, 2000, 0.2, 0.01, 7);
    let stats = ik_statistics(&model, &options, &cases);
    assert!(stats.rate() >= 0.999, "{stats:?}");
    assert!(stats.max_position_error_m < 1e-6, "{stats:?}");
}

#[test]
fn position_only_objective_converges() {
    let model = hook_model();
    let options = IkOptions {
        objective: IkObjective::Position,
        ..IkOptions::default()
    };
    let cases = random_ik_cases(&model, &options, 300, 0.2, 0.01, 11);
    let mut solved = 0;
    for case in &cases {
        if let Ok(sol) = solve_ik(&model, &case.target, &case.seed, &options) {
            let err = (model.fk(&sol.q).translation - case.target.translation).norm();
            assert!(err < 1e-6);
            solved += 1;
        }
    }
    assert!(solved >= 299, "{solved}/300");
}

#[test]
fn unreachable_targets_are_typed_errors_with_in_limit_best_guess() {
    let model = hook_model();
    let options = IkOptions::default();
    // 1 m away from the RCM: far beyond the 0.24 m insertion.
    let target = Pose::from_translation(Vector3::new(0.0, 0.0, -1.0));
    let seed = [0.0, 0.0, 0.1, 0.0, 0.0, 0.0];
    match solve_ik(&model, &target, &seed, &options) {
        Err(KinematicsError::Unreachable {
            position_error_m,
            q_best,
            ..
        }) => {
            assert!(position_error_m > 0.5);
            assert!(model.limits.contains(&q_best, 0.0));
        }
        other => panic!("expected Unreachable, got {other:?}"),
    }
    // A point the arm could reach only by retracting the shaft end inside the 45 mm RCM zone.
    let shallow = model.fk(&[0.1, 0.1, 0.03, 0.0, 0.0, 0.0]);
    assert!(matches!(
        solve_ik(&model, &shallow, &[0.1, 0.1, 0.07, 0.0, 0.0, 0.0], &options),
        Err(KinematicsError::Unreachable { .. })
    ));
    // ...which is fine once the rule is switched off.
    let no_rule = IkOptions {
        min_shaft_end_m: None,
        ..IkOptions::default()
    };
    assert!(solve_ik(&model, &shallow, &[0.1, 0.1, 0.07, 0.0, 0.0, 0.0], &no_rule).is_ok());
}

#[test]
fn bad_seeds_are_rejected() {
    let model = hook_model();
    let target = model.fk(&[0.0, 0.0, 0.1, 0.0, 0.0, 0.0]);
    let err = solve_ik(&model, &target, &[0.0; 5], &IkOptions::default()).unwrap_err();
    assert!(err.to_string().contains("expected 6 joint values"), "{err}");
    let err = solve_ik(
        &model,
        &target,
        &[0.0, f64::NAN, 0.1, 0.0, 0.0, 0.0],
        &IkOptions::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("q[1]"), "{err}");
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]
    #[test]
    fn fk_ik_round_trip(
        q1 in -1.5f64..1.5, q2 in -0.9f64..0.9, q3 in 0.07f64..0.23,
        q4 in -4.0f64..4.0, q5 in -1.3f64..1.3, q6 in -1.3f64..1.3,
        d in prop::array::uniform6(-0.05f64..0.05),
    ) {
        let model = hook_model();
        let q = [q1, q2, q3, q4, q5, q6];
        let target = model.fk(&q);
        let mut seed = q;
        for i in 0..6 { seed[i] += if i == 2 { d[i] * 0.1 } else { d[i] }; }
        let sol = solve_ik(&model, &target, &seed, &IkOptions::default()).unwrap();
        let back = model.fk(&sol.q);
        prop_assert!((back.translation - target.translation).norm() < 1e-6);
        prop_assert!(geometry::rotation_angle_between(&back.rotation, &target.rotation) < 1e-5);
        prop_assert!(model.limits.contains(&sol.q, 0.0));
    }
}

#[test]
fn calibrated_and_ecm_models_solve_too() {
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let truth = kinematics::perturbed_model(
        &hook_model(),
        &kinematics::Perturbation::default().scaled(2.0),
        &mut rng,
    );
    let options = IkOptions::default();
    let stats = ik_statistics(&truth, &options, &random_ik_cases(&truth, &options, 500, 0.2, 0.01, 5));
    assert!(stats.rate() >= 0.998, "calibrated PSM: {stats:?}");

    let ecm = kinematics::ecm_nominal(kinematics::EcmScope::Up30).to_poe();
    let stats = ik_statistics(&ecm, &options, &random_ik_cases(&ecm, &options, 500, 0.2, 0.01, 6));
    assert!(stats.rate() >= 0.998, "ECM: {stats:?}");
}
