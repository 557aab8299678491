//! Tissue segmentation and instrument keypoints for dissect: the model ([`model`]) that turns a
//! rectified left endoscope image into tissue masks and instrument keypoints, its training on
//! COCO datasets, and the COCO side of perception: reading, validating and writing COCO datasets
//! and result files ([`coco::CocoDataset`], [`coco::Detection`]), the mask maths behind them
//! ([`coco::Rle`], [`coco::polygon`]), and COCO evaluation for `bbox`, `segm` and `keypoints`
//! ([`coco::evaluate`]) that reproduces pycocotools' `COCOeval` numbers, as the seed paper's
//! per-category AP table reports them.
//!
//! The model in one paragraph: one small encoder-decoder network ([`model::Net`], 16-64
//! channels, 0.13 M parameters, 320x256 input) outputs per-pixel class logits (nothing, four
//! tissues, three instruments) at a quarter of the image's resolution; decoding
//! ([`model::infer`]) upsamples the classes bilinearly, drops stray tissue fragments, makes one
//! instance per tissue and one per connected instrument region. A second network, the
//! instrument stage ([`model::instruments`], 0.15 M parameters), then reads each instrument's
//! class, mask and five keypoints from crops of the full-resolution image. Both are trained
//! from scratch with burn ([`model::train`], behind the default cargo feature `train`) and run
//! on plain folded convolutions ([`model::kernels`]) that give burn's numbers to 1e-4. A model
//! trained on simulator data of both scenes is built into the crate: [`model::Predictor::shipped`]
//! (any other model file: [`model::Predictor::load`]); see [`model`] for how it was made and
//! the README for how it scores.
//!
//! ```
//! use perception::model::{Class, Predictor, RgbView};
//!
//! let predictor = Predictor::shipped()?;
//! let rgb = vec![128u8; 64 * 48 * 3];
//! let prediction = predictor.predict(RgbView::new(64, 48, &rgb)?);
//! assert_eq!(prediction.masks.classes.len(), 64 * 48);
//! for instrument in &prediction.instruments {
//!     // Typed classes and named keypoints (pixel centres at integer coordinates).
//!     if instrument.class == Class::Pch {
//!         println!("hook tip at {:?}", instrument.points.hook_tip());
//!     }
//! }
//! # Ok::<(), perception::PerceptionError>(())
//! ```
//!
//! Conventions: pixel coordinates as COCO (x right, y down, pixel `(0, 0)` covers
//! `[0, 1) x [0, 1)`, boxes `[x, y, w, h]`); masks column-major as pycocotools; one error type,
//! [`PerceptionError`], whose messages name the offending item and field (`annotation 17: field
//! "bbox": expected 4 numbers, got 3`); nothing read from outside is unwrapped; results are
//! deterministic (parallel work is collected in a fixed order; ties in scores keep file order
//! as pycocotools' stable sort does); files are written to a temporary file, then renamed.
//!
//! The project's categories ([`model::Class`]) are the tissues `chicken_meat`, `chicken_skin`,
//! `pig_liver`, `pig_gallbladder` (masks only) and the instruments `LND`, `FBF`, `PCH` with
//! five keypoints each (`TipLeft`, `TipRight`, `TipCenter`, `Edge`, `Head` in COCO files;
//! [`model::InstrumentPoints`] in predictions).
//!
//! ```
//! use perception::coco::{evaluate_summary, parse_detections, CocoDataset, EvalParams, IouType};
//!
//! let gt = CocoDataset::from_json_str(r#"{
//!     "images": [{"id": 1, "width": 640, "height": 480}],
//!     "categories": [{"id": 2, "name": "chicken_skin"}],
//!     "annotations": [
//!         {"id": 1, "image_id": 1, "category_id": 2, "bbox": [10, 10, 50, 50], "area": 2500,
//!          "segmentation": [[10, 10, 60, 10, 60, 60, 10, 60]]},
//!         {"id": 2, "image_id": 1, "category_id": 2, "bbox": [200, 100, 80, 80], "area": 6400,
//!          "segmentation": [[200, 100, 280, 100, 280, 180, 200, 180]]}
//!     ]}"#, "gt.json")?;
//! // A hit, a false positive, then the second hit.
//! let dt = parse_detections(r#"[
//!     {"image_id": 1, "category_id": 2, "score": 0.9, "bbox": [10, 10, 50, 50]},
//!     {"image_id": 1, "category_id": 2, "score": 0.8, "bbox": [400, 300, 50, 50]},
//!     {"image_id": 1, "category_id": 2, "score": 0.7, "bbox": [200, 100, 80, 80]}
//! ]"#, "dt.json", &gt)?;
//! let summary = evaluate_summary(&gt, &dt, &EvalParams::new(IouType::Bbox))?;
//! // Interpolated precision is 1 up to recall 0.5 (51 of 101 recall points), 2/3 above.
//! let ap = (51.0 + 50.0 * 2.0 / 3.0) / 101.0;
//! assert!((summary.stats[0].value - ap).abs() < 1e-12);
//! assert_eq!(summary.stats[3].value, -1.0); // no small objects
//! assert_eq!(summary.per_category[0].name, "chicken_skin");
//! println!("{summary}");
//! # Ok::<(), perception::PerceptionError>(())
//! ```

pub mod coco;
mod error;
pub mod model;

pub use error::{PerceptionError, Result};
