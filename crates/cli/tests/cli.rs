//! The command contract: outputs scripts depend on, and clear errors with a non-zero exit.

mod common;

use common::{dissect, scratch, stderr, stdout};

/// A simulated liver frame (seed 2) of the given size rendered into `dir`.
fn render_liver(dir: &std::path::Path, width: u32, height: u32) {
    let (w, h) = (width.to_string(), height.to_string());
    let o = dissect(&[
        "sim",
        "render",
        "--scene",
        "liver",
        "--seed",
        "2",
        "--width",
        &w,
        "--height",
        &h,
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn help_lists_every_subcommand() {
    let o = dissect(&["--help"]);
    assert!(o.status.success());
    let text = stdout(&o);
    for cmd in [
        "run",
        "kin",
        "calib",
        "bench",
        "kin fk",
        "kin ik",
        "calib arm-sim",
        "calib arm",
    ] {
        assert!(text.contains(cmd), "--help lacks '{cmd}':\n{text}");
    }
}

#[test]
fn fk_json_matches_the_dvrk_check_value_with_negative_values() {
    for args in [
        vec![
            "kin",
            "fk",
            "--arm",
            "psm",
            "--tool",
            "lnd",
            "--q=0.2,-0.3,0.15,0.4,0.3,-0.2",
            "--json",
        ],
        vec![
            "kin",
            "fk",
            "--arm",
            "psm",
            "--tool",
            "lnd",
            "--q",
            "0.2,-0.3,0.15,0.4,0.3,-0.2",
            "--json",
        ],
    ] {
        let o = dissect(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
        let p: Vec<f64> = v["position"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        for (a, b) in p.iter().zip([0.026278, 0.039921, -0.134903]) {
            assert!((a - b).abs() < 1e-5, "{p:?}");
        }
        assert!((v["rotation"][2][2].as_f64().unwrap() - (-0.990262)).abs() < 1e-5);
    }
}

#[test]
fn bad_arguments_are_named_and_fail() {
    let cases: [(&[&str], &str); 5] = [
        (&["kin", "fk", "--arm", "psm", "--q", "0,0"], "expected 6 joint values"),
        (&["kin", "fk", "--arm", "mtm", "--q", "0"], "--arm: 'mtm'"),
        (
            &["kin", "fk", "--arm", "psm", "--q", "0,0,x,0,0,0"],
            "--q: 'x' is not a number",
        ),
        (
            &[
                "calib",
                "arm",
                "--data",
                "/nonexistent/data.json",
                "--out",
                "/tmp/m.json",
            ],
            "/nonexistent/data.json",
        ),
        (
            &["bench", "tip", "--frames", "3", "--config", "/nonexistent/run.toml"],
            "/nonexistent/run.toml",
        ),
    ];
    for (args, message) in cases {
        let o = dissect(args);
        assert!(!o.status.success(), "{args:?} succeeded");
        assert!(stderr(&o).contains(message), "{args:?}: {}", stderr(&o));
    }
}

#[test]
fn calibration_round_trip_through_files() {
    let dir = scratch("cli-calib");
    let data = dir.join("data.json");
    let model = dir.join("model.json");
    let o = dissect(&[
        "calib",
        "arm-sim",
        "--arm",
        "ecm",
        "--seed",
        "3",
        "--samples",
        "400",
        "--heldout",
        "50",
        "--out",
        data.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = dissect(&[
        "calib",
        "arm",
        "--data",
        data.to_str().unwrap(),
        "--out",
        model.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    for axis in 0..3 {
        let cal = v["calibrated"]["mean_mm"][axis].as_f64().unwrap();
        let nom = v["nominal"]["mean_mm"][axis].as_f64().unwrap();
        assert!(cal < 0.3 && nom > cal, "{v}");
    }
    assert!(v["fit_seconds"].as_f64().unwrap() > 0.0);
    // The fitted model drives fk.
    let o = dissect(&[
        "kin",
        "fk",
        "--arm",
        "ecm",
        "--model",
        model.to_str().unwrap(),
        "--q",
        "0.1,0.2,0.1,0.3",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // A corrupted sample is named by index and field, and the old model file survives.
    let before = std::fs::read_to_string(&model).unwrap();
    let text = std::fs::read_to_string(&data).unwrap();
    let mut json: serde_json::Value = serde_json::from_str(&text).unwrap();
    json["samples"][5]["q"] = serde_json::json!([0.1, 0.2]);
    std::fs::write(&data, json.to_string()).unwrap();
    let o = dissect(&[
        "calib",
        "arm",
        "--data",
        data.to_str().unwrap(),
        "--out",
        model.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("samples[5].q"), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&model).unwrap(), before);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn ik_lines_in_lines_out_with_typed_unreachable() {
    let dir = scratch("cli-ik");
    let targets = dir.join("targets.jsonl");
    let out = dir.join("out.jsonl");
    let o = dissect(&[
        "kin",
        "fk",
        "--arm",
        "psm",
        "--tool",
        "hook",
        "--q=0.3,-0.2,0.14,0.5,-0.3,0.2",
        "--json",
    ]);
    let mut reachable: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    reachable["seed"] = serde_json::json!([0.25, -0.1, 0.13, 0.4, -0.2, 0.1]);
    let far =
        serde_json::json!({"position":[0.0,0.0,-1.0],"rotation":[[1,0,0],[0,1,0],[0,0,1]],"seed":[0,0,0.1,0,0,0]});
    std::fs::write(&targets, format!("{reachable}\n{far}\n")).unwrap();
    let o = dissect(&[
        "kin",
        "ik",
        "--arm",
        "psm",
        "--tool",
        "hook",
        "--targets",
        targets.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&out)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2);
    assert_eq!(lines[0]["converged"], true);
    for (q, expected) in lines[0]["q"]
        .as_array()
        .unwrap()
        .iter()
        .zip([0.3, -0.2, 0.14, 0.5, -0.3, 0.2])
    {
        assert!((q.as_f64().unwrap() - expected).abs() < 1e-6);
    }
    assert_eq!(lines[1]["error"], "unreachable");
    // A malformed line fails the run, names the line, and writes nothing.
    std::fs::remove_file(&out).unwrap();
    std::fs::write(&targets, format!("{reachable}\n{{\"position\":[0,0],\"seed\":[1]}}\n")).unwrap();
    let o = dissect(&[
        "kin",
        "ik",
        "--arm",
        "psm",
        "--tool",
        "hook",
        "--targets",
        targets.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("line 2"), "{}", stderr(&o));
    assert!(!out.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn calib_demo_writes_the_stage_report() {
    let dir = scratch("cli-calib-demo");
    let o = dissect(&["calib", "demo", "--out", dir.to_str().unwrap(), "--seed", "2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["arms"].as_array().unwrap().len(), 2);
    assert!(std::fs::read_to_string(dir.join("report.md"))
        .unwrap()
        .contains("calibrated vs markers"));
    assert!(dir.join("psm_model.json").exists() && dir.join("ecm_model.json").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn vision_eval_json_matches_the_pycocotools_fixtures() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../perception/tests/data/coco");
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("expected.json")).unwrap()).unwrap();
    let mut checked = 0;
    for case in expected["cases"].as_array().unwrap() {
        let fixture = case["fixture"].as_str().unwrap();
        let gt = root.join(fixture).join("gt.json");
        let dt = root.join(fixture).join(case["dt"].as_str().unwrap());
        let mut args = vec![
            "vision".to_string(),
            "eval".into(),
            "--gt".into(),
            gt.to_string_lossy().into_owned(),
            "--dt".into(),
            dt.to_string_lossy().into_owned(),
            "--iou-type".into(),
            case["iou_type"].as_str().unwrap().into(),
            "--json".into(),
        ];
        if let Some(sigmas) = case["kpt_sigmas"].as_array() {
            let s: Vec<String> = sigmas.iter().map(|v| v.to_string()).collect();
            args.push(format!("--kpt-sigmas={}", s.join(",")));
        }
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = dissect(&refs);
        assert!(o.status.success(), "{}", stderr(&o));
        let got: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
        let (a, b) = (got["stats"].as_array().unwrap(), case["stats"].as_array().unwrap());
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!(
                (x.as_f64().unwrap() - y.as_f64().unwrap()).abs() < 1e-4,
                "{fixture} {case}: {got}"
            );
        }
        checked += 1;
    }
    assert!(checked >= 3);
    let o = dissect(&[
        "vision",
        "eval",
        "--gt",
        "/nonexistent.json",
        "--dt",
        "x.json",
        "--iou-type",
        "bbox",
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("/nonexistent.json"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn sim_render_writes_every_ground_truth_file() {
    let dir = scratch("cli-render");
    let o = dissect(&[
        "sim",
        "render",
        "--scene",
        "chicken",
        "--seed",
        "4",
        "--width",
        "160",
        "--height",
        "128",
        "--instrument",
        "fbf",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    for f in [
        "left.png",
        "right.png",
        "left_rect.png",
        "right_rect.png",
        "disparity.pfm",
        "depth.pfm",
        "labels.png",
        "scene.json",
    ] {
        assert!(dir.join(f).exists(), "{f} missing");
    }
    let pfm = std::fs::read(dir.join("disparity.pfm")).unwrap();
    assert!(pfm.starts_with(b"Pf\n160 128\n-1.0\n"));
    assert_eq!(pfm.len(), b"Pf\n160 128\n-1.0\n".len() + 160 * 128 * 4);
    let scene: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("scene.json")).unwrap()).unwrap();
    for key in ["rectified", "raw", "instances", "keypoints", "boundary", "g_ct"] {
        assert!(!scene[key].is_null(), "scene.json lacks {key}");
    }
    assert_eq!(scene["rectified"]["width"], 160);
    assert!(scene["rectified"]["baseline_m"].as_f64().unwrap() > 0.004);
    assert_eq!(scene["keypoints"][0]["instrument"], "FBF");
    assert_eq!(scene["keypoints"][0]["names"].as_array().unwrap().len(), 5);
    let categories: Vec<&str> = scene["instances"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| i["category"].as_str().unwrap())
        .collect();
    assert_eq!(categories, ["chicken_meat", "chicken_skin", "FBF"]);
    // Bad values are named.
    let o = dissect(&["sim", "render", "--scene", "heart", "--out", dir.to_str().unwrap()]);
    assert!(
        !o.status.success() && stderr(&o).contains("--scene: 'heart'"),
        "{}",
        stderr(&o)
    );
    let o = dissect(&[
        "sim",
        "render",
        "--scene",
        "liver",
        "--width",
        "4000",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(!o.status.success() && stderr(&o).contains("4000"), "{}", stderr(&o));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn stereo_match_on_a_simulated_pair() {
    let dir = scratch("cli-match");
    render_liver(&dir, 192, 160);
    let (l, r) = (dir.join("left_rect.png"), dir.join("right_rect.png"));
    let out = dir.join("disp.pfm");
    let o = dissect(&[
        "stereo",
        "match",
        "--left",
        l.to_str().unwrap(),
        "--right",
        r.to_str().unwrap(),
        "--num-disp",
        "32",
        "--paths",
        "4",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert!(
        v["density"].as_f64().unwrap() > 0.5 && v["ms"].as_f64().unwrap() > 0.0,
        "{v}"
    );
    assert!(std::fs::read(&out).unwrap().starts_with(b"Pf\n192 160\n"));
    // An image of another size, and a bad path count, are refused by name.
    let small = dir.join("small");
    render_liver(&small, 160, 128);
    let o = dissect(&[
        "stereo",
        "match",
        "--left",
        l.to_str().unwrap(),
        "--right",
        small.join("right_rect.png").to_str().unwrap(),
        "--num-disp",
        "32",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success() && stderr(&o).contains("160"), "{}", stderr(&o));
    let o = dissect(&[
        "stereo",
        "match",
        "--left",
        l.to_str().unwrap(),
        "--right",
        r.to_str().unwrap(),
        "--num-disp",
        "32",
        "--paths",
        "6",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("--paths: 6"),
        "{}",
        stderr(&o)
    );
    let o = dissect(&[
        "stereo",
        "match",
        "--left",
        "/nonexistent.png",
        "--right",
        r.to_str().unwrap(),
        "--num-disp",
        "32",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("/nonexistent.png"),
        "{}",
        stderr(&o)
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn markers_detect_finds_the_six_ids_on_the_real_photo() {
    let data = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../calibration/tests/data/aruco");
    let image = data.join("singlemarkersoriginal.jpg");
    let camera = data.join("tutorial_camera_params.yml");
    let o = dissect(&[
        "markers",
        "detect",
        "--image",
        image.to_str().unwrap(),
        "--dict",
        "DICT_6X6_250",
        "--camera",
        camera.to_str().unwrap(),
        "--marker-length",
        "0.05",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let mut ids: Vec<i64> = v
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["id"].as_i64().unwrap())
        .collect();
    ids.sort();
    assert_eq!(ids, [23, 40, 62, 98, 124, 203]);
    for m in v.as_array().unwrap() {
        assert_eq!(m["corners"].as_array().unwrap().len(), 4);
        assert!(m["pose"]["position"][2].as_f64().unwrap() > 0.0);
    }
    let o = dissect(&[
        "markers",
        "detect",
        "--image",
        image.to_str().unwrap(),
        "--dict",
        "DICT_9X9",
        "--json",
    ]);
    assert!(!o.status.success() && stderr(&o).contains("DICT_9X9"), "{}", stderr(&o));
    let o = dissect(&[
        "markers",
        "detect",
        "--image",
        "/nonexistent.jpg",
        "--dict",
        "DICT_6X6_250",
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("/nonexistent.jpg"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn stereo_calibrate_rectify_and_cloud_on_the_real_chessboards() {
    let data = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../calibration/tests/data/stereo_calib");
    let dir = scratch("cli-stereo-calib");
    let calib = dir.join("calib.json");
    let left = format!("{}/left*.jpg", data.display());
    let right = format!("{}/right*.jpg", data.display());
    let info = dir.join("info");
    let o = dissect(&[
        "stereo",
        "calibrate",
        "--left",
        &left,
        "--right",
        &right,
        "--board",
        "9x6",
        "--square",
        "0.03",
        "--out",
        calib.to_str().unwrap(),
        "--camera-info",
        info.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["pairs_used"], 13);
    assert!(v["rms_stereo"].as_f64().unwrap() < 0.456, "{v}"); // OpenCV: 0.447 (+2%)
                                                               // The boards' true square size is not published; with squares of 30 mm the baseline is
                                                               // 3.345 squares (OpenCV's figure) in metres.
    assert!((v["baseline_m"].as_f64().unwrap() / 0.03 - 3.345).abs() < 0.035, "{v}");
    assert!(info.join("left.yaml").exists() && info.join("right.yaml").exists());
    let (l, r) = (data.join("left01.jpg"), data.join("right01.jpg"));
    let o = dissect(&[
        "stereo",
        "rectify",
        "--calib",
        calib.to_str().unwrap(),
        "--left",
        l.to_str().unwrap(),
        "--right",
        r.to_str().unwrap(),
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(dir.join("left_rect.png").exists() && dir.join("right_rect.png").exists());
    let ply = dir.join("cloud.ply");
    let o = dissect(&[
        "stereo",
        "cloud",
        "--calib",
        calib.to_str().unwrap(),
        "--left",
        l.to_str().unwrap(),
        "--right",
        r.to_str().unwrap(),
        "--num-disp",
        "64",
        "--out",
        ply.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let header = |path: &std::path::Path| -> String {
        let bytes = std::fs::read(path).unwrap();
        let end = bytes.windows(11).position(|w| w == b"end_header\n").unwrap();
        String::from_utf8(bytes[..end].to_vec()).unwrap()
    };
    // Mean depth over the cloud (binary: x y z float, r g b uchar per vertex).
    let mean_z = |path: &std::path::Path| -> f64 {
        let bytes = std::fs::read(path).unwrap();
        let pos = bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
        let zs: Vec<f64> = bytes[pos..]
            .chunks_exact(15)
            .map(|v| f32::from_le_bytes(v[8..12].try_into().unwrap()) as f64)
            .collect();
        zs.iter().sum::<f64>() / zs.len() as f64
    };
    // Points are in metres, and the header says so.
    let h = header(&ply);
    assert!(h.starts_with("ply\n"));
    assert!(h.contains("comment frame C (left rectified camera), unit: m\n"), "{h}");
    let z_m = mean_z(&ply);
    assert!(z_m > 0.1 && z_m < 2.0, "mean depth {z_m} m");
    // A square size that is not a positive length in metres is refused by name.
    let o = dissect(&[
        "stereo",
        "calibrate",
        "--left",
        &left,
        "--right",
        &right,
        "--board",
        "9x6",
        "--square",
        "0",
        "--out",
        calib.to_str().unwrap(),
    ]);
    assert!(!o.status.success() && stderr(&o).contains("square_m"), "{}", stderr(&o));
    // Unequal globs and a bad board are refused by name.
    let o = dissect(&[
        "stereo",
        "calibrate",
        "--left",
        &left,
        "--right",
        &format!("{}/right0*.jpg", data.display()),
        "--board",
        "9x6",
        "--square",
        "1",
        "--out",
        calib.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("paired in order"),
        "{}",
        stderr(&o)
    );
    let o = dissect(&[
        "stereo",
        "calibrate",
        "--left",
        &left,
        "--right",
        &right,
        "--board",
        "9by6",
        "--square",
        "1",
        "--out",
        calib.to_str().unwrap(),
    ]);
    assert!(!o.status.success() && stderr(&o).contains("9by6"), "{}", stderr(&o));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn vision_train_then_predict_through_files() {
    let dir = scratch("cli-vision");
    let data = dir.join("data");
    let o = dissect(&[
        "sim",
        "dataset",
        "--scene",
        "both",
        "--count",
        "4",
        "--seed",
        "5",
        "--out",
        data.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let model = dir.join("model.safetensors");
    // `vision train` on the dataset, writing `model`, with `extra` arguments.
    let bare = |extra: &[&str]| {
        let mut args = vec![
            "vision",
            "train",
            "--data",
            data.to_str().unwrap(),
            "--out",
            model.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        dissect(&args)
    };
    let train = |extra: &[&str]| {
        let mut args = vec![
            "--epochs",
            "2",
            "--batch",
            "2",
            "--channels",
            "4,8,8,8",
            "--instrument-epochs",
            "2",
            "--json",
        ];
        args.extend_from_slice(extra);
        bare(&args)
    };
    let o = train(&["--resume"]);
    assert!(
        !o.status.success() && stderr(&o).contains("state.json"),
        "{}",
        stderr(&o)
    );
    let o = train(&[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let reports: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(reports["whole_image"].as_array().unwrap().len(), 2);
    assert_eq!(reports["instruments"].as_array().unwrap().len(), 2);
    assert!(reports["whole_image"][0]["validation"]["segm_ap"].is_number());
    assert!(reports["instruments"][1]["validation"]["keypoints_ap"].is_number());
    assert!(model.exists() && dir.join("model.safetensors.train/state.json").exists());
    assert!(dir.join("model.safetensors.train/instruments_state.json").exists());
    let bytes = std::fs::read(&model).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    assert!(
        header.get("instruments.keypoints.weight").is_some(),
        "the stage's tensors are in the file"
    );
    // Resuming a finished run trains nothing more and says the same.
    let o = train(&["--resume"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let again: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(again["instruments"].as_array().unwrap().len(), 2);
    // A stage with no state yet (as if stopped in its first epoch) starts afresh on resume,
    // on the whole-image network in the file (its provenance that network's alone), and
    // writes the same file.
    std::fs::remove_file(dir.join("model.safetensors.train/instruments_state.json")).unwrap();
    let o = train(&["--resume"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        std::fs::read(&model).unwrap() == bytes,
        "the same model from a stage started afresh"
    );

    // Fine-tuning from the model; a model of another shape is refused, naming the file.
    let tuned = dir.join("tuned.safetensors");
    let tune = |channels: &str| {
        dissect(&[
            "vision",
            "train",
            "--data",
            data.to_str().unwrap(),
            "--out",
            tuned.to_str().unwrap(),
            "--epochs",
            "1",
            "--instrument-epochs",
            "0",
            "--batch",
            "2",
            "--channels",
            channels,
            "--init",
            model.to_str().unwrap(),
        ])
    };
    let o = tune("4,8,8,8");
    assert!(o.status.success() && tuned.exists(), "{}", stderr(&o));
    let o = tune("4,8,8,16");
    assert!(
        !o.status.success() && stderr(&o).contains("model.safetensors"),
        "{}",
        stderr(&o)
    );

    let dt = dir.join("dt.json");
    let overlays = dir.join("overlays");
    let images = format!("{}/images/0000*.png", data.display());
    let gt = data.join("annotations.json");
    let o = dissect(&[
        "vision",
        "predict",
        "--model",
        model.to_str().unwrap(),
        "--images",
        &images,
        "--out",
        dt.to_str().unwrap(),
        "--gt",
        gt.to_str().unwrap(),
        "--overlays",
        overlays.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let summary: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(summary["images"], 4);
    assert!(overlays.join("000003_overlay.png").exists());
    // The results are a valid COCO result file for that ground truth.
    let o = dissect(&[
        "vision",
        "eval",
        "--gt",
        gt.to_str().unwrap(),
        "--dt",
        dt.to_str().unwrap(),
        "--iou-type",
        "segm",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // Keypoint errors in pixels: one entry per instrument class, every true instrument with a
    // visible keypoint counted once, found or missed.
    let keypoints = |extra: &[&str]| {
        let mut args = vec![
            "vision",
            "keypoints",
            "--gt",
            gt.to_str().unwrap(),
            "--dt",
            dt.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        dissect(&args)
    };
    let o = keypoints(&["--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let errors: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let classes: Vec<&str> = errors
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["category"].as_str().unwrap())
        .collect();
    assert_eq!(classes, ["LND", "FBF", "PCH"]);
    let truth: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&gt).unwrap()).unwrap();
    let shown = truth["annotations"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|a| {
            a["keypoints"]
                .as_array()
                .is_some_and(|k| k.chunks(3).any(|p| p[2].as_f64() == Some(2.0)))
        })
        .count();
    let counted: u64 = errors
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["instances"].as_u64().unwrap())
        .sum();
    assert_eq!(counted as usize, shown);
    let o = keypoints(&["--min-iou", "0"]);
    assert!(!o.status.success() && stderr(&o).contains("min_iou"), "{}", stderr(&o));

    // Bad inputs are named and fail.
    let o = dissect(&[
        "vision",
        "predict",
        "--model",
        gt.to_str().unwrap(),
        "--images",
        &images,
        "--out",
        dt.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("annotations.json"),
        "{}",
        stderr(&o)
    );
    let o = dissect(&[
        "vision",
        "train",
        "--data",
        dir.join("nothing").to_str().unwrap(),
        "--out",
        model.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("annotations.json"),
        "{}",
        stderr(&o)
    );
    let o = train(&["--lr", "0"]);
    assert!(!o.status.success() && stderr(&o).contains("--lr"), "{}", stderr(&o));
    let o = train(&["--channels", "4,8"]);
    assert!(
        !o.status.success() && stderr(&o).contains("--channels"),
        "{}",
        stderr(&o)
    );
    // Nothing to train, or a whole-image network to keep without a model to keep it from.
    let o = bare(&["--epochs", "0", "--instrument-epochs", "0"]);
    assert!(
        !o.status.success() && stderr(&o).contains("nothing to train"),
        "{}",
        stderr(&o)
    );
    let o = bare(&["--epochs", "0"]);
    assert!(!o.status.success() && stderr(&o).contains("--init"), "{}", stderr(&o));
    // A device that is not one, and (in a build without the feature) one that is not built.
    let o = bare(&["--device", "tpu"]);
    assert!(
        !o.status.success() && stderr(&o).contains("--device") && stderr(&o).contains("'tpu'"),
        "{}",
        stderr(&o)
    );
    if !cfg!(feature = "wgpu") {
        let o = bare(&["--device", "wgpu"]);
        assert!(
            !o.status.success() && stderr(&o).contains("--features wgpu"),
            "{}",
            stderr(&o)
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}
