//! The shipped model's predictions on the three committed simulator frames, bit for bit:
//! a 64-bit FNV-1a digest of every class pixel, every instrument mask pixel, and the bits of
//! every box, score and keypoint, written by the code before perception was pruned (commit
//! ebd8b11, x86-64 with AVX2). Refactoring that leaves the model's arithmetic alone must leave
//! these digests as they are; the tolerant check of the same frames is `model_bounds`.
//! `DISSECT_WRITE_DIGESTS=1` rewrites `tests/data/frames/digests.txt` (only for a new model).

use perception::model::Prediction;

struct Fnv(u64);

impl Fnv {
    fn bytes(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ b as u64).wrapping_mul(0x100_0000_01b3);
        }
    }
    fn f64(&mut self, v: f64) {
        self.bytes(&v.to_bits().to_le_bytes());
    }
    fn usize(&mut self, v: usize) {
        self.bytes(&(v as u64).to_le_bytes());
    }
}

/// Digest of one prediction: classes, then each tissue, then each instrument (class index in
/// `CLASS_NAMES` order, area, box, score, presence, the five keypoints `x, y, confidence` in
/// dataset order, the mask).
fn digest(p: &Prediction) -> u64 {
    let mut h = Fnv(0xcbf2_9ce4_8422_2325);
    h.bytes(&p.masks.classes.iter().map(|&c| c as u8).collect::<Vec<u8>>());
    for t in &p.masks.tissues {
        h.usize(t.class as usize);
        h.usize(t.area);
        t.bbox.iter().for_each(|&v| h.f64(v));
        h.f64(t.score);
    }
    for i in &p.instruments {
        h.usize(i.class as usize);
        h.usize(i.area);
        i.bbox.iter().for_each(|&v| h.f64(v));
        h.f64(i.score);
        h.f64(i.presence);
        for k in i.points.to_array() {
            h.f64(k.x);
            h.f64(k.y);
            h.f64(k.confidence);
        }
        h.bytes(&i.mask.iter().map(|&m| m as u8).collect::<Vec<u8>>());
    }
    h.0
}

#[test]
fn the_shipped_models_predictions_on_three_frames_are_those_written_before_pruning() {
    // The digests are the AVX2/FMA kernels' bits; the scalar fallback rounds differently.
    #[cfg(target_arch = "x86_64")]
    let same_kernels = is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma");
    #[cfg(not(target_arch = "x86_64"))]
    let same_kernels = false;
    if !same_kernels {
        eprintln!("skipped: the digests were written with the AVX2/FMA kernels, which this CPU lacks");
        return;
    }
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/frames");
    let predictor = perception::model::Predictor::shipped().unwrap();
    let names = ["sim_000000.png", "sim_000014.png", "sim_000051.png"];
    let got: Vec<String> = names
        .iter()
        .map(|name| {
            let image = imaging::read_rgb(dir.join(name)).unwrap();
            let p = predictor.predict(image.view());
            format!("{name} {} {:016x}", p.instruments.len(), digest(&p))
        })
        .collect();
    let path = dir.join("digests.txt");
    if std::env::var_os("DISSECT_WRITE_DIGESTS").is_some() {
        std::fs::write(&path, got.join("\n") + "\n").unwrap();
    }
    let want = std::fs::read_to_string(&path).unwrap();
    let want: Vec<&str> = want.lines().collect();
    assert_eq!(got, want);
}
