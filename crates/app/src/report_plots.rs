//! The run report's pictures and its HTML page, drawn from plain data the loop records.
//!
//! Charts are SVG strings drawn with `plotters` (its SVG backend, no font features: titles,
//! axis labels and legends are `<text>` elements that the browser lays out; plotters sizes
//! them with a rough width estimate, 0.7 em per character). The overlay on the first frame is
//! an RGB image drawn with plotters' bitmap backend, which cannot draw text without a font
//! feature, so goal points there are marked by shape (start, every tenth, end), not numbered.
//! The HTML page is static: inline CSS and SVG, PNGs by relative file name, no JavaScript.
//!
//! Positions are in the left rectified camera frame C, in metres; the pictures show millimetres.
//!
//! ```
//! use app::report_plots::*;
//! let path_c = vec![[0.0, 0.0, 0.10], [0.01, 0.002, 0.101], [0.02, 0.0, 0.102]];
//! let samples = (0..20)
//!     .map(|i| {
//!         let t = i as f64 * 0.05;
//!         TraceSample {
//!             t_s: t,
//!             tip_c: [0.02 * t, 0.0003, 0.10 + 0.002 * t],
//!             true_tip_c: None,
//!             energy_on: i >= 5,
//!             tracking_error_m: 0.0003,
//!             true_error_m: None,
//!             goal_index: i / 10,
//!         }
//!     })
//!     .collect();
//! let trace = RunTrace { path_c, samples, true_boundary_c: vec![], deliveries_c: vec![] };
//! let svg = path_views_svg(&trace).unwrap();
//! assert!(svg.starts_with("<svg"));
//! let page = html_page(
//!     "Run <1>",
//!     &[HtmlSection {
//!         heading: "Path".into(),
//!         figures: vec![HtmlFigure::Svg { svg, caption: "Path and tip".into() }],
//!         ..Default::default()
//!     }],
//! );
//! assert!(page.contains("Run &lt;1&gt;"));
//! ```

use anyhow::{anyhow, bail, Result};
use plotters::coord::Shift;
use plotters::prelude::*;

/// What one run recorded, for its report.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RunTrace {
    /// Planned goal points in order, left rectified camera frame C, metres.
    pub path_c: Vec<[f64; 3]>,
    /// One sample per control cycle.
    pub samples: Vec<TraceSample>,
    /// The simulator's true tissue boundary in C (may be empty: real robot).
    pub true_boundary_c: Vec<[f64; 3]>,
    /// True positions of energy delivery in C (may be empty).
    pub deliveries_c: Vec<[f64; 3]>,
}

/// One control cycle of a run.
#[derive(Clone, Debug, PartialEq)]
pub struct TraceSample {
    pub t_s: f64,
    /// The tip as the loop measured it (fused), C, metres.
    pub tip_c: [f64; 3],
    /// The true tip (simulator only).
    pub true_tip_c: Option<[f64; 3]>,
    pub energy_on: bool,
    /// Distance of the measured tip to the planned path (paper's metric), metres.
    pub tracking_error_m: f64,
    /// Distance of the true tip to the planned path, metres (simulator only).
    pub true_error_m: Option<f64>,
    pub goal_index: usize,
}

/// Series colours, `[r, g, b]`, shared by the charts so a reader learns them once.
pub mod colours {
    /// The planned path and its goal points.
    pub const PLANNED: [u8; 3] = [31, 119, 180];
    /// The measured (fused) tip and its tracking error.
    pub const MEASURED: [u8; 3] = [255, 127, 14];
    /// The true tip and its error (simulator only).
    pub const TRUE_TIP: [u8; 3] = [44, 160, 44];
    /// Energy on: tip segments, shaded intervals, the on band.
    pub const ENERGY_ON: [u8; 3] = [214, 39, 40];
    /// The true tissue boundary.
    pub const BOUNDARY: [u8; 3] = [110, 110, 110];
    /// True energy delivery positions.
    pub const DELIVERY: [u8; 3] = [148, 103, 189];
    /// Overlay: boundary pixels.
    pub const OVERLAY_BOUNDARY: [u8; 3] = [255, 255, 0];
    /// Overlay: the planned path polyline.
    pub const OVERLAY_PATH: [u8; 3] = [0, 255, 255];
    /// Overlay: the tip marker.
    pub const OVERLAY_TIP: [u8; 3] = [255, 0, 255];
    /// Overlay tints of classes 1..=4 (tissues in `perception::model::Class` order:
    /// chicken meat, chicken skin, pig liver, pig gallbladder).
    pub const TISSUE_TINTS: [[u8; 3]; 4] = [[230, 60, 60], [240, 200, 60], [60, 90, 230], [40, 200, 80]];
    /// Overlay tint of the instrument classes (5 and up).
    pub const INSTRUMENT_TINT: [u8; 3] = [200, 200, 200];
}

/// Where a point lies along a piecewise-linear path.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PathProjection {
    /// Arc length from the first goal point to the nearest point on the path, metres.
    pub arc_length_m: f64,
    /// Distance from the point to the path, metres.
    pub distance_m: f64,
}

/// The nearest point on the polyline through `path_c`: its arc length and distance (the
/// paper's tip-to-path metric). `None` for an empty path or a non-finite point; non-finite goal
/// points are skipped.
pub fn project_onto_path(path_c: &[[f64; 3]], p: [f64; 3]) -> Option<PathProjection> {
    if !finite3(p) {
        return None;
    }
    let path: Vec<[f64; 3]> = path_c.iter().copied().filter(|q| finite3(*q)).collect();
    let first = *path.first()?;
    let mut best = PathProjection {
        arc_length_m: 0.0,
        distance_m: dist3(first, p),
    };
    let mut s0 = 0.0;
    for w in path.windows(2) {
        let (a, b) = (w[0], w[1]);
        let ab = sub3(b, a);
        let len2 = dot3(ab, ab);
        let len = len2.sqrt();
        let u = if len2 > 0.0 {
            (dot3(sub3(p, a), ab) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let q = [a[0] + u * ab[0], a[1] + u * ab[1], a[2] + u * ab[2]];
        let d = dist3(q, p);
        if d < best.distance_m {
            best = PathProjection {
                arc_length_m: s0 + u * len,
                distance_m: d,
            };
        }
        s0 += len;
    }
    Some(best)
}

const PANEL_W: u32 = 640;
const PANEL_H: u32 = 560;
const CHART_W: u32 = 1000;
const CHART_H: u32 = 420;
/// Lines longer than this are thinned by a stride (a report SVG stays a few hundred kB).
const MAX_LINE_POINTS: usize = 4000;
const FONT: &str = "sans-serif";

fn rgb(c: [u8; 3]) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

fn finite3(p: [f64; 3]) -> bool {
    p.iter().all(|v| v.is_finite())
}

fn sub3(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot3(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn dist3(a: [f64; 3], b: [f64; 3]) -> f64 {
    let d = sub3(a, b);
    dot3(d, d).sqrt()
}

/// Every `k`-th point (and the last) so at most about `MAX_LINE_POINTS` remain.
fn thin<T: Copy>(pts: &[T]) -> Vec<T> {
    if pts.len() <= MAX_LINE_POINTS {
        return pts.to_vec();
    }
    let k = pts.len().div_ceil(MAX_LINE_POINTS);
    let mut out: Vec<T> = pts.iter().step_by(k).copied().collect();
    if (pts.len() - 1) % k != 0 {
        out.extend(pts.last().copied());
    }
    out
}

/// Splits a sequence of optional points into runs of consecutive finite ones (a NaN breaks a line).
fn finite_runs(pts: impl IntoIterator<Item = Option<(f64, f64)>>) -> Vec<Vec<(f64, f64)>> {
    let mut runs = vec![];
    let mut cur: Vec<(f64, f64)> = vec![];
    for p in pts {
        match p {
            Some((x, y)) if x.is_finite() && y.is_finite() => cur.push((x, y)),
            _ => {
                if !cur.is_empty() {
                    runs.push(std::mem::take(&mut cur));
                }
            }
        }
    }
    if !cur.is_empty() {
        runs.push(cur);
    }
    runs
}

/// Data bounds of finite points, padded by 5% and at least `min_span` wide; a default window
/// when there are none.
fn bounds(pts: impl IntoIterator<Item = (f64, f64)>, min_span: f64) -> ((f64, f64), (f64, f64)) {
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for (x, y) in pts {
        if x.is_finite() && y.is_finite() {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
    }
    if x0 > x1 {
        return ((-min_span, min_span), (-min_span, min_span));
    }
    (pad(x0, x1, min_span), pad(y0, y1, min_span))
}

fn pad(lo: f64, hi: f64, min_span: f64) -> (f64, f64) {
    let span = (hi - lo).max(min_span);
    let mid = 0.5 * (lo + hi);
    let half = 0.5 * span * 1.1;
    (mid - half, mid + half)
}

/// Widens one range so a millimetre is the same number of pixels on both axes.
fn equal_aspect(x: (f64, f64), y: (f64, f64), px_w: f64, px_h: f64) -> ((f64, f64), (f64, f64)) {
    let mm_per_px = ((x.1 - x.0) / px_w.max(1.0)).max((y.1 - y.0) / px_h.max(1.0));
    let widen = |r: (f64, f64), px: f64| {
        let mid = 0.5 * (r.0 + r.1);
        let half = 0.5 * mm_per_px * px.max(1.0);
        (mid - half, mid + half)
    };
    (widen(x, px_w), widen(y, px_h))
}

/// One chart line: its points (`None` breaks it), colour and legend label.
type ErrorLine<'a> = (&'a Vec<Option<(f64, f64)>>, [u8; 3], &'static str);

/// The measured and true tips' error lines (NaN gaps break them) with their legend.
fn draw_error_lines<'a, DB: DrawingBackend + 'a>(
    chart: &mut ChartContext<
        'a,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    series: [ErrorLine<'_>; 2],
) -> Result<()> {
    for (points, colour, label) in series {
        let c = rgb(colour);
        let mut labelled = false;
        for run in finite_runs(thin(points)) {
            let s = chart
                .draw_series(LineSeries::new(run, c.stroke_width(2)))
                .map_err(draw_err)?;
            if !labelled {
                s.label(label)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
                labelled = true;
            }
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font((FONT, 14))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(draw_err)?;
    Ok(())
}

fn draw_err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow!("drawing a report chart: {e}")
}

type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;

/// A chart with nothing to show: its title and why.
fn note(area: &Area, text: &str) -> Result<()> {
    let (w, h) = area.dim_in_pixel();
    area.draw(&Text::new(
        text.to_string(),
        (w as i32 / 2, h as i32 / 2),
        TextStyle::from((FONT, 18).into_font()).pos(plotters::style::text_anchor::Pos::new(
            plotters::style::text_anchor::HPos::Center,
            plotters::style::text_anchor::VPos::Center,
        )),
    ))
    .map_err(draw_err)?;
    Ok(())
}

/// Which coordinates of a C point a panel shows: (horizontal, downward).
#[derive(Clone, Copy)]
enum View {
    /// X right, Y down, as in the image.
    Top,
    /// X right, depth Z down (away from the camera).
    Side,
}

impl View {
    /// Plot coordinates in mm; the downward axis is negated (plotters' y grows upward) and
    /// its labels negated back.
    fn mm(self, p: [f64; 3]) -> Option<(f64, f64)> {
        if !finite3(p) {
            return None;
        }
        let down = match self {
            View::Top => p[1],
            View::Side => p[2],
        };
        Some((p[0] * 1e3, -down * 1e3))
    }
}

/// Two panels side by side: the top view (X right, Y down, as in the image) and the side view
/// (X right, depth Z down), millimetres, equal aspect. Planned path with its goal points,
/// measured tips (thick where energy was on), true tips and the true boundary when known,
/// delivery points; a legend.
pub fn path_views_svg(trace: &RunTrace) -> Result<String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (2 * PANEL_W, PANEL_H)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        let (top, side) = root.split_horizontally(PANEL_W);
        path_panel(&top, trace, View::Top, "Top view (X right, Y down)", "Y (mm)", true)?;
        path_panel(
            &side,
            trace,
            View::Side,
            "Side view (X right, depth Z down)",
            "Z (mm)",
            false,
        )?;
        root.present().map_err(draw_err)?;
    }
    Ok(svg)
}

fn path_panel(area: &Area, trace: &RunTrace, view: View, title: &str, y_desc: &str, legend: bool) -> Result<()> {
    let area = area.titled(title, (FONT, 20)).map_err(draw_err)?;
    let path: Vec<Option<(f64, f64)>> = trace.path_c.iter().map(|p| view.mm(*p)).collect();
    let tips: Vec<Option<(f64, f64)>> = trace.samples.iter().map(|s| view.mm(s.tip_c)).collect();
    let true_tips: Vec<Option<(f64, f64)>> = trace
        .samples
        .iter()
        .map(|s| s.true_tip_c.and_then(|p| view.mm(p)))
        .collect();
    let boundary: Vec<(f64, f64)> = trace.true_boundary_c.iter().filter_map(|p| view.mm(*p)).collect();
    let deliveries: Vec<(f64, f64)> = trace.deliveries_c.iter().filter_map(|p| view.mm(*p)).collect();

    let all = path
        .iter()
        .chain(&tips)
        .chain(&true_tips)
        .flatten()
        .copied()
        .chain(boundary.iter().copied())
        .chain(deliveries.iter().copied());
    let (xr, yr) = bounds(all, 2.0);

    // Build once to learn the plotting area's size (building draws nothing), then with ranges
    // widened to equal aspect.
    let (pw, ph) = ChartBuilder::on(&area)
        .margin(12)
        .x_label_area_size(42)
        .y_label_area_size(58)
        .build_cartesian_2d(0.0..1.0, 0.0..1.0)
        .map_err(draw_err)?
        .plotting_area()
        .dim_in_pixel();
    let (xr, yr) = equal_aspect(xr, yr, f64::from(pw), f64::from(ph));
    let mut chart = ChartBuilder::on(&area)
        .margin(12)
        .x_label_area_size(42)
        .y_label_area_size(58)
        .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)
        .map_err(draw_err)?;
    // Tick labels in whole mm unless the window is only a few mm wide.
    let decimals = if (xr.1 - xr.0).min(yr.1 - yr.0) < 8.0 { 1 } else { 0 };
    chart
        .configure_mesh()
        .x_desc("X (mm)")
        .y_desc(y_desc)
        .y_label_formatter(&|v| format!("{:.*}", decimals, -v + 0.0))
        .x_label_formatter(&|v| format!("{:.*}", decimals, v))
        .label_style((FONT, 14))
        .draw()
        .map_err(draw_err)?;

    if !boundary.is_empty() {
        let c = rgb(colours::BOUNDARY);
        chart
            .draw_series(boundary.iter().map(|p| Circle::new(*p, 1, c.filled())))
            .map_err(draw_err)?
            .label("true boundary")
            .legend(move |(x, y)| Circle::new((x + 10, y), 2, c.filled()));
    }

    let planned = rgb(colours::PLANNED);
    let mut labelled = false;
    for run in finite_runs(path.iter().copied()) {
        let s = chart
            .draw_series(LineSeries::new(run, planned.stroke_width(2)))
            .map_err(draw_err)?;
        if !labelled {
            s.label("planned path")
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], planned.stroke_width(2)));
            labelled = true;
        }
    }
    let goals: Vec<(f64, f64)> = path.iter().flatten().copied().collect();
    if !goals.is_empty() {
        chart
            .draw_series(goals.iter().map(|p| Circle::new(*p, 3, planned.filled())))
            .map_err(draw_err)?
            .label("goal points")
            .legend(move |(x, y)| Circle::new((x + 10, y), 3, planned.filled()));
    }

    let true_c = rgb(colours::TRUE_TIP);
    let mut labelled = false;
    for run in finite_runs(thin(&true_tips)) {
        let s = chart
            .draw_series(LineSeries::new(run, true_c.stroke_width(1)))
            .map_err(draw_err)?;
        if !labelled {
            s.label("true tip")
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], true_c.stroke_width(1)));
            labelled = true;
        }
    }

    let measured = rgb(colours::MEASURED);
    let mut labelled = false;
    for run in finite_runs(thin(&tips)) {
        let s = chart
            .draw_series(LineSeries::new(run, measured.stroke_width(1)))
            .map_err(draw_err)?;
        if !labelled {
            s.label("measured tip")
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], measured.stroke_width(1)));
            labelled = true;
        }
    }

    // Energy on: the measured tip's track over each on interval, thick.
    let energy = rgb(colours::ENERGY_ON);
    let mut labelled = false;
    for run in energy_runs(&trace.samples) {
        let pts: Vec<Option<(f64, f64)>> = trace.samples[run].iter().map(|s| view.mm(s.tip_c)).collect();
        for seg in finite_runs(thin(&pts)) {
            let s = chart
                .draw_series(LineSeries::new(seg, energy.stroke_width(3)))
                .map_err(draw_err)?;
            if !labelled {
                s.label("tip, energy on")
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], energy.stroke_width(3)));
                labelled = true;
            }
        }
    }

    if !deliveries.is_empty() {
        let c = rgb(colours::DELIVERY);
        chart
            .draw_series(deliveries.iter().map(|p| Cross::new(*p, 4, c.stroke_width(2))))
            .map_err(draw_err)?
            .label("energy delivery (true)")
            .legend(move |(x, y)| Cross::new((x + 10, y), 4, c.stroke_width(2)));
    }

    if legend {
        let all = path
            .iter()
            .chain(&tips)
            .flatten()
            .copied()
            .chain(boundary.iter().copied());
        chart
            .configure_series_labels()
            .position(emptiest_corner(all, xr, yr))
            .label_font((FONT, 14))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(draw_err)?;
    }
    if goals.is_empty() && trace.samples.is_empty() {
        note(&area, "no path and no samples")?;
    }
    Ok(())
}

/// The legend's corner: the quarter of the window with the fewest data points, so the legend
/// hides as little as possible.
fn emptiest_corner(pts: impl Iterator<Item = (f64, f64)>, x: (f64, f64), y: (f64, f64)) -> SeriesLabelPosition {
    let (xm, ym) = (0.5 * (x.0 + x.1), 0.5 * (y.0 + y.1));
    // Upper left, upper right, lower left, lower right (plot y grows upward).
    let mut n = [0usize; 4];
    for (px, py) in pts {
        n[usize::from(py < ym) * 2 + usize::from(px >= xm)] += 1;
    }
    let corners = [
        SeriesLabelPosition::UpperLeft,
        SeriesLabelPosition::UpperRight,
        SeriesLabelPosition::LowerLeft,
        SeriesLabelPosition::LowerRight,
    ];
    // Ties go to the upper right, the usual place.
    let best = [1, 0, 3, 2].into_iter().min_by_key(|&i| n[i]).unwrap_or(1);
    corners[best].clone()
}

/// Index ranges of consecutive samples with energy on.
fn energy_runs(samples: &[TraceSample]) -> Vec<std::ops::Range<usize>> {
    let mut runs = vec![];
    let mut start = None;
    for (i, s) in samples.iter().enumerate() {
        match (s.energy_on, start) {
            (true, None) => start = Some(i),
            (false, Some(a)) => {
                runs.push(a..i);
                start = None;
            }
            _ => {}
        }
    }
    if let Some(a) = start {
        runs.push(a..samples.len());
    }
    runs
}

/// Energy-on time intervals `[t_first_on, t_first_off_after]` (to the last sample's time when
/// energy was still on at the end); samples with a non-finite time are skipped.
fn energy_intervals(samples: &[TraceSample]) -> Vec<(f64, f64)> {
    let timed: Vec<&TraceSample> = samples.iter().filter(|s| s.t_s.is_finite()).collect();
    let mut out = vec![];
    let mut start = None;
    for s in &timed {
        match (s.energy_on, start) {
            (true, None) => start = Some(s.t_s),
            (false, Some(a)) => {
                out.push((a, s.t_s));
                start = None;
            }
            _ => {}
        }
    }
    if let (Some(a), Some(last)) = (start, timed.last()) {
        out.push((a, last.t_s));
    }
    out
}

/// Tracking error and true error (mm) against time (s), energy-on intervals shaded.
pub fn error_over_time_svg(trace: &RunTrace) -> Result<String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (CHART_W, CHART_H)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        let area = root
            .titled("Tip-to-path error over time", (FONT, 20))
            .map_err(draw_err)?;
        let tracking: Vec<Option<(f64, f64)>> = trace
            .samples
            .iter()
            .map(|s| Some((s.t_s, s.tracking_error_m * 1e3)))
            .collect();
        let truth: Vec<Option<(f64, f64)>> = trace
            .samples
            .iter()
            .map(|s| s.true_error_m.map(|e| (s.t_s, e * 1e3)))
            .collect();
        let all = tracking.iter().chain(&truth).flatten().copied();
        let ((t0, t1), (_, e1)) = bounds(all, 1.0);
        let (t0, t1) = if trace.samples.iter().any(|s| s.t_s.is_finite()) {
            (t0, t1)
        } else {
            (0.0, 1.0)
        };
        let e1 = e1.max(0.5);
        let mut chart = ChartBuilder::on(&area)
            .margin(12)
            .x_label_area_size(42)
            .y_label_area_size(58)
            .build_cartesian_2d(t0..t1, 0.0..e1)
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .x_desc("time (s)")
            .y_desc("distance to planned path (mm)")
            .label_style((FONT, 14))
            .draw()
            .map_err(draw_err)?;

        let shade = rgb(colours::ENERGY_ON);
        let intervals = energy_intervals(&trace.samples);
        if !intervals.is_empty() {
            chart
                .draw_series(
                    intervals
                        .iter()
                        .map(|(a, b)| Rectangle::new([(*a, 0.0), (*b, e1)], shade.mix(0.15).filled())),
                )
                .map_err(draw_err)?
                .label("energy on")
                .legend(move |(x, y)| Rectangle::new([(x, y - 6), (x + 20, y + 6)], shade.mix(0.15).filled()));
        }
        draw_error_lines(
            &mut chart,
            [
                (&tracking, colours::MEASURED, "tracking error (measured tip)"),
                (&truth, colours::TRUE_TIP, "true tip error"),
            ],
        )?;
        if trace.samples.is_empty() {
            note(&area, "no samples")?;
        }
        root.present().map_err(draw_err)?;
    }
    Ok(svg)
}

/// Along the planned path's arc length (mm; each tip projected onto the path): a band that is
/// red where energy was on, and below it the tip's distance from the path (measured, and true
/// when known). Goal points are ticks on the band.
pub fn energy_along_path_svg(trace: &RunTrace) -> Result<String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (CHART_W, CHART_H)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        let area = root
            .titled("Energy along the planned path", (FONT, 20))
            .map_err(draw_err)?;
        let (band_area, dist_area) = area.split_vertically(110);

        let measured: Vec<Option<(f64, f64)>> = trace
            .samples
            .iter()
            .map(|s| project_onto_path(&trace.path_c, s.tip_c).map(|p| (p.arc_length_m * 1e3, p.distance_m * 1e3)))
            .collect();
        let truth: Vec<Option<(f64, f64)>> = trace
            .samples
            .iter()
            .map(|s| {
                s.true_tip_c
                    .and_then(|t| project_onto_path(&trace.path_c, t))
                    .map(|p| (p.arc_length_m * 1e3, p.distance_m * 1e3))
            })
            .collect();
        let goal_s: Vec<f64> = goal_arc_lengths_mm(&trace.path_c);
        let path_len = goal_s.last().copied().unwrap_or(0.0);
        let all = measured
            .iter()
            .chain(&truth)
            .flatten()
            .copied()
            .chain(goal_s.iter().map(|s| (*s, 0.0)));
        let ((s0, s1), (_, d1)) = bounds(all, 1.0);
        let (s0, s1) = if goal_s.is_empty() { (0.0, 1.0) } else { (s0, s1) };
        let d1 = d1.max(0.5);

        let margin = 12;
        let y_label = 58;
        let mut band = ChartBuilder::on(&band_area)
            .margin_left(margin)
            .margin_right(margin)
            .margin_top(4)
            .x_label_area_size(0)
            .y_label_area_size(y_label)
            .build_cartesian_2d(s0..s1, 0.0..1.0)
            .map_err(draw_err)?;
        band.configure_mesh()
            .disable_mesh()
            .y_labels(0)
            .x_labels(0)
            .y_desc("energy")
            .label_style((FONT, 14))
            .draw()
            .map_err(draw_err)?;
        let on = rgb(colours::ENERGY_ON);
        let off = RGBColor(225, 225, 225);
        // Off first, then on over it: where the tip went back, on stays visible.
        for (want_on, colour) in [(false, off), (true, on)] {
            let rects: Vec<Rectangle<(f64, f64)>> = trace
                .samples
                .windows(2)
                .zip(measured.windows(2))
                .filter(|(s, _)| s[0].energy_on == want_on)
                .filter_map(|(_, m)| match (m[0], m[1]) {
                    (Some((a, _)), Some((b, _))) if a.is_finite() && b.is_finite() => {
                        let (lo, hi) = if a <= b { (a, b) } else { (b, a) };
                        Some(Rectangle::new([(lo, 0.2), (hi.max(lo + 1e-3), 0.9)], colour.filled()))
                    }
                    _ => None,
                })
                .collect();
            band.draw_series(rects).map_err(draw_err)?;
        }
        let planned = rgb(colours::PLANNED);
        band.draw_series(
            goal_s
                .iter()
                .map(|s| PathElement::new(vec![(*s, 0.0), (*s, 0.2)], planned.stroke_width(1))),
        )
        .map_err(draw_err)?;
        if goal_s.is_empty() {
            note(&band_area, "no planned path")?;
        }

        let mut chart = ChartBuilder::on(&dist_area)
            .margin(margin)
            .x_label_area_size(42)
            .y_label_area_size(y_label)
            .build_cartesian_2d(s0..s1, 0.0..d1)
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .x_desc(format!("arc length along the planned path (mm, of {path_len:.1})"))
            .y_desc("tip to path (mm)")
            .label_style((FONT, 14))
            .draw()
            .map_err(draw_err)?;
        draw_error_lines(
            &mut chart,
            [
                (&measured, colours::MEASURED, "measured tip"),
                (&truth, colours::TRUE_TIP, "true tip"),
            ],
        )?;
        if trace.samples.is_empty() && !goal_s.is_empty() {
            note(&dist_area, "no samples")?;
        }
        root.present().map_err(draw_err)?;
    }
    Ok(svg)
}

/// Arc length of each finite goal point from the first, mm.
fn goal_arc_lengths_mm(path_c: &[[f64; 3]]) -> Vec<f64> {
    let path: Vec<[f64; 3]> = path_c.iter().copied().filter(|q| finite3(*q)).collect();
    let mut s = 0.0;
    let mut out = Vec::with_capacity(path.len());
    for (i, p) in path.iter().enumerate() {
        if i > 0 {
            s += dist3(path[i - 1], *p) * 1e3;
        }
        out.push(s);
    }
    out
}

/// How strongly a class tint covers the image (the tissue stays readable underneath).
const TINT_ALPHA: f64 = 0.4;

/// The model's classes as the overlay's class ids (its `classes`).
pub fn class_ids(classes: &[perception::model::Class]) -> Vec<u8> {
    classes.iter().map(|&c| c as u8).collect()
}

/// The first frame with the perception result on it: tissues tinted by class (semi-transparent),
/// boundary pixels, the planned path as a polyline with its goal points marked (a filled circle
/// at the start, a ring every tenth goal, a filled square at the end, dots between), and the
/// tip as a cross in a circle. `classes` holds one class per pixel, row-major (0 = none,
/// 1..=4 tissues, 5.. instruments as `perception::model::Class`). Non-finite pixel
/// coordinates are skipped; anything outside the image is clipped.
pub fn overlay_png_image(
    left: &imaging::RgbImage,
    classes: &[u8],
    boundary_px: &[[f64; 2]],
    path_px: &[[f64; 2]],
    tip_px: Option<[f64; 2]>,
) -> Result<imaging::RgbImage> {
    let (w, h) = left.size();
    if classes.len() != w * h {
        bail!(
            "overlay: classes has {} values, the {w}x{h} image has {} pixels",
            classes.len(),
            w * h
        );
    }
    let (wu, hu) = match (u32::try_from(w), u32::try_from(h)) {
        (Ok(a), Ok(b)) if u64::from(a) * u64::from(b) * 3 <= u64::from(u32::MAX) => (a, b),
        _ => bail!("overlay: image {w}x{h} is too large to draw on"),
    };
    let mut out = left.clone();
    for (i, (&class, px)) in classes.iter().zip(out.data_mut().chunks_exact_mut(3)).enumerate() {
        let tint = match class {
            0 => continue,
            1..=4 => colours::TISSUE_TINTS[usize::from(class) - 1],
            c if usize::from(c) < 8 => colours::INSTRUMENT_TINT,
            c => bail!(
                "overlay: classes[{i}] (pixel {}, {}) = {c} is not a class 0..=7",
                i % w,
                i / w
            ),
        };
        for (v, t) in px.iter_mut().zip(tint) {
            *v = (f64::from(*v) * (1.0 - TINT_ALPHA) + f64::from(t) * TINT_ALPHA).round() as u8;
        }
    }
    if w == 0 || h == 0 {
        return Ok(out);
    }
    // Points far outside the image are dropped (they break the polyline): plotters' wide-line
    // rasteriser subtracts coordinates in i32 and would overflow on saturated ones.
    let (wf, hf) = (w as f64, h as f64);
    let to_px = |p: [f64; 2]| -> Option<(i32, i32)> {
        let inside = (-wf - 16.0..=2.0 * wf + 16.0).contains(&p[0]) && (-hf - 16.0..=2.0 * hf + 16.0).contains(&p[1]);
        inside.then(|| (p[0].round() as i32, p[1].round() as i32))
    };
    {
        let backend = BitMapBackend::<plotters::backend::RGBPixel>::with_buffer_and_format(out.data_mut(), (wu, hu))
            .map_err(|e| anyhow!("overlay: bitmap of {w}x{h}: {e}"))?;
        let area = backend.into_drawing_area();
        let b = rgb(colours::OVERLAY_BOUNDARY);
        for p in boundary_px.iter().filter_map(|p| to_px(*p)) {
            area.draw_pixel(p, &b).map_err(draw_err)?;
        }
        let path = rgb(colours::OVERLAY_PATH);
        let path_pts: Vec<Option<(f64, f64)>> = path_px
            .iter()
            .map(|p| to_px(*p).map(|(x, y)| (f64::from(x), f64::from(y))))
            .collect();
        for run in finite_runs(path_pts) {
            let run: Vec<(i32, i32)> = run.iter().map(|(x, y)| (*x as i32, *y as i32)).collect();
            area.draw(&PathElement::new(run, path.stroke_width(2)))
                .map_err(draw_err)?;
        }
        let goals: Vec<(i32, i32)> = path_px.iter().filter_map(|p| to_px(*p)).collect();
        let last = goals.len().saturating_sub(1);
        for (i, g) in goals.iter().enumerate() {
            if i == last && i > 0 {
                area.draw(&Rectangle::new([(g.0 - 4, g.1 - 4), (g.0 + 4, g.1 + 4)], path.filled()))
                    .map_err(draw_err)?;
            } else if i == 0 {
                area.draw(&Circle::new(*g, 5, path.filled())).map_err(draw_err)?;
            } else if i % 10 == 0 {
                area.draw(&Circle::new(*g, 5, path.stroke_width(2))).map_err(draw_err)?;
            } else {
                area.draw(&Circle::new(*g, 2, path.filled())).map_err(draw_err)?;
            }
        }
        if let Some(t) = tip_px.and_then(to_px) {
            let c = rgb(colours::OVERLAY_TIP);
            area.draw(&Circle::new(t, 8, c.stroke_width(2))).map_err(draw_err)?;
            area.draw(&Cross::new(t, 5, c.stroke_width(2))).map_err(draw_err)?;
        }
        area.present().map_err(draw_err)?;
    }
    Ok(out)
}

/// One section of the HTML report.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct HtmlSection {
    pub heading: String,
    /// Plain text, escaped.
    pub paragraphs: Vec<String>,
    pub table: Option<HtmlTable>,
    pub figures: Vec<HtmlFigure>,
}

/// A table of plain-text cells (escaped).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct HtmlTable {
    pub header: Vec<String>,
    pub rows: Vec<Vec<String>>,
}

/// A picture in a section.
#[derive(Clone, Debug, PartialEq)]
pub enum HtmlFigure {
    /// SVG markup inserted as is (this module's charts; an XML declaration is dropped).
    Svg { svg: String, caption: String },
    /// A PNG next to the page, by relative file name.
    Png { file: String, alt: String, caption: String },
}

/// Text with `& < > " '` escaped, for element content and quoted attributes.
pub fn escape_html(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

const CSS: &str = "body{font-family:sans-serif;max-width:1300px;margin:2em auto;padding:0 1em;color:#222}\
h1{border-bottom:2px solid #1f77b4}h2{margin-top:1.6em;border-bottom:1px solid #ccc}\
table{border-collapse:collapse;margin:1em 0}th,td{border:1px solid #bbb;padding:.3em .7em;text-align:right}\
th{background:#eef}td:first-child,th:first-child{text-align:left}\
figure{margin:1em 0}figure svg,figure img{max-width:100%;height:auto;border:1px solid #ddd}\
figcaption{color:#555;font-size:.9em}";

/// A self-contained static page: inline CSS, inline SVG, PNGs by relative name, no JavaScript.
/// All text (title, headings, paragraphs, cells, captions, file names) is escaped.
pub fn html_page(title: &str, sections: &[HtmlSection]) -> String {
    use std::fmt::Write;
    let mut h = String::new();
    let t = escape_html(title);
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>{t}</title>\n\
         <style>{CSS}</style>\n</head>\n<body>\n<h1>{t}</h1>\n"
    );
    for s in sections {
        let _ = writeln!(h, "<section>\n<h2>{}</h2>", escape_html(&s.heading));
        for p in &s.paragraphs {
            let _ = writeln!(h, "<p>{}</p>", escape_html(p));
        }
        if let Some(table) = &s.table {
            h.push_str("<table>\n");
            if !table.header.is_empty() {
                h.push_str("<thead><tr>");
                for c in &table.header {
                    let _ = write!(h, "<th>{}</th>", escape_html(c));
                }
                h.push_str("</tr></thead>\n");
            }
            h.push_str("<tbody>\n");
            for row in &table.rows {
                h.push_str("<tr>");
                for c in row {
                    let _ = write!(h, "<td>{}</td>", escape_html(c));
                }
                h.push_str("</tr>\n");
            }
            h.push_str("</tbody>\n</table>\n");
        }
        for f in &s.figures {
            h.push_str("<figure>\n");
            let caption = match f {
                HtmlFigure::Svg { svg, caption } => {
                    h.push_str(strip_xml_declaration(svg));
                    h.push('\n');
                    caption
                }
                HtmlFigure::Png { file, alt, caption } => {
                    let _ = writeln!(h, "<img src=\"{}\" alt=\"{}\">", escape_html(file), escape_html(alt));
                    caption
                }
            };
            if !caption.is_empty() {
                let _ = writeln!(h, "<figcaption>{}</figcaption>", escape_html(caption));
            }
            h.push_str("</figure>\n");
        }
        h.push_str("</section>\n");
    }
    h.push_str("</body>\n</html>\n");
    h
}

fn strip_xml_declaration(svg: &str) -> &str {
    let s = svg.trim_start();
    if s.starts_with("<?xml") {
        if let Some(end) = s.find("?>") {
            return s[end + 2..].trim_start();
        }
    }
    s
}
