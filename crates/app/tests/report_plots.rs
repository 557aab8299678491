//! The report's pictures from a synthetic run: well-formed SVG with every series, no panic on
//! empty or broken input, the overlay through PNG and back, escaped HTML.

use app::report_plots::*;
use rand::{Rng, SeedableRng};

/// A curved path (quarter circle of radius 20 mm at 100 mm depth, a slight slope in depth),
/// tips following it with up to 0.5 mm noise per axis, energy on between 30% and 70% of the run.
fn synthetic_trace(n: usize) -> RunTrace {
    let r = 0.02;
    let path_c: Vec<[f64; 3]> = (0..=20)
        .map(|i| {
            let a = std::f64::consts::FRAC_PI_2 * i as f64 / 20.0;
            [r * a.cos(), r * a.sin(), 0.1 + 0.005 * a]
        })
        .collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let samples = (0..n)
        .map(|i| {
            let u = i as f64 / (n - 1).max(1) as f64;
            let a = std::f64::consts::FRAC_PI_2 * u;
            let truth = [r * a.cos(), r * a.sin(), 0.1 + 0.005 * a];
            let tip = [
                truth[0] + rng.random_range(-0.0005..0.0005),
                truth[1] + rng.random_range(-0.0005..0.0005),
                truth[2] + rng.random_range(-0.0005..0.0005),
            ];
            let err = |p: [f64; 3]| project_onto_path(&path_c, p).unwrap().distance_m;
            TraceSample {
                t_s: i as f64 * 0.01,
                tip_c: tip,
                true_tip_c: Some(truth),
                energy_on: (0.3..0.7).contains(&u),
                tracking_error_m: err(tip),
                true_error_m: Some(err(truth)),
                goal_index: (u * 20.0) as usize,
            }
        })
        .collect();
    let true_boundary_c = (0..200)
        .map(|i| {
            let a = std::f64::consts::FRAC_PI_2 * i as f64 / 199.0;
            [0.0201 * a.cos(), 0.0201 * a.sin(), 0.1 + 0.005 * a]
        })
        .collect();
    let deliveries_c = (0..5)
        .map(|i| {
            let a = std::f64::consts::FRAC_PI_2 * (0.35 + 0.07 * i as f64);
            [r * a.cos(), r * a.sin(), 0.1 + 0.005 * a]
        })
        .collect();
    RunTrace {
        path_c,
        samples,
        true_boundary_c,
        deliveries_c,
    }
}

fn hex(c: [u8; 3]) -> String {
    format!("#{:02X}{:02X}{:02X}", c[0], c[1], c[2])
}

/// Parses the SVG (panics with the parser's message if it is not well-formed XML) and counts
/// polylines stroked in each colour, circles filled in each colour, and the texts.
struct SvgSummary {
    polylines: std::collections::HashMap<String, usize>,
    lines: std::collections::HashMap<String, usize>,
    circles: std::collections::HashMap<String, usize>,
    rects: std::collections::HashMap<String, usize>,
    texts: Vec<String>,
}

fn summarise(svg: &str) -> SvgSummary {
    let doc = roxmltree::Document::parse(svg).unwrap_or_else(|e| panic!("not well-formed XML: {e}"));
    assert_eq!(doc.root_element().tag_name().name(), "svg");
    let mut s = SvgSummary {
        polylines: Default::default(),
        lines: Default::default(),
        circles: Default::default(),
        rects: Default::default(),
        texts: vec![],
    };
    for n in doc.descendants().filter(|n| n.is_element()) {
        match n.tag_name().name() {
            "polyline" | "path" => {
                if let Some(c) = n.attribute("stroke") {
                    *s.polylines.entry(c.to_string()).or_default() += 1;
                }
            }
            "line" => {
                if let Some(c) = n.attribute("stroke") {
                    *s.lines.entry(c.to_string()).or_default() += 1;
                }
            }
            "circle" => {
                if let Some(c) = n.attribute("fill").filter(|c| *c != "none") {
                    *s.circles.entry(c.to_string()).or_default() += 1;
                }
            }
            "rect" => {
                if let Some(c) = n.attribute("fill").filter(|c| *c != "none") {
                    *s.rects.entry(c.to_string()).or_default() += 1;
                }
            }
            "text" => s.texts.push(n.text().unwrap_or("").trim().to_string()),
            _ => {}
        }
    }
    s
}

fn count(map: &std::collections::HashMap<String, usize>, c: [u8; 3]) -> usize {
    map.get(&hex(c)).copied().unwrap_or(0)
}

#[test]
fn path_views_have_every_series_in_both_panels() {
    let trace = synthetic_trace(400);
    let svg = path_views_svg(&trace).unwrap();
    let s = summarise(&svg);
    // Two panels: one line per series and panel, plus the legend's samples in the top view.
    assert_eq!(count(&s.polylines, colours::PLANNED), 2 + 1, "{:?}", s.polylines);
    assert_eq!(count(&s.polylines, colours::MEASURED), 2 + 1);
    assert_eq!(count(&s.polylines, colours::TRUE_TIP), 2 + 1);
    // One energy-on interval: one thick segment per panel.
    assert_eq!(count(&s.polylines, colours::ENERGY_ON), 2 + 1);
    // 21 goal points per panel and a legend marker; 200 boundary points per panel and one.
    assert_eq!(count(&s.circles, colours::PLANNED), 2 * 21 + 1);
    assert_eq!(count(&s.circles, colours::BOUNDARY), 2 * 200 + 1);
    // Deliveries are crosses (two lines each) per panel, plus the legend's cross.
    assert_eq!(count(&s.lines, colours::DELIVERY), 2 * (2 * 5 + 1));
    for label in [
        "planned path",
        "goal points",
        "measured tip",
        "true tip",
        "tip, energy on",
        "true boundary",
        "energy delivery (true)",
        "X (mm)",
        "Y (mm)",
        "Z (mm)",
        "Top view (X right, Y down)",
    ] {
        assert!(s.texts.iter().any(|t| t == label), "no text {label:?} in {:?}", s.texts);
    }
}

#[test]
fn path_views_are_equal_aspect_with_y_down() {
    // Path along +Y only (image down): in the top view its polyline must go down the page,
    // and 10 mm in X and in Y must be the same number of pixels.
    let trace = RunTrace {
        path_c: vec![[0.0, 0.0, 0.1], [0.0, 0.01, 0.1], [0.01, 0.01, 0.1]],
        ..Default::default()
    };
    let svg = path_views_svg(&trace).unwrap();
    let doc = roxmltree::Document::parse(&svg).unwrap();
    let line = doc
        .descendants()
        .find(|n| n.tag_name().name() == "polyline" && n.attribute("stroke") == Some(hex(colours::PLANNED).as_str()))
        .expect("planned polyline");
    let pts: Vec<(f64, f64)> = line
        .attribute("points")
        .unwrap()
        .split_whitespace()
        .map(|p| {
            let (x, y) = p.split_once(',').unwrap();
            (x.parse().unwrap(), y.parse().unwrap())
        })
        .collect();
    assert_eq!(pts.len(), 3);
    let down_px = pts[1].1 - pts[0].1;
    let right_px = pts[2].0 - pts[1].0;
    assert!(down_px > 50.0, "Y grows down the page: {pts:?}");
    assert!((pts[1].0 - pts[0].0).abs() <= 1.0);
    assert!(
        (down_px - right_px).abs() <= 2.0,
        "equal aspect: {down_px} px vs {right_px} px"
    );
}

#[test]
fn error_over_time_has_both_errors_and_shading() {
    let trace = synthetic_trace(400);
    let s = summarise(&error_over_time_svg(&trace).unwrap());
    assert_eq!(count(&s.polylines, colours::MEASURED), 1 + 1);
    assert_eq!(count(&s.polylines, colours::TRUE_TIP), 1 + 1);
    // One energy-on interval and its legend swatch, shaded in the energy colour.
    assert_eq!(count(&s.rects, colours::ENERGY_ON), 1 + 1, "{:?}", s.rects);
    for label in [
        "tracking error (measured tip)",
        "true tip error",
        "energy on",
        "time (s)",
    ] {
        assert!(s.texts.iter().any(|t| t == label), "no text {label:?}");
    }
}

#[test]
fn energy_along_path_band_matches_the_on_samples() {
    let trace = synthetic_trace(400);
    let s = summarise(&energy_along_path_svg(&trace).unwrap());
    let on_pairs = trace.samples.windows(2).filter(|w| w[0].energy_on).count();
    let off_pairs = trace.samples.len() - 1 - on_pairs;
    assert_eq!(count(&s.rects, colours::ENERGY_ON), on_pairs);
    assert_eq!(count(&s.rects, [225, 225, 225]), off_pairs);
    assert_eq!(count(&s.polylines, colours::MEASURED), 1 + 1);
    assert_eq!(count(&s.polylines, colours::TRUE_TIP), 1 + 1);
    // 21 goal ticks.
    assert_eq!(count(&s.polylines, colours::PLANNED), 21);
    // Path length: a quarter turn of a helix, radius 20 mm, rising 5 mm per radian in depth:
    // (pi / 2) * sqrt(20^2 + 5^2) = 32.38 mm (the chords of 20 steps are 0.01 mm shorter).
    let len = s
        .texts
        .iter()
        .find_map(|t| t.strip_prefix("arc length along the planned path (mm, of "))
        .expect("arc length label");
    let len: f64 = len.trim_end_matches(')').parse().unwrap();
    assert!((len - 32.38).abs() < 0.05, "path length {len} mm");
}

#[test]
fn projection_onto_path_matches_geometry() {
    let path = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0]];
    let p = project_onto_path(&path, [1.2, 0.5, 0.0]).unwrap();
    assert!(
        (p.arc_length_m - 1.5).abs() < 1e-12 && (p.distance_m - 0.2).abs() < 1e-12,
        "{p:?}"
    );
    let p = project_onto_path(&path, [-1.0, 0.0, 0.0]).unwrap();
    assert!(p.arc_length_m == 0.0 && (p.distance_m - 1.0).abs() < 1e-12);
    let p = project_onto_path(&path[..1], [0.0, 3.0, 4.0]).unwrap();
    assert_eq!(p.distance_m, 5.0);
    assert!(project_onto_path(&[], [0.0; 3]).is_none());
    assert!(project_onto_path(&path, [f64::NAN, 0.0, 0.0]).is_none());
}

#[test]
fn empty_single_and_nan_inputs_give_valid_pictures() {
    let mut one = synthetic_trace(1);
    one.path_c.truncate(1);
    let mut nan = synthetic_trace(50);
    for (i, s) in nan.samples.iter_mut().enumerate() {
        if i % 7 == 0 {
            s.tip_c[1] = f64::NAN;
            s.tracking_error_m = f64::NAN;
            s.true_tip_c = None;
            s.true_error_m = None;
        }
        if i % 11 == 0 {
            s.t_s = f64::NAN;
        }
    }
    nan.path_c[3] = [f64::NAN; 3];
    nan.true_boundary_c.push([f64::INFINITY, 0.0, 0.0]);
    let all_nan = RunTrace {
        path_c: vec![[f64::NAN; 3]; 3],
        samples: (0..3)
            .map(|_| TraceSample {
                t_s: f64::NAN,
                tip_c: [f64::NAN; 3],
                true_tip_c: Some([f64::NAN; 3]),
                energy_on: true,
                tracking_error_m: f64::NAN,
                true_error_m: Some(f64::NAN),
                goal_index: 0,
            })
            .collect(),
        ..Default::default()
    };
    for (name, trace) in [
        ("empty", RunTrace::default()),
        ("one", one),
        ("nan", nan),
        ("all_nan", all_nan),
    ] {
        for (chart, svg) in [
            ("path", path_views_svg(&trace)),
            ("error", error_over_time_svg(&trace)),
            ("energy", energy_along_path_svg(&trace)),
        ] {
            let svg = svg.unwrap_or_else(|e| panic!("{name} {chart}: {e}"));
            let s = summarise(&svg);
            assert!(!s.texts.is_empty(), "{name} {chart}: no title");
            assert!(
                !svg.contains("NaN") && !svg.contains("inf"),
                "{name} {chart}: non-finite coordinates"
            );
        }
    }
    let empty = summarise(&error_over_time_svg(&RunTrace::default()).unwrap());
    assert!(empty.texts.iter().any(|t| t == "no samples"));
}

#[test]
fn overlay_png_round_trips_with_tint_and_path() {
    let (w, h) = (64, 48);
    let left = imaging::RgbImage::filled(w, h, 100);
    // Left half liver (class 3), a gallbladder square, the rest none.
    let classes: Vec<u8> = (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            if x < 32 {
                3
            } else if (40..50).contains(&x) && y < 10 {
                4
            } else {
                0
            }
        })
        .collect();
    let boundary: Vec<[f64; 2]> = (0..h).map(|y| [32.4, y as f64]).collect();
    let path = [[10.0, 40.0], [30.0, 40.0], [50.0, 40.0], [f64::NAN, 0.0], [1e12, -1e12]];
    let img = overlay_png_image(&left, &classes, &boundary, &path, Some([20.0, 20.0])).unwrap();
    let dir = std::env::temp_dir().join(format!("report_plots_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("overlay.png");
    assert!(!imaging::encode_png(&img).unwrap().is_empty());
    imaging::write_png(&file, &img).unwrap();
    let back = imaging::read_rgb(&file).unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    assert_eq!(back.size(), (w, h));
    assert_eq!(back, img);
    // Tint: 0.6 * 100 + 0.4 * tint.
    let liver = colours::TISSUE_TINTS[2].map(|t| (60.0 + 0.4 * f64::from(t)).round() as u8);
    assert_eq!(back.pixel(5, 5).unwrap(), liver);
    let gall = colours::TISSUE_TINTS[3].map(|t| (60.0 + 0.4 * f64::from(t)).round() as u8);
    assert_eq!(back.pixel(45, 5).unwrap(), gall);
    assert_eq!(back.pixel(60, 30).unwrap(), [100, 100, 100], "no class, no tint");
    assert_eq!(
        back.pixel(40, 40).unwrap(),
        colours::OVERLAY_PATH,
        "on the path between goals"
    );
    assert_eq!(
        back.pixel(32, 2).unwrap(),
        colours::OVERLAY_BOUNDARY,
        "boundary rounded to its pixel"
    );
    assert_eq!(back.pixel(31, 2).unwrap(), liver);
    assert_eq!(back.pixel(28, 20).unwrap(), colours::OVERLAY_TIP, "tip ring, radius 8");
}

#[test]
fn overlay_rejects_bad_classes() {
    let left = imaging::RgbImage::filled(4, 3, 0);
    let e = overlay_png_image(&left, &[0; 11], &[], &[], None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("11") && e.contains("4x3"), "{e}");
    let mut classes = vec![0u8; 12];
    classes[5] = 9;
    let e = overlay_png_image(&left, &classes, &[], &[], None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("classes[5]") && e.contains("= 9"), "{e}");
    let empty = imaging::RgbImage::filled(0, 0, 0);
    assert_eq!(
        overlay_png_image(&empty, &[], &[[0.0, 0.0]], &[], None).unwrap().size(),
        (0, 0)
    );
}

#[test]
fn html_page_escapes_text_and_embeds_figures() {
    let trace = synthetic_trace(100);
    let svg = error_over_time_svg(&trace).unwrap();
    let page = html_page(
        "Run <script>alert(1)</script>",
        &[HtmlSection {
            heading: "Tracking & energy".into(),
            paragraphs: vec!["<script>alert(2)</script>".into()],
            table: Some(HtmlTable {
                header: vec!["metric".into(), "value".into()],
                rows: vec![vec!["mean \"mm\"".into(), "<b>0.3</b>".into()]],
            }),
            figures: vec![
                HtmlFigure::Svg {
                    svg: format!("<?xml version=\"1.0\"?>\n{svg}"),
                    caption: "error <over> time".into(),
                },
                HtmlFigure::Png {
                    file: "overlay\".png".into(),
                    alt: "first frame".into(),
                    caption: String::new(),
                },
            ],
        }],
    );
    assert!(!page.contains("<script"), "{page}");
    assert!(page.contains("Run &lt;script&gt;alert(1)&lt;/script&gt;"));
    assert!(page.contains("<h2>Tracking &amp; energy</h2>"));
    assert!(page.contains("<td>mean &quot;mm&quot;</td><td>&lt;b&gt;0.3&lt;/b&gt;</td>"));
    assert!(page.contains("<img src=\"overlay&quot;.png\" alt=\"first frame\">"));
    assert!(page.contains("<figcaption>error &lt;over&gt; time</figcaption>"));
    assert!(!page.contains("<?xml"));
    assert!(page.contains(svg.trim()));
    // No external resources: the only URL is the SVG namespace.
    let urls = page.matches("http").count();
    assert_eq!(urls, page.matches("http://www.w3.org/2000/svg").count());
}
