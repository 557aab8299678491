//! However many instrument-coloured patches an image shows, decoding keeps at most
//! `InferOptions::max_instruments` of them (the largest) and the instrument stage reads no
//! more: the bound on the time one image can take.

use perception::model::infer::{decode, instrument_candidates, InferOptions};
use perception::model::{Predictor, RgbView, OUTPUT_CHANNELS};

/// A network output of `ow x oh` cells, liver everywhere but for square PCH blobs of the
/// given sides (cells) on a grid, three cells apart.
fn blobs_output(ow: usize, oh: usize, sides: &[usize]) -> Vec<f32> {
    let cells = ow * oh;
    let mut raw = vec![-5.0f32; OUTPUT_CHANNELS * cells];
    let liver = 3;
    let pch = 7;
    for c in 0..cells {
        raw[liver * cells + c] = 5.0;
    }
    let (mut i0, mut j0, mut row_height) = (1, 1, 0);
    for &side in sides {
        if i0 + side + 1 > ow {
            (i0, j0, row_height) = (1, j0 + row_height + 3, 0);
        }
        assert!(j0 + side < oh, "the blobs fit the output");
        for j in j0..j0 + side {
            for i in i0..i0 + side {
                raw[pch * cells + j * ow + i] = 9.0;
            }
        }
        i0 += side + 3;
        row_height = row_height.max(side);
    }
    raw
}

#[test]
fn fifty_blobs_give_the_largest_few_instruments() {
    let (ow, oh) = (160, 128);
    // 50 blobs of sides 2, 5 and 6 cells (8, 20 and 24 px at 640x512: about 64, 400 and 576
    // pixels).
    let sides: Vec<usize> = (0..50).map(|k| [2, 5, 6][k % 3]).collect();
    let raw = blobs_output(ow, oh, &sides);
    let unbounded = InferOptions {
        max_instruments: usize::MAX,
        ..InferOptions::default()
    };
    let (_, all) = decode(&raw, ow, oh, 640, 512, &unbounded);
    // Blobs of side 2 are below the 200 px of `min_instrument_area`.
    let big_enough = sides.iter().filter(|&&s| s > 2).count();
    assert_eq!(all.len(), big_enough);
    for k in [1, 4, 7] {
        let options = InferOptions {
            max_instruments: k,
            ..InferOptions::default()
        };
        let (_, kept) = decode(&raw, ow, oh, 640, 512, &options);
        assert_eq!(kept.len(), k);
        let mut areas: Vec<usize> = all.iter().map(|i| i.area).collect();
        areas.sort_by(|a, b| b.cmp(a));
        assert!(kept.iter().all(|i| i.area >= areas[k - 1]), "the largest {k} are kept");
        // Those kept are decoded as they are without the bound.
        assert!(kept.iter().all(|i| all.contains(i)));
    }
    assert!(InferOptions::default().max_instruments <= 4);
}

#[test]
fn candidates_are_the_largest_above_the_least_area_in_group_order() {
    // Index 0 is "no group".
    let areas = [999, 50, 400, 300, 800, 300, 200, 199];
    assert_eq!(instrument_candidates(&areas, 200, 10), [2, 3, 4, 5, 6]);
    assert_eq!(instrument_candidates(&areas, 200, 3), [2, 3, 4]);
    assert_eq!(instrument_candidates(&areas, 200, 1), [4]);
    assert_eq!(instrument_candidates(&areas, 200, 0), Vec::<usize>::new());
    assert_eq!(instrument_candidates(&areas, 1000, 4), Vec::<usize>::new());
}

/// 120 grey disks of radius 10-20 px on liver-red, at `w x h` (as `examples/worst_case_time.rs`
/// paints them: the shipped model sees 16 instrument candidates at 640x512).
fn grey_blobs(w: usize, h: usize) -> Vec<u8> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let disks: Vec<(f64, f64, f64)> = (0..120)
        .map(|_| {
            (
                rng.random_range(0.0..w as f64),
                rng.random_range(0.0..h as f64),
                rng.random_range(10.0..20.0),
            )
        })
        .collect();
    let mut out = Vec::with_capacity(w * h * 3);
    for v in 0..h {
        for u in 0..w {
            let grey = disks
                .iter()
                .any(|&(x, y, r)| (u as f64 - x).powi(2) + (v as f64 - y).powi(2) <= r * r);
            out.extend_from_slice(if grey { &[150, 150, 155] } else { &[150, 45, 40] });
        }
    }
    out
}

#[test]
fn the_shipped_model_reads_at_most_max_instruments_of_many_grey_blobs() {
    let mut predictor = Predictor::shipped().unwrap();
    let (w, h) = (640, 512);
    let image = grey_blobs(w, h);
    let view = RgbView::new(w, h, &image).unwrap();
    let small = perception::model::resize_rgb(view, predictor.config.input_size);
    let bound = predictor.options.max_instruments;
    predictor.options.max_instruments = usize::MAX;
    let unbounded = predictor.first_look(&small, view).instruments.len();
    // The shipped model sees more instrument candidates here than the bound lets through.
    assert!(unbounded > bound, "{unbounded} candidates");
    predictor.options.max_instruments = bound;
    let first = predictor.first_look(&small, view);
    assert_eq!(first.instruments.len(), bound);
    let prediction = predictor.finish(view, first);
    assert!(prediction.instruments.len() <= bound);
}

/// Every number of a prediction, in the order `examples/worst_case_time.rs --dump` writes
/// them: the sum of the class image's `(index + 1) * class`, each tissue's class, area, box
/// and score, each instrument's class, area, box, score, presence, keypoints and the sum of
/// its mask's pixel indices.
fn prediction_numbers(p: &perception::model::Prediction) -> Vec<f64> {
    let mut out = vec![p
        .masks
        .classes
        .iter()
        .enumerate()
        .map(|(k, &c)| (k as u64 + 1) * c as u64)
        .sum::<u64>() as f64];
    for t in &p.masks.tissues {
        out.extend([t.class as usize as f64, t.area as f64]);
        out.extend(t.bbox);
        out.push(t.score);
    }
    for i in &p.instruments {
        out.extend([i.class as usize as f64, i.area as f64]);
        out.extend(i.bbox);
        out.extend([i.score, i.presence]);
        out.extend(i.points.to_array().iter().flat_map(|k| [k.x, k.y, k.confidence]));
        let mask: usize = i.mask.iter().enumerate().filter(|(_, &m)| m).map(|(k, _)| k).sum();
        out.push(mask as f64);
    }
    out
}

/// The numbers of one line of a `--dump` file (after the image's path).
fn dumped_numbers(line: &str) -> Vec<f64> {
    let rest = line.split_once(' ').map_or("", |(_, r)| r);
    rest.split(|c: char| !(c.is_ascii_digit() || c == '.' || c == '-' || c == 'e'))
        .filter(|t| !t.is_empty() && t.chars().any(|c| c.is_ascii_digit()))
        .map(|t| t.parse().unwrap_or_else(|_| panic!("a number: {t}")))
        .collect()
}

#[test]
fn the_bound_leaves_the_shipped_models_predictions_on_simulator_frames_as_they_were() {
    // `expected.txt`: these frames' predictions by the code before `max_instruments` (see the
    // fixtures' README).
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/frames");
    let expected = std::fs::read_to_string(dir.join("expected.txt")).unwrap();
    let predictor = Predictor::shipped().unwrap();
    let mut frames = 0;
    for line in expected.lines() {
        let name = line.split(' ').next().unwrap();
        let image = imaging::read_rgb(dir.join(name)).unwrap();
        let got = prediction_numbers(&predictor.predict(image.view()));
        let want = dumped_numbers(line);
        assert_eq!(got.len(), want.len(), "{name}: as many tissues and instruments");
        // Bit for bit on the machine that wrote the file; the tolerance is for other
        // instruction sets' rounding in the networks.
        for (k, (g, w)) in got.iter().zip(&want).enumerate() {
            assert!(
                (g - w).abs() <= 1e-6 * w.abs().max(1.0),
                "{name}: number {k}: {g} against {w}"
            );
        }
        frames += 1;
    }
    assert!(frames >= 3);
}
