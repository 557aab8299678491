//! The model's parts that need no training: decoding a known network output, model files,
//! and the errors a bad dataset or model gets.

use burn::prelude::*;
use perception::model::infer::StageTimes;
use perception::model::infer::{
    box_holding_tips, decode, join_shaft_fragments, name_jaws_by_side, to_detections, InferOptions,
    ALTERNATIVE_CLASS_PROBABILITY,
};
use perception::model::instruments::{read_instruments, read_maps, InstrumentConfig, InstrumentNet, CELL_PX};
use perception::model::kernels::FastInstrumentNet;
use perception::model::train::seeded_net;
use perception::model::{
    jaw_tips_out_of_side_order, weights, Class, ImagePoint, Instrument, InstrumentPoints, Model, NetConfig, Prediction,
    Predictor, RgbView, TissueMasks, OUTPUT_CHANNELS,
};
use perception::PerceptionError;

/// A network output of `ow x oh` cells: liver left, gallbladder right, a PCH band across the
/// middle (the keypoint planes, which decoding does not read, all at -5).
fn synthetic_output(ow: usize, oh: usize) -> Vec<f32> {
    let cells = ow * oh;
    let mut raw = vec![-5.0f32; OUTPUT_CHANNELS * cells];
    for j in 0..oh {
        for i in 0..ow {
            let band = (oh / 2 - 4..oh / 2 + 4).contains(&j) && i < ow * 3 / 4;
            let class = if band {
                7
            } else if i < ow / 2 {
                3
            } else {
                4
            };
            raw[class * cells + j * ow + i] = 5.0;
        }
    }
    raw
}

#[test]
fn decoding_finds_tissues_and_the_instrument_and_leaves_its_keypoints_to_the_stage() {
    let (ow, oh) = (160, 128);
    let raw = synthetic_output(ow, oh);
    let (masks, instruments) = decode(&raw, ow, oh, 640, 512, &InferOptions::default());
    let classes: Vec<_> = masks.tissues.iter().map(|t| t.class).collect();
    assert_eq!(classes, [Class::PigLiver, Class::PigGallbladder]);
    assert!(masks.tissues.iter().all(|t| t.score > 0.99));
    assert_eq!(instruments.len(), 1);
    let pch = &instruments[0];
    assert_eq!(pch.class, Class::Pch);
    // The band covers cells 60..68 (rows) and 0..120 (columns): pixels 240..272 and 0..480,
    // give or take the half cell the bilinear boundary moves.
    let [x, y, w, h] = pch.bbox;
    assert_eq!(x, 0.0);
    assert!((y - 240.0).abs() <= 2.0 && (h - 32.0).abs() <= 4.0, "{:?}", pch.bbox);
    assert!((w - 480.0).abs() <= 2.0, "{:?}", pch.bbox);
    // The whole-image network's keypoint planes are not read: the stage places keypoints.
    assert_eq!(pch.points, InstrumentPoints::default());
}

/// The synthetic scene decoded with hesitant cells `(i, j)`: the logits of classes `first.0`
/// and `second.0` set to `first.1` and `second.1` there (the scene's own class has 5).
fn decode_with_hesitant_cells(
    cells: impl IntoIterator<Item = (usize, usize)>,
    first: (usize, f32),
    second: (usize, f32),
) -> TissueMasks {
    let (ow, oh) = (160, 128);
    let mut raw = synthetic_output(ow, oh);
    let plane = ow * oh;
    for (i, j) in cells {
        raw[first.0 * plane + j * ow + i] = first.1;
        raw[second.0 * plane + j * ow + i] = second.1;
    }
    decode(&raw, ow, oh, 640, 512, &InferOptions::default()).0
}

/// The liver is the scene's left half: 320 pixels wide, not stretched by strays further right.
fn assert_the_liver_is_the_left_half(masks: &TissueMasks) {
    let liver = masks.tissues.iter().find(|t| t.class == Class::PigLiver).unwrap();
    assert!((liver.bbox[2] - 320.0).abs() <= 4.0, "{:?}", liver.bbox);
}

#[test]
fn stray_tissue_cells_do_not_stretch_a_tissue_over_the_image() {
    // Three hesitant liver cells deep in the gallbladder (right half), gallbladder second.
    let masks = decode_with_hesitant_cells([(150, 10), (151, 10), (150, 11)], (3, 6.0), (4, 5.5));
    assert_the_liver_is_the_left_half(&masks);
    assert_eq!(
        masks.class_at(602, 42),
        Class::PigGallbladder,
        "the stray cells went to the gallbladder"
    );
}

#[test]
fn a_stray_dropped_into_a_class_already_checked_is_dropped_again() {
    // Nine hesitant gallbladder cells inside the PCH band (cut off from the gallbladder above
    // it), liver second: checked after the liver, they would become a liver stray at column
    // 100, far right of the liver, and stretch its box.
    let block = (62..65).flat_map(|j| (100..103).map(move |i| (i, j)));
    let masks = decode_with_hesitant_cells(block, (4, 6.0), (3, 5.8));
    assert_the_liver_is_the_left_half(&masks);
    assert_eq!(
        masks.class_at(101 * 4 + 2, 63 * 4 + 2),
        Class::Pch,
        "the cells went to the PCH band"
    );
}

/// A tiny seeded model, its whole-image network's shape and device, for the model-file tests.
fn tiny_net() -> (Device, NetConfig, Model) {
    let device = perception::model::default_device();
    let config = NetConfig {
        channels: [4, 8, 8, 8],
        input_size: [64, 48],
    };
    let image = seeded_net(&config, 3, &device);
    device.seed(9);
    let stage = InstrumentNet::new(&tiny_stage_config(), &device);
    (device, config, Model { image, stage })
}

fn tiny_stage_config() -> InstrumentConfig {
    InstrumentConfig {
        channels: [4, 8, 8, 8],
        crop_size: 32,
    }
}

#[test]
fn model_files_round_trip_and_bad_ones_are_named() {
    let (device, config, net) = tiny_net();
    let info = weights::ModelInfo {
        instruments: Some(tiny_stage_config()),
        ..weights::ModelInfo::new(config.clone(), serde_json::json!({"note": "test"}))
    };
    let dir = std::env::temp_dir().join(format!("dissect-model-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.safetensors");
    weights::save(&path, &net, &info).unwrap();
    let (loaded, loaded_info) = weights::load(&path, &device).unwrap();
    assert_eq!(loaded_info, info);
    let image: Vec<u8> = (0..128 * 96 * 3).map(|i| (i * 7 % 256) as u8).collect();
    let view = RgbView::new(128, 96, &image).unwrap();
    let a = Predictor::new(&net, config.clone()).raw_output(view).0;
    let b = Predictor::new(&loaded, config.clone()).raw_output(view).0;
    assert_eq!(a, b, "loaded weights give the same output");

    // Truncated, not a model, wrong shape.
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(dir.join("short.safetensors"), &bytes[..5]).unwrap();
    let e = weights::load(&dir.join("short.safetensors"), &device).unwrap_err();
    assert!(
        matches!(e, PerceptionError::Model { .. }) && e.to_string().contains("short.safetensors"),
        "{e}"
    );
    std::fs::write(dir.join("plain.safetensors"), b"\x02\x00\x00\x00\x00\x00\x00\x00{}").unwrap();
    let e = weights::load(&dir.join("plain.safetensors"), &device).unwrap_err();
    assert!(e.to_string().contains("not a dissect model"), "{e}");
    let other = NetConfig {
        channels: [4, 8, 8, 16],
        ..config.clone()
    };
    let mut lying = weights::to_bytes(&net, &weights::ModelInfo::new(other, serde_json::Value::Null)).unwrap();
    // Same tensors, metadata claiming another shape.
    std::fs::write(dir.join("lying.safetensors"), &lying).unwrap();
    let e = weights::load(&dir.join("lying.safetensors"), &device).unwrap_err();
    assert!(e.to_string().contains("lying.safetensors"), "{e}");
    lying.truncate(lying.len() - 10);
    std::fs::write(dir.join("cut.safetensors"), &lying).unwrap();
    assert!(weights::load(&dir.join("cut.safetensors"), &device).is_err());
    let missing = weights::load(&dir.join("missing.safetensors"), &device).unwrap_err();
    assert!(missing.to_string().contains("missing.safetensors"), "{missing}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_model_is_written_as_the_same_bytes_every_time() {
    let (device, config, net) = tiny_net();
    let info = weights::ModelInfo {
        instruments: Some(tiny_stage_config()),
        ..weights::ModelInfo::new(config, serde_json::json!({"seed": 3, "epoch": 1}))
    };
    // burn's writer keeps the metadata (format, producer, version, dissect_model) in a hash map
    // whose order differs between maps; eight writes would almost surely show two orders.
    let first = weights::to_bytes(&net, &info).unwrap();
    for _ in 0..7 {
        assert!(
            weights::to_bytes(&net, &info).unwrap() == first,
            "same network, same bytes"
        );
    }
    let n = u64::from_le_bytes(first[..8].try_into().unwrap()) as usize;
    assert_eq!(n % 8, 0, "header padded to 8 bytes");
    let header = std::str::from_utf8(&first[8..8 + n]).unwrap();
    let at = |key: &str| header.find(&format!("\"{key}\"")).unwrap();
    assert!(
        at("dissect_model") < at("format") && at("format") < at("producer") && at("producer") < at("version"),
        "metadata keys in sorted order: {header}"
    );
    // And it still reads as the same network.
    let path = std::env::temp_dir().join(format!("dissect-bytes-test-{}.safetensors", std::process::id()));
    std::fs::write(&path, &first).unwrap();
    let (loaded, loaded_info) = weights::load(&path, &device).unwrap();
    std::fs::remove_file(&path).ok();
    assert_eq!(loaded_info, info);
    assert!(
        weights::to_bytes(&loaded, &info).unwrap() == first,
        "a loaded model writes the bytes it was read from"
    );
}

#[test]
fn a_model_with_an_instrument_stage_round_trips_and_reads_the_same() {
    let (device, config, net) = tiny_net();
    let dir = std::env::temp_dir().join(format!("dissect-stage-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.safetensors");
    // The metadata records the stage whatever the caller's info says.
    weights::save(
        &path,
        &net,
        &weights::ModelInfo::new(config.clone(), serde_json::Value::Null),
    )
    .unwrap();
    let (loaded, info) = weights::load(&path, &device).unwrap();
    assert_eq!(info.instruments, Some(tiny_stage_config()));
    let image: Vec<u8> = (0..200 * 150 * 3).map(|i| (i * 13 % 251) as u8).collect();
    let view = RgbView::new(200, 150, &image).unwrap();
    let boxes = [[20.0, 30.0, 80.0, 40.0], [150.0, 100.0, 60.0, 60.0]];
    let a = read_instruments(&FastInstrumentNet::new(&net.stage), view, &boxes, true);
    let b = read_instruments(&FastInstrumentNet::new(&loaded.stage), view, &boxes, true);
    assert_eq!(a, b, "loaded weights read the same");
    assert_eq!(a.len(), 2);
    for r in &a {
        assert!(Class::from_index(r.class).is_some_and(Class::is_instrument));
        assert!(r.probability > 0.0 && r.probability <= 1.0);
        let mask = r.masks.first().expect("the mask head's logits");
        assert_eq!(
            mask.logits.len(),
            (32 / perception::model::instruments::MASK_CELL_PX).pow(2)
        );
        assert!(r
            .keypoints
            .iter()
            .all(|k| k.x.is_finite() && k.y.is_finite() && (0.0..=1.0).contains(&k.v)));
    }
    // A whole-image network alone reads as one, and is no model to predict with; one whose
    // metadata claims a stage it lacks is refused.
    weights::save_image_net(
        &path,
        &net.image,
        &weights::ModelInfo::new(config.clone(), serde_json::Value::Null),
    )
    .unwrap();
    let (_, info) = weights::load_image_net(&path, &device).unwrap();
    assert_eq!(info.instruments, None);
    let e = Predictor::load(&path).unwrap_err();
    assert!(e.to_string().contains("without an instrument stage"), "{e}");
    let bytes = std::fs::read(&path).unwrap();
    let text = String::from_utf8_lossy(&bytes);
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = text[8..8 + n].replace(
        r#"\"training\":null"#,
        r#"\"instruments\":{\"channels\":[4,8,8,8],\"crop_size\":32,\"upright_looks\":true,\"mask_head\":true},\"training\":null"#,
    );
    assert_ne!(header, text[8..8 + n], "metadata edited");
    let mut edited = (header.len() as u64).to_le_bytes().to_vec();
    edited.extend_from_slice(header.as_bytes());
    edited.extend_from_slice(&bytes[8 + n..]);
    std::fs::write(dir.join("claims.safetensors"), &edited).unwrap();
    let e = weights::load(&dir.join("claims.safetensors"), &device).unwrap_err();
    assert!(
        e.to_string().contains("claims.safetensors") && e.to_string().contains("missing"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_shipped_model_writes_the_bytes_of_its_file() {
    // Tensor names and order as when the stage was a field of the network: the file format
    // did not change with the model's shape in code.
    let (model, info) = weights::shipped_model().unwrap();
    assert!(weights::to_bytes(&model, &info).unwrap() == perception::model::SHIPPED_MODEL);
    assert!(Predictor::shipped().is_ok());
}

#[test]
fn bad_images_are_rejected() {
    let e = RgbView::new(10, 10, &[0u8; 299]).unwrap_err();
    assert!(e.to_string().contains("10x10") && e.to_string().contains("299"), "{e}");
}

#[test]
fn the_fast_path_computes_what_burn_computes() {
    let device = perception::model::default_device();
    let config = NetConfig {
        channels: [12, 24, 40, 64],
        input_size: [96, 64],
    };
    let image = seeded_net(&config, 4, &device);
    let stage = InstrumentNet::new(&tiny_stage_config(), &device);
    let predictor = Predictor::new(&Model { image, stage }, config.clone());
    let rgb: Vec<u8> = (0..96 * 64 * 3).map(|i| ((i * 37) % 253) as u8).collect();
    let fast = predictor.raw_output_of_input(&rgb).0;
    let slow = predictor.raw_output_with_burn(&rgb);
    assert_eq!(fast.len(), slow.len());
    let scale = slow.iter().fold(0f32, |m, v| m.max(v.abs()));
    let worst = fast.iter().zip(&slow).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(
        worst <= 1e-4 * scale.max(1.0),
        "worst difference {worst} (output scale {scale})"
    );
}

#[test]
fn the_instrument_stage_fast_path_computes_what_burn_computes() {
    // The shipped stage: trained batch-norm statistics, so the folding is exercised.
    let device = perception::model::default_device();
    let (model, _) = weights::shipped_model().unwrap();
    let stage = &model.stage;
    let size = stage.config().crop_size;
    let input: Vec<f32> = (0..3 * size * size)
        .map(|i| ((i * 37 % 253) as f32 / 126.0) - 1.0)
        .collect();
    let fast = FastInstrumentNet::new(stage);
    let cells = (size / CELL_PX).pow(2);
    let maps = fast.forward(&input, true);
    let (probabilities, logits) = read_maps(&maps, cells);
    let tensor = Tensor::<4>::from_data(TensorData::new(input, [1, 3, size, size]), &device);
    let slow = stage.forward(tensor);
    match (maps.mask, slow.mask_logits) {
        (Some(fast_mask), Some(slow_mask)) => {
            let slow_mask: Vec<f32> = slow_mask.into_data().try_to_vec().unwrap();
            assert_eq!(fast_mask.len(), slow_mask.len());
            let worst = fast_mask
                .iter()
                .zip(&slow_mask)
                .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(worst <= 1e-4, "mask logits differ by {worst}");
        }
        (None, None) => {}
        (a, b) => panic!("mask head in one path only: {} vs {}", a.is_some(), b.is_some()),
    }
    let slow_p: Vec<f32> = slow.log_probabilities.exp().into_data().try_to_vec().unwrap();
    let slow_logits: Vec<f32> = slow.class_logits.into_data().try_to_vec().unwrap();
    let fast_p: Vec<f32> = probabilities.concat();
    assert_eq!(fast_p.len(), slow_p.len());
    let worst = fast_p.iter().zip(&slow_p).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(worst <= 1e-5, "spatial probabilities differ by {worst}");
    for (a, b) in logits.iter().zip(&slow_logits) {
        assert!(
            (a - b).abs() <= 1e-4 * b.abs().max(1.0),
            "class logits {logits:?} vs {slow_logits:?}"
        );
    }
}

#[test]
fn an_instrument_of_doubtful_class_is_listed_under_each_class_it_may_be() {
    let (ow, oh) = (160, 128);
    let raw = synthetic_output(ow, oh);
    let (masks, mut instruments) = decode(&raw, ow, oh, 640, 512, &InferOptions::default());
    let pch = &mut instruments[0];
    // LND, FBF, PCH: the PCH most probable, the LND possible, the FBF below the floor.
    pch.class_probabilities = [0.3, ALTERNATIVE_CLASS_PROBABILITY / 2.0, 0.65];
    pch.presence = 0.8;
    pch.score = 0.8 * 0.65;
    let prediction = Prediction {
        masks,
        instruments,
        times: StageTimes::default(),
    };
    let ids = |name: &str| {
        ["pig_liver", "pig_gallbladder", "LND", "FBF", "PCH"]
            .iter()
            .position(|n| *n == name)
            .map(|i| i as i64 + 1)
    };
    let detections = to_detections(&prediction, 7, ids).unwrap();
    let instruments: Vec<(i64, f64)> = detections
        .iter()
        .filter(|d| d.keypoints.is_some())
        .map(|d| (d.category_id, d.score))
        .collect();
    assert_eq!(instruments.len(), 2, "{instruments:?}");
    assert_eq!(instruments[0].0, 5, "its own class first");
    assert!((instruments[0].1 - 0.52).abs() < 1e-12);
    assert_eq!(instruments[1].0, 3, "then the LND it may be");
    assert!((instruments[1].1 - 0.24).abs() < 1e-12);
    let boxes: Vec<_> = detections
        .iter()
        .filter(|d| d.keypoints.is_some())
        .map(|d| d.bbox)
        .collect();
    assert_eq!(boxes[0], boxes[1], "the same instrument");
}

/// An instrument whose mask is the box `[x, y, w, h]` of a 400x300 image, with `Edge` and `Head`
/// where given (the rest of its keypoints at `Edge`).
fn instrument(bbox: [usize; 4], edge: [f64; 2], head: [f64; 2], presence: f64) -> Instrument {
    let (width, height) = (400, 300);
    let mut mask = vec![false; width * height];
    for v in bbox[1]..bbox[1] + bbox[3] {
        for u in bbox[0]..bbox[0] + bbox[2] {
            mask[v * width + u] = true;
        }
    }
    let at = |p: [f64; 2]| ImagePoint {
        x: p[0],
        y: p[1],
        confidence: 0.9,
    };
    Instrument {
        class: Class::Pch,
        score: presence,
        instrument_probability: 0.9,
        class_probabilities: [0.0, 0.0, 1.0],
        presence,
        area: bbox[2] * bbox[3],
        bbox: bbox.map(|v| v as f64),
        mask,
        points: InstrumentPoints::from_array([at(edge), at(edge), at(edge), at(edge), at(head)]),
    }
}

#[test]
fn pieces_of_one_shaft_are_joined_and_other_instruments_are_not() {
    // A shaft running right from its wrist at x = 100, cut in two; a piece further along it
    // (and a little off: the axis is known to a few degrees); an instrument beside it; one in
    // front of the wrist.
    let main = instrument([90, 90, 60, 20], [100.0, 100.0], [130.0, 100.0], 0.8);
    let piece = instrument([250, 95, 60, 20], [260.0, 105.0], [280.0, 105.0], 0.3);
    let beside = instrument([250, 200, 60, 20], [260.0, 210.0], [290.0, 210.0], 0.5);
    let in_front = instrument([20, 90, 30, 20], [30.0, 100.0], [45.0, 100.0], 0.4);
    let out = join_shaft_fragments(vec![piece, beside.clone(), main, in_front.clone()], 400);
    assert_eq!(out.len(), 3, "{:?}", out.iter().map(|i| i.bbox).collect::<Vec<_>>());
    let joined = &out[0];
    assert_eq!(joined.bbox, [90.0, 90.0, 220.0, 25.0], "the union of the two boxes");
    assert_eq!(joined.area, 60 * 20 * 2);
    assert_eq!(joined.mask.iter().filter(|&&m| m).count(), 60 * 20 * 2);
    assert_eq!(joined.points.head.x, 130.0, "the surer piece's reading kept");
    assert_eq!(out[1].bbox, beside.bbox);
    assert_eq!(out[2].bbox, in_front.bbox);
}

#[test]
fn joined_pieces_that_overlap_count_their_shared_pixels_once() {
    // The stage's masks of two pieces of one shaft often overlap (each crop sees the shaft).
    let main = instrument([90, 90, 60, 20], [100.0, 100.0], [130.0, 100.0], 0.8);
    let piece = instrument([130, 92, 60, 20], [140.0, 102.0], [170.0, 102.0], 0.3);
    let out = join_shaft_fragments(vec![piece, main], 400);
    assert_eq!(out.len(), 1);
    let shared = 20 * 18;
    assert_eq!(out[0].area, 2 * 60 * 20 - shared);
    assert_eq!(out[0].area, out[0].mask.iter().filter(|&&m| m).count());
    assert_eq!(out[0].bbox, [90.0, 90.0, 100.0, 22.0]);
}

#[test]
fn a_piece_holding_an_instruments_tips_is_joined_to_it() {
    // A shaft running right from its wrist at x = 100, whose reading places the tips at
    // x = 70, in front of the wrist: the jaws, cut off by glare, are a piece of their own
    // there, read with more confidence than the shaft (so the joined instrument keeps their
    // reading). A piece at tips placed with too little confidence, and an instrument
    // elsewhere, stay apart.
    let with_tips = |mut inst: Instrument, at: [f64; 2], confidence: f64| {
        let tip = ImagePoint {
            x: at[0],
            y: at[1],
            confidence,
        };
        let p = &mut inst.points;
        (p.tip_left, p.tip_right, p.tip_centre) = (tip, tip, tip);
        inst
    };
    let shaft = with_tips(
        instrument([100, 90, 60, 20], [100.0, 100.0], [130.0, 100.0], 0.4),
        [70.0, 100.0],
        0.2,
    );
    let jaws = instrument([60, 92, 25, 16], [80.0, 100.0], [80.0, 80.0], 0.6);
    let unsure = with_tips(
        instrument([200, 200, 60, 20], [200.0, 210.0], [230.0, 210.0], 0.5),
        [180.0, 210.0],
        0.05,
    );
    let beside_it = instrument([170, 202, 15, 16], [175.0, 210.0], [176.0, 210.0], 0.3);
    let elsewhere = instrument([300, 20, 40, 20], [300.0, 30.0], [330.0, 30.0], 0.7);
    let out = join_shaft_fragments(
        vec![beside_it.clone(), shaft, elsewhere.clone(), jaws, unsure.clone()],
        400,
    );
    let boxes: Vec<_> = out.iter().map(|i| i.bbox).collect();
    assert_eq!(out.len(), 4, "{boxes:?}");
    let joined = out
        .iter()
        .find(|i| i.bbox == [60.0, 90.0, 100.0, 20.0])
        .expect("shaft and jaws joined");
    assert_eq!(joined.area, 60 * 20 + 25 * 16);
    assert_eq!(
        (joined.points.head.x, joined.points.head.y),
        (80.0, 80.0),
        "the surer reading kept: the jaws'"
    );
    assert_eq!(joined.presence, 0.6);
    for alone in [&elsewhere, &unsure, &beside_it] {
        assert!(boxes.contains(&alone.bbox), "{:?} stays apart: {boxes:?}", alone.bbox);
    }
}

#[test]
fn a_box_is_widened_to_hold_the_confident_tips_and_stays_in_the_image() {
    let kp = |x: f64, y: f64, confidence: f64| ImagePoint { x, y, confidence };
    let keypoints = InstrumentPoints::from_array([
        kp(40.3, 52.0, 0.9),  // TipLeft beyond the left and the bottom: widens both
        kp(400.0, 5.0, 0.2),  // TipRight unsure: ignored
        kp(639.6, 20.0, 0.8), // TipCenter in the last column: the box reaches the image's edge
        kp(0.0, 0.0, 1.0),    // Edge and Head never widen the box
        kp(700.0, 600.0, 1.0),
    ]);
    let widened = box_holding_tips([50.0, 10.0, 100.0, 40.0], &keypoints, 640, 512);
    assert_eq!(widened, [40.0, 10.0, 600.0, 43.0]);
    // Tips inside the box leave it as it was.
    let inside = InstrumentPoints::from_array([
        kp(60.0, 20.0, 1.0),
        kp(70.0, 30.0, 1.0),
        kp(80.0, 40.0, 1.0),
        kp(0.0, 0.0, 0.0),
        kp(0.0, 0.0, 0.0),
    ]);
    assert_eq!(
        box_holding_tips([50.0, 10.0, 100.0, 40.0], &inside, 640, 512),
        [50.0, 10.0, 100.0, 40.0]
    );
}

#[test]
fn a_forceps_tips_are_named_by_their_side_of_the_shaft_and_a_hooks_are_not() {
    // A wrist at (100, 100), the shaft's end 20 px behind it along each of four directions;
    // the tip turned a quarter to the left of the shaft's direction is on its left.
    let kp = |p: [f64; 2], confidence: f64| ImagePoint {
        x: p[0],
        y: p[1],
        confidence,
    };
    for (dx, dy) in [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.6, -0.8)] {
        let centre = [100.0, 100.0];
        let edge = [centre[0] - 20.0 * dx, centre[1] - 20.0 * dy];
        // Image y points down: the left of (dx, dy) is (dy, -dx).
        let left = [centre[0] + 10.0 * dx + 4.0 * dy, centre[1] + 10.0 * dy - 4.0 * dx];
        let right = [centre[0] + 10.0 * dx - 4.0 * dy, centre[1] + 10.0 * dy + 4.0 * dx];
        assert!(!jaw_tips_out_of_side_order(&[left, right, centre, edge]));
        assert!(jaw_tips_out_of_side_order(&[right, left, centre, edge]));
        // Both on the shaft's line: the order stays.
        let ahead = [centre[0] + 10.0 * dx, centre[1] + 10.0 * dy];
        assert!(!jaw_tips_out_of_side_order(&[ahead, ahead, centre, edge]));

        let mut forceps = instrument([80, 80, 40, 40], edge, [0.0, 0.0], 0.8);
        forceps.class = Class::Lnd;
        forceps.points.tip_left = kp(right, 0.3);
        forceps.points.tip_right = kp(left, 0.9);
        forceps.points.tip_centre = kp(centre, 0.7);
        let as_read = forceps.points;
        name_jaws_by_side(&mut forceps);
        // The tips swap with their confidences; nothing else moves.
        assert_eq!(forceps.points.tip_left, as_read.tip_right);
        assert_eq!(forceps.points.tip_right, as_read.tip_left);
        assert_eq!(forceps.points.to_array()[2..], as_read.to_array()[2..]);
        name_jaws_by_side(&mut forceps);
        assert_eq!(forceps.points.tip_left, as_read.tip_right, "named once, named for good");
        // A hook's tips are its tip and its bend, not sides: they keep their names.
        let mut hook = Instrument {
            class: Class::Pch,
            points: as_read,
            ..forceps.clone()
        };
        name_jaws_by_side(&mut hook);
        assert_eq!(hook.points, as_read);
    }
}
