//! Semi-Global Matching (Hirschmüller 2008) on census costs.
//!
//! Pipeline: optional bilateral prefilter -> 3x3 binomial smoothing (default on) -> 9x7 census -> Hamming costs (`u8`, per row) ->
//! path aggregation with P1/P2 smoothness (P2 adapted to the image gradient along each path)
//! over 8 or 4 directions -> winner-take-all with uniqueness ratio and parabola subpixel ->
//! left-right consistency -> 3x3 median -> speckle filter -> optional background fill.
//!
//! Aggregation runs as two sweeps over the image: a forward sweep (rows top to bottom, pixels
//! left to right) carrying the left-to-right, top-to-bottom and both downward diagonal paths,
//! and a backward sweep carrying the four opposite paths. Both sweeps run at once on two threads:
//! each first stores its partial sums on its own half of the image, then continues into the
//! other half adding onto what the other sweep stored there. A row is complete the moment the
//! second sweep has added to it, so the winner-take-all and the right-view winners for the
//! left-right check are computed right then, while the row is in cache. One `i16` volume
//! (`w * h * num_disp`) suffices, matching costs are recomputed per row from the census codes
//! (cheaper than streaming a stored cost volume), and every value is computed in the same
//! order whatever the thread count (deterministic).
//!
//! Path costs are `i16` with a bounded range (at most `P2 + max cost`, and eight of them stay
//! below `i16::MAX` since `P2 <= 1000`), so plain wrapping arithmetic is exact and needs no
//! saturation; the loops over disparities are written so LLVM vectorises them, and
//! the private `simd` module compiles them again for AVX2 and AVX-512, picked at run time ([`Kernel`]).
//!
//! Profile (Aloe 640x480, 128 disparities, 2 cores, AVX-512), 4-path: census 2 ms,
//! aggregation + winner-take-all 30 ms, median + speckle 4 ms; 8-path: aggregation 40 ms.

use crate::bilateral::{bilateral_filter, BilateralParams};
use crate::census::{census_transform_smoothed_into, MAX_CENSUS_COST};
use crate::disparity::Disparity;
use crate::error::{invalid, Result, StereoError};
use crate::simd::dispatch;
use imaging::GrayImage;
use rayon::prelude::*;
use std::time::{Duration, Instant};

/// Number of aggregation directions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PathMode {
    /// Horizontal, vertical and both diagonals, both ways (Hirschmüller's full SGM).
    Eight,
    /// Horizontal and vertical only: about twice as fast, slightly streakier.
    Four,
}

/// Matcher settings. Disparities searched are `min_disp .. min_disp + num_disp`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SgmParams {
    /// Smallest disparity searched, in pixels; may be negative.
    pub min_disp: i32,
    /// Number of disparities searched; a positive multiple of 16.
    pub num_disp: u32,
    pub paths: PathMode,
    /// Census on the views smoothed first (3x3 binomial over the neighbours within 16 grey
    /// levels of the centre), so that sensor noise on flat tissue does not flip census bits.
    /// Measured (`sim` example `sgm_density`, 640x512, liver, noise 5 grey levels;
    /// `bench/compare_sgm_density.sh`): with it and p1/p2 20/240 the pair is 0.85 dense at 3.0 %
    /// off by > 2 px where the previous default (off, 10/120) was 0.37 at 4.6 % (OpenCV
    /// StereoSGBM: 0.88 at 4.1 %; with p1/p2 30/400 ours is 0.90 at 1.5 %, but depth edges
    /// suffer: Aloe 17.6 % missing-or-bad); on Middlebury Aloe the default costs 0.1 point
    /// (17.2 %, see `tests/aloe.rs`).
    pub census_smoothing: bool,
    /// Penalty for a one-pixel disparity change between path neighbours (census cost units).
    pub p1: u16,
    /// Penalty for a larger disparity jump; must exceed `p1`, at most 1000.
    pub p2: u16,
    /// If set, the jump penalty at a pixel is `max(p1 + 1, p2 * g / (g + |dI|))` with `g` this
    /// value and `dI` the intensity step along the path, so depth edges may follow image edges.
    pub p2_intensity_scale: Option<f32>,
    /// Reject a match unless the best cost beats every non-neighbouring disparity by this
    /// percentage (0 disables), as OpenCV's `uniquenessRatio`.
    pub uniqueness_ratio: u8,
    /// Largest allowed difference in pixels between the left disparity and the right-view
    /// disparity it points at; `None` skips the left-right check.
    pub lr_max_diff_px: Option<u32>,
    /// Parabola subpixel refinement of the winning disparity.
    pub subpixel: bool,
    /// 3x3 median of the valid disparities (removes isolated single-pixel outliers).
    pub median: bool,
    /// Connected regions (4-neighbours within `speckle_range_px`) smaller than this many
    /// pixels are invalidated; 0 disables.
    pub speckle_window_px: usize,
    pub speckle_range_px: f32,
    /// Fill invalid pixels along each row with the smaller (farther) of the nearest valid
    /// disparities on either side: occlusions take the background's depth. Off by default
    /// because downstream 3D sampling prefers "unknown" over "guessed". Measured on Aloe (half
    /// size, 128 disparities): 17.2 % missing-or-bad off, 5.6 % on (the default before issue
    /// 24, no `census_smoothing` and p1/p2 10/120: 17.1 % and 4.45 %). Off cannot reach the 15 %
    /// target: 14.1 % of the ground-truth pixels are not visible in the right view
    /// ([`crate::occlusion_mask`]) and the default rightly leaves 87.6 % of them invalid; see
    /// `tests/aloe.rs`.
    pub fill_invalid: bool,
    /// Bilateral prefilter applied to both views before the census transform.
    pub prefilter: Option<BilateralParams>,
}

impl Default for SgmParams {
    fn default() -> Self {
        Self {
            min_disp: 0,
            num_disp: 128,
            paths: PathMode::Eight,
            census_smoothing: true,
            p1: 20,
            p2: 240,
            p2_intensity_scale: Some(8.0),
            uniqueness_ratio: 5,
            lr_max_diff_px: Some(1),
            subpixel: true,
            median: true,
            speckle_window_px: 100,
            speckle_range_px: 2.0,
            fill_invalid: false,
            prefilter: None,
        }
    }
}

impl SgmParams {
    /// Checks every field; the matcher relies on these bounds to avoid overflow.
    pub fn validate(&self) -> Result<()> {
        if self.num_disp == 0 || self.num_disp % 16 != 0 {
            return Err(invalid(
                "num_disp",
                format!("must be a positive multiple of 16, got {}", self.num_disp),
            ));
        }
        if self.num_disp > 4096 {
            return Err(invalid("num_disp", "must be at most 4096"));
        }
        if self.min_disp.unsigned_abs() > 1 << 20 {
            return Err(invalid("min_disp", "magnitude must be below 2^20"));
        }
        if self.p1 == 0 {
            return Err(invalid("p1", "must be positive"));
        }
        if self.p2 <= self.p1 || self.p2 > 1000 {
            return Err(invalid(
                "p2",
                format!("must be in p1+1..=1000 (p1 = {}), got {}", self.p1, self.p2),
            ));
        }
        if let Some(g) = self.p2_intensity_scale {
            if !(g.is_finite() && g > 0.0) {
                return Err(invalid("p2_intensity_scale", "must be a positive number"));
            }
        }
        if self.uniqueness_ratio >= 100 {
            return Err(invalid("uniqueness_ratio", "must be a percentage below 100"));
        }
        if !(self.speckle_range_px.is_finite() && self.speckle_range_px >= 0.0) {
            return Err(invalid("speckle_range_px", "must be a non-negative number"));
        }
        if let Some(b) = &self.prefilter {
            b.validate()?;
        }
        Ok(())
    }

    /// Jump penalty for each absolute intensity step 0..=255.
    fn p2_table(&self) -> [i16; 256] {
        let mut t = [self.p2 as i16; 256];
        if let Some(g) = self.p2_intensity_scale {
            for (di, v) in t.iter_mut().enumerate() {
                let p2 = (self.p2 as f32 * g / (g + di as f32)).round() as i16;
                *v = p2.max(self.p1 as i16 + 1);
            }
        }
        t
    }
}

/// Wall-clock time of each stage (aggregation includes the winner-take-all and left-right
/// check, which run on each row as soon as its sums are complete) of the last [`SgmMatcher::compute`] call (for profiling).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimes {
    pub prefilter: Duration,
    pub census: Duration,
    pub aggregation: Duration,
    /// Median, speckle filter and fill together.
    pub post_filter: Duration,
    /// The median's share of `post_filter`.
    pub median: Duration,
}

/// Reusable matcher: keeps its large buffers between frames so a video stream does not pay for
/// allocating (and page-faulting) a 50-100 MB volume each frame.
pub struct SgmMatcher {
    params: SgmParams,
    p2_table: [i16; 256],
    sum: Vec<i16>,
    times: StageTimes,
    kernel: Kernel,
    /// Path buffers of the two sweeps, kept between frames of the same size.
    sweeps: Option<(Sweep, Sweep)>,
    census: CensusPair,
    padded_left: Vec<u8>,
    padded_right: Vec<u8>,
    smooth_left: Vec<u8>,
    smooth_right: Vec<u8>,
    /// Winner-take-all output before the post filters.
    raw_disp: Vec<f32>,
}

impl std::fmt::Debug for SgmMatcher {
    // Buffers are tens of megabytes: show only what configures the matcher.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SgmMatcher")
            .field("params", &self.params)
            .field("kernel", &self.kernel)
            .finish_non_exhaustive()
    }
}

/// Which instruction set the aggregation kernels may use. All give bit-identical results
/// (integer arithmetic, same order); only speed differs. `Auto` picks the widest the CPU
/// has (AVX-512 BW + VPOPCNTDQ, else AVX2, else portable code).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kernel {
    #[default]
    Auto,
    /// At most AVX2 (useful to compare, or where AVX-512 lowers the clock).
    Avx2,
    /// Plain Rust, whatever the compile target's baseline allows.
    Portable,
}

/// Marks "no neighbour" in path buffers; small enough that adding `p1` cannot overflow.
const SENTINEL: i16 = 0x3FFF;
/// Cost of disparities whose right-image match falls outside the image.
const OUT_OF_VIEW_COST: u8 = MAX_CENSUS_COST;

impl SgmMatcher {
    /// Validates `params` once for all later frames.
    pub fn new(params: SgmParams) -> Result<Self> {
        params.validate()?;
        Ok(Self {
            p2_table: params.p2_table(),
            params,
            sum: Vec::new(),
            times: StageTimes::default(),
            kernel: Kernel::Auto,
            sweeps: None,
            census: CensusPair::default(),
            padded_left: Vec::new(),
            padded_right: Vec::new(),
            smooth_left: Vec::new(),
            smooth_right: Vec::new(),
            raw_disp: Vec::new(),
        })
    }

    /// Restricts the instruction set (see [`Kernel`]); the default is `Auto`.
    pub fn set_kernel(&mut self, kernel: Kernel) {
        self.kernel = kernel;
    }

    pub fn params(&self) -> &SgmParams {
        &self.params
    }

    /// Stage timings of the last successful call to [`SgmMatcher::compute`].
    pub fn last_stage_times(&self) -> StageTimes {
        self.times
    }

    /// Left-view disparity of a rectified pair (rows of the two images must correspond).
    pub fn compute(&mut self, left: &GrayImage, right: &GrayImage) -> Result<Disparity> {
        if left.size() != right.size() {
            return Err(StereoError::SizeMismatch {
                left: left.size(),
                right: right.size(),
            });
        }
        let (w, h) = left.size();
        if w == 0 || h == 0 {
            return Err(invalid("image size", "images must not be empty"));
        }
        let d = self.params.num_disp as usize;
        let n = w
            .checked_mul(h)
            .and_then(|n| n.checked_mul(d))
            .filter(|&n| n <= 1 << 34)
            .ok_or_else(|| invalid("image size", "cost volume would not fit in memory"))?;
        let mut times = StageTimes::default();

        let t = Instant::now();
        let (left_f, right_f);
        let (left, right) = match &self.params.prefilter {
            Some(b) => {
                let (l, r) = rayon::join(|| bilateral_filter(left, b), || bilateral_filter(right, b));
                left_f = l?;
                right_f = r?;
                (&left_f, &right_f)
            }
            None => (left, right),
        };
        times.prefilter = t.elapsed();

        let t = Instant::now();
        let kernel = self.kernel;
        let mut census = std::mem::take(&mut self.census);
        {
            let CensusPair {
                left: cl,
                right_rev: cr,
                ..
            } = &mut census;
            let (pl, pr) = (&mut self.padded_left, &mut self.padded_right);
            let (sl, sr) = (&mut self.smooth_left, &mut self.smooth_right);
            let smooth = self.params.census_smoothing;
            rayon::join(
                || census_transform_smoothed_into(left, kernel, smooth, cl, pl, sl),
                || census_transform_smoothed_into(right, kernel, smooth, cr, pr, sr),
            );
            cr.par_chunks_mut(w).for_each(|row| row.reverse());
        }
        census.min_disp = self.params.min_disp;
        times.census = t.elapsed();

        let t = Instant::now();
        self.sum.resize(n, 0);
        // Every pixel is written by the winner-take-all, so the buffer needs no reset.
        let mut raw = std::mem::take(&mut self.raw_disp);
        raw.resize(w * h, f32::INFINITY);
        aggregate_and_select(
            &census,
            left,
            d,
            self.params.paths,
            self.params.p1 as i16,
            &self.p2_table,
            &self.params,
            &mut self.sum,
            &mut raw,
            self.kernel,
            &mut self.sweeps,
        );
        self.census = census;
        times.aggregation = t.elapsed();

        let t = Instant::now();
        let mut disp = if self.params.median {
            median3x3_valid(&raw, w, h, self.kernel)
        } else {
            raw.clone()
        };
        self.raw_disp = raw;
        times.median = t.elapsed();
        if self.params.speckle_window_px > 0 {
            filter_speckles(
                &mut disp,
                w,
                h,
                self.params.speckle_window_px,
                self.params.speckle_range_px,
            );
        }
        if self.params.fill_invalid {
            fill_background(&mut disp, w);
        }
        times.post_filter = t.elapsed();
        self.times = times;
        Disparity::new(w, h, disp)
    }
}

/// One-shot convenience: left-view disparity of a rectified pair.
pub fn compute_disparity(left: &GrayImage, right: &GrayImage, params: &SgmParams) -> Result<Disparity> {
    SgmMatcher::new(params.clone())?.compute(left, right)
}

// ---------------------------------------------------------------- cost volume

/// Census codes of both views, the right one reversed per row (see [`cost_row`]).
#[derive(Default)]
struct CensusPair {
    left: Vec<u64>,
    right_rev: Vec<u64>,
    min_disp: i32,
}

/// One row of matching costs: `out[x*d + k]` = Hamming distance between the left census at
/// `x` and the right census at `x - (min_disp + k)`, or [`OUT_OF_VIEW_COST`] where that column
/// is outside the image. `rev` is the right census row reversed so that increasing disparity
/// walks forward in memory. Computed inside each sweep rather than stored as a volume: with
/// hardware popcount it is cheaper to recompute than to stream 40 MB through memory twice.
#[inline(always)]
fn cost_row(left_row: &[u64], rev: &[u64], d: usize, min_disp: i32, out: &mut [i16]) {
    let w = left_row.len() as i64;
    for (x, (&c, px)) in left_row.iter().zip(out.chunks_exact_mut(d)).enumerate() {
        // Right column x - min_disp - k lives at rev[j0 + k], j0 = w - 1 - x + min_disp.
        let j0 = w - 1 - x as i64 + min_disp as i64;
        let k_lo = (-j0).clamp(0, d as i64) as usize;
        let k_hi = (w - j0).clamp(0, d as i64) as usize;
        px[..k_lo].fill(OUT_OF_VIEW_COST as i16);
        px[k_hi.max(k_lo)..].fill(OUT_OF_VIEW_COST as i16);
        if k_hi > k_lo {
            let start = (j0 + k_lo as i64) as usize;
            let r = &rev[start..start + (k_hi - k_lo)];
            for (o, &rc) in px[k_lo..k_hi].iter_mut().zip(r) {
                *o = (c ^ rc).count_ones() as i16;
            }
        }
    }
}

// ---------------------------------------------------------------- aggregation

/// State of one sweep (forward or backward) across the image.
struct Sweep {
    w: usize,
    d: usize,
    forward: bool,
    diagonals: bool,
    p1: i16,
    p2_table: [i16; 256],
    /// Path costs on the previous row, per row direction: vertical, diagonal from the pixel
    /// behind (in scan order), diagonal from the pixel ahead. Each pixel has `d + 2` entries
    /// with sentinels at both ends so neighbours `k - 1`, `k + 1` need no bounds tests.
    prev: [Vec<i16>; 3],
    cur: [Vec<i16>; 3],
    prev_min: [Vec<i16>; 3],
    cur_min: [Vec<i16>; 3],
    horiz_prev: Vec<i16>,
    horiz_cur: Vec<i16>,
    zero: Vec<i16>,
    has_prev_row: bool,
    prev_image_row: Vec<u8>,
    /// Matching costs of the current row, `w * d`.
    cost_buf: Vec<i16>,
    wta: WtaScratch,
    kernel: Kernel,
}

fn padded_path_buffer(pixels: usize, d: usize) -> Vec<i16> {
    let mut v = vec![0i16; pixels * (d + 2)];
    for px in v.chunks_exact_mut(d + 2) {
        px[0] = SENTINEL;
        px[d + 1] = SENTINEL;
    }
    v
}

impl Sweep {
    fn new(w: usize, d: usize, forward: bool, diagonals: bool, p1: i16, p2_table: &[i16; 256], kernel: Kernel) -> Self {
        let rows = if diagonals { 3 } else { 1 };
        let buf = |n: usize| padded_path_buffer(n, d);
        let mk = |i: usize| if i < rows { buf(w) } else { Vec::new() };
        let mins = |i: usize| if i < rows { vec![0i16; w] } else { Vec::new() };
        Self {
            w,
            d,
            forward,
            diagonals,
            p1,
            p2_table: *p2_table,
            prev: [mk(0), mk(1), mk(2)],
            cur: [mk(0), mk(1), mk(2)],
            prev_min: [mins(0), mins(1), mins(2)],
            cur_min: [mins(0), mins(1), mins(2)],
            horiz_prev: buf(1),
            horiz_cur: buf(1),
            zero: buf(1),
            has_prev_row: false,
            prev_image_row: vec![0; w],
            cost_buf: vec![0; w * d],
            wta: WtaScratch::default(),
            kernel,
        }
    }

    /// Runs the sweep over `rows` (in sweep order); `sums` holds those rows' sums contiguously
    /// starting at image row `first_row`. Without `finish` the sweep stores its own sums; with
    /// it, it adds onto the sums the other sweep stored, so each row is then complete and is
    /// turned into disparities (`finish.1` holds output rows from `first_row` on) while still
    /// in cache.
    fn run(
        &mut self,
        rows: &[usize],
        first_row: usize,
        cost: &CensusPair,
        img: &GrayImage,
        sums: &mut [i16],
        finish: Option<(&SgmParams, &mut [f32])>,
    ) {
        let kernel = self.kernel;
        dispatch(
            kernel,
            #[inline(always)]
            || self.run_impl(rows, first_row, cost, img, sums, finish),
        )
    }

    #[inline(always)]
    fn run_impl(
        &mut self,
        rows: &[usize],
        first_row: usize,
        cost: &CensusPair,
        img: &GrayImage,
        sums: &mut [i16],
        mut finish: Option<(&SgmParams, &mut [f32])>,
    ) {
        let (w, d) = (self.w, self.d);
        let wd = w * d;
        let accumulate = finish.is_some();
        for &y in rows {
            let mut cost_buf = std::mem::take(&mut self.cost_buf);
            cost_row(
                &cost.left[y * w..(y + 1) * w],
                &cost.right_rev[y * w..(y + 1) * w],
                d,
                cost.min_disp,
                &mut cost_buf,
            );
            let r = y - first_row;
            let sum_row = &mut sums[r * wd..(r + 1) * wd];
            if self.diagonals {
                self.row::<4>(&cost_buf, img.row(y), sum_row, accumulate);
            } else {
                self.row::<2>(&cost_buf, img.row(y), sum_row, accumulate);
            }
            self.cost_buf = cost_buf;
            if let Some((params, disp)) = finish.as_mut() {
                wta_row(sum_row, w, d, params, &mut disp[r * w..(r + 1) * w], &mut self.wta);
            }
            self.prev_image_row.copy_from_slice(img.row(y));
            self.has_prev_row = true;
        }
    }

    /// One image row: `N` = 2 (horizontal + vertical) or 4 (plus both diagonals).
    #[inline(always)]
    fn row<const N: usize>(&mut self, cost_row: &[i16], img_row: &[u8], sum_row: &mut [i16], accumulate: bool) {
        let (w, d) = (self.w, self.d);
        let s = d + 2;
        let step: isize = if self.forward { 1 } else { -1 };
        let [prev_v, prev_a, prev_b] = &self.prev;
        let [cur_v, cur_a, cur_b] = &mut self.cur;
        let [pmin_v, pmin_a, pmin_b] = &self.prev_min;
        let [cmin_v, cmin_a, cmin_b] = &mut self.cur_min;
        let zero = &self.zero[..];
        let has_prev = self.has_prev_row;
        let prev_img = &self.prev_image_row;
        let mut horiz_min = 0i16;
        for i in 0..w {
            let x = if self.forward { i } else { w - 1 - i };
            let ix = img_row[x];
            let c = &cost_row[x * d..(x + 1) * d];
            let sum = &mut sum_row[x * d..(x + 1) * d];

            // Horizontal path from the previous pixel in scan order.
            let (h_prev, h_min, h_p2) = if i == 0 {
                (zero, 0, 0)
            } else {
                let xb = (x as isize - step) as usize;
                (
                    &self.horiz_prev[..],
                    horiz_min,
                    self.p2_table[ix.abs_diff(img_row[xb]) as usize],
                )
            };
            // Vertical path from the previous row.
            let (v_prev, v_min, v_p2) = if has_prev {
                (
                    &prev_v[x * s..(x + 1) * s],
                    pmin_v[x],
                    self.p2_table[ix.abs_diff(prev_img[x]) as usize],
                )
            } else {
                (zero, 0, 0)
            };
            let out_v = &mut cur_v[x * s..(x + 1) * s];
            // New minima of the horizontal and vertical paths at this pixel.
            let (h_new_min, v_new_min) = if N == 4 {
                let xa = x as isize - step;
                let xb = x as isize + step;
                let p2_table = &self.p2_table;
                let ctx = DiagContext {
                    has_prev,
                    w,
                    s,
                    zero,
                    p2_table,
                    prev_img,
                    ix,
                };
                let (a_prev, a_min, a_p2) = ctx.prev(prev_a, pmin_a, xa);
                let (b_prev, b_min, b_p2) = ctx.prev(prev_b, pmin_b, xb);
                let out_a = &mut cur_a[x * s..(x + 1) * s];
                let out_b = &mut cur_b[x * s..(x + 1) * s];
                let m = update_paths::<4>(
                    c,
                    [h_prev, v_prev, a_prev, b_prev],
                    [h_min, v_min, a_min, b_min],
                    [h_p2, v_p2, a_p2, b_p2],
                    self.p1,
                    [&mut self.horiz_cur, out_v, out_a, out_b],
                    sum,
                    accumulate,
                );
                cmin_a[x] = m[2];
                cmin_b[x] = m[3];
                (m[0], m[1])
            } else {
                let m = update_paths::<2>(
                    c,
                    [h_prev, v_prev],
                    [h_min, v_min],
                    [h_p2, v_p2],
                    self.p1,
                    [&mut self.horiz_cur, out_v],
                    sum,
                    accumulate,
                );
                (m[0], m[1])
            };
            horiz_min = h_new_min;
            cmin_v[x] = v_new_min;
            std::mem::swap(&mut self.horiz_prev, &mut self.horiz_cur);
        }
        std::mem::swap(&mut self.prev, &mut self.cur);
        std::mem::swap(&mut self.prev_min, &mut self.cur_min);
    }
}

/// What a diagonal path needs to find its predecessor on the previous row.
struct DiagContext<'a> {
    has_prev: bool,
    w: usize,
    s: usize,
    zero: &'a [i16],
    p2_table: &'a [i16; 256],
    prev_img: &'a [u8],
    ix: u8,
}

impl<'a> DiagContext<'a> {
    /// Predecessor path costs, their minimum and the jump penalty; a path start (outside the
    /// image) gets the zero buffer.
    #[inline(always)]
    fn prev(&self, buf: &'a [i16], pmin: &[i16], xn: isize) -> (&'a [i16], i16, i16) {
        if self.has_prev && xn >= 0 && (xn as usize) < self.w {
            let xn = xn as usize;
            let p2 = self.p2_table[self.ix.abs_diff(self.prev_img[xn]) as usize];
            (&buf[xn * self.s..(xn + 1) * self.s], pmin[xn], p2)
        } else {
            (self.zero, 0, 0)
        }
    }
}

/// Hirschmüller's recursion for `N` paths at one pixel:
/// `L(k) = C(k) + min(Lp(k), Lp(k±1) + P1, min Lp + P2) - min Lp`, summed into `sum`.
/// Path start pixels pass an all-zero `prev` with `prev_min = 0`, which yields `L = C`.
/// Returns each path's minimum over disparities (needed by the next pixel on that path).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn update_paths<const N: usize>(
    cost: &[i16],
    prev: [&[i16]; N],
    prev_min: [i16; N],
    p2: [i16; N],
    p1: i16,
    out: [&mut [i16]; N],
    sum: &mut [i16],
    accumulate: bool,
) -> [i16; N] {
    let mut mins = [0i16; N];
    for j in 0..N {
        mins[j] = if j == 0 && !accumulate {
            path_step::<false>(cost, prev[j], out[j], sum, prev_min[j], p1, p2[j])
        } else {
            path_step::<true>(cost, prev[j], out[j], sum, prev_min[j], p1, p2[j])
        };
    }
    mins
}

/// One path, one pixel, all disparities: a straight loop over `k` that LLVM vectorises (every
/// slice is cut to the same length so bounds checks vanish). `ADD` adds into `sum`, otherwise
/// overwrites it.
#[inline(always)]
fn path_step<const ADD: bool>(
    cost: &[i16],
    prev: &[i16],
    out: &mut [i16],
    sum: &mut [i16],
    prev_min: i16,
    p1: i16,
    p2: i16,
) -> i16 {
    let d = cost.len();
    let (lo, mid, hi) = (&prev[..d], &prev[1..d + 1], &prev[2..d + 2]);
    let out = &mut out[1..d + 1];
    let sum = &mut sum[..d];
    let base = prev_min.wrapping_add(p2);
    let mut m = i16::MAX;
    for k in 0..d {
        // min(lo + P1, hi + P1) = min(lo, hi) + P1: one add fewer per disparity.
        let v = mid[k]
            .min(lo[k].min(hi[k]).wrapping_add(p1))
            .min(base)
            .wrapping_sub(prev_min)
            .wrapping_add(cost[k]);
        out[k] = v;
        sum[k] = if ADD { sum[k].wrapping_add(v) } else { v };
        m = m.min(v);
    }
    m
}

/// Aggregates costs over all paths of `mode` into `sum` and turns each completed row into
/// disparities (`+inf` where invalid) in `disp`.
#[allow(clippy::too_many_arguments)]
fn aggregate_and_select(
    cost: &CensusPair,
    img: &GrayImage,
    d: usize,
    mode: PathMode,
    p1: i16,
    p2_table: &[i16; 256],
    params: &SgmParams,
    sum: &mut [i16],
    disp: &mut [f32],
    kernel: Kernel,
    sweeps: &mut Option<(Sweep, Sweep)>,
) {
    let (w, h) = img.size();
    let diagonals = mode == PathMode::Eight;
    let mid = h / 2;
    let reusable = matches!(sweeps, Some((f, _)) if f.w == w && f.d == d && f.diagonals == diagonals);
    if !reusable {
        *sweeps = Some((
            Sweep::new(w, d, true, diagonals, p1, p2_table, kernel),
            Sweep::new(w, d, false, diagonals, p1, p2_table, kernel),
        ));
    }
    let Some((fwd, bwd)) = sweeps.as_mut() else {
        unreachable!("sweeps were just created")
    };
    for sweep in [&mut *fwd, &mut *bwd] {
        // Buffers are fully rewritten before being read once the first row is done.
        sweep.has_prev_row = false;
        sweep.p1 = p1;
        sweep.p2_table = *p2_table;
        sweep.kernel = kernel;
    }
    let (top, bottom) = sum.split_at_mut(mid * w * d);
    let (disp_top, disp_bottom) = disp.split_at_mut(mid * w);
    let fwd_first: Vec<usize> = (0..mid).collect();
    let fwd_second: Vec<usize> = (mid..h).collect();
    let bwd_first: Vec<usize> = (mid..h).rev().collect();
    let bwd_second: Vec<usize> = (0..mid).rev().collect();
    // Phase 1: each sweep stores sums on its own half.
    rayon::join(
        || fwd.run(&fwd_first, 0, cost, img, top, None),
        || bwd.run(&bwd_first, mid, cost, img, bottom, None),
    );
    // Phase 2: each continues into the other half, adding, and finishes those rows.
    rayon::join(
        || fwd.run(&fwd_second, mid, cost, img, bottom, Some((params, disp_bottom))),
        || bwd.run(&bwd_second, 0, cost, img, top, Some((params, disp_top))),
    );
}

// ---------------------------------------------------------------- winner take all

/// Best disparity per pixel of one row with uniqueness test and subpixel, right-view best
/// disparity, and the left-right check; writes pixels (`+inf` where invalid) to `out_row`.
/// Overwrites parts of the sums `s` (they are used up).
#[inline(always)]
fn wta_row(s: &mut [i16], w: usize, d: usize, params: &SgmParams, out_row: &mut [f32], scratch: &mut WtaScratch) {
    let min_disp = params.min_disp as i64;
    scratch.prepare(w, d);
    // Everything stays in 16-bit lanes (disparity indices come from `iota`, not from a 64-bit
    // loop counter) so the loops over disparities vectorise at full width.
    let WtaScratch {
        iota,
        iota32,
        right_cost,
        right_k,
        left_k,
    } = scratch;
    let (iota, iota32) = (&iota[..d], &iota32[..d]);
    let uniq = params.uniqueness_ratio as i32;
    for x in 0..w {
        let px = &mut s[x * d..(x + 1) * d];
        // Cost in the high half, index in the low half: one vectorisable min gives the lowest
        // cost and, on ties, the smallest disparity (sums are never negative).
        let key = px
            .iter()
            .zip(iota32)
            .map(|(&v, &k)| ((v as u32) << 16) | k)
            .fold(u32::MAX, u32::min);
        let best = (key & 0xFFFF) as usize;
        let best_cost = (key >> 16) as i16;
        if params.lr_max_diff_px.is_some() {
            // Right-view winners are indexed by reversed right column j = w - 1 - xr, so that
            // for a left pixel x the disparities k map to consecutive j. Candidates k in
            // [k_lo, k_hi) have their right column inside the image. Pixels are visited with
            // increasing x, i.e. increasing k for a fixed right column, so the strict `<`
            // keeps the smallest disparity on ties.
            let j0 = w as i64 - 1 - x as i64 + min_disp;
            let k_lo = (-j0).clamp(0, d as i64) as usize;
            let k_hi = (w as i64 - j0).clamp(0, d as i64) as usize;
            if k_hi > k_lo {
                let start = (j0 + k_lo as i64) as usize;
                let n = k_hi - k_lo;
                update_right_winners(
                    &px[k_lo..k_hi],
                    &iota[k_lo..k_hi],
                    &mut right_cost[start..start + n],
                    &mut right_k[start..start + n],
                );
            }
        }
        let mut disp = (min_disp + best as i64) as f32;
        if params.subpixel && best > 0 && best + 1 < d {
            let (a, b, c) = (px[best - 1] as f32, px[best] as f32, px[best + 1] as f32);
            let denom = a + c - 2.0 * b;
            if denom > 0.0 {
                disp += (a - c) / (2.0 * denom);
            }
        }
        // Uniqueness: every disparity away from the winner must be clearly worse. The row is
        // not needed after this pixel, so the winner and its neighbours are masked in place
        // and one full-length min (vectorised at full width) finds the runner-up.
        let unique = if uniq > 0 {
            px[best.saturating_sub(1)..(best + 2).min(d)].fill(i16::MAX);
            let second = px.iter().copied().fold(i16::MAX, i16::min) as i32;
            second == i16::MAX as i32 || second * (100 - uniq) >= best_cost as i32 * 100
        } else {
            true
        };
        // Written unconditionally: the output buffer is reused between frames.
        if unique {
            left_k[x] = best as u16;
            out_row[x] = disp;
        } else {
            out_row[x] = f32::INFINITY;
        }
    }
    if let Some(max_diff) = params.lr_max_diff_px {
        for x in 0..w {
            let k = left_k[x];
            if k == u16::MAX {
                continue;
            }
            let xr = x as i64 - (min_disp + k as i64);
            let consistent = xr >= 0 && xr < w as i64 && {
                let kr = right_k[w - 1 - xr as usize];
                kr != u16::MAX && (kr as i64 - k as i64).unsigned_abs() <= max_diff as u64
            };
            if !consistent {
                out_row[x] = f32::INFINITY;
            }
        }
    }
}

/// Right-view winner update for one left pixel: where `cost[i]` beats `best_cost[i]`, take it
/// and its disparity `k[i]`. A function of its own so its slices are known not to alias, which
/// lets the loop vectorise.
#[inline(always)]
fn update_right_winners(cost: &[i16], k: &[u16], best_cost: &mut [i16], best_k: &mut [u16]) {
    let n = cost.len();
    let (k, best_cost, best_k) = (&k[..n], &mut best_cost[..n], &mut best_k[..n]);
    for i in 0..n {
        // Branch-free on purpose: written as selects, LLVM turns the loop into conditional
        // scalar stores; as a mask it vectorises.
        let mask = 0u16.wrapping_sub(u16::from(cost[i] < best_cost[i]));
        best_k[i] = (k[i] & mask) | (best_k[i] & !mask);
        best_cost[i] = best_cost[i].min(cost[i]);
    }
}

/// Per-row buffers of [`wta_row`], kept by each sweep.
#[derive(Default)]
struct WtaScratch {
    /// `0, 1, .., d - 1`.
    iota: Vec<u16>,
    iota32: Vec<u32>,
    right_cost: Vec<i16>,
    right_k: Vec<u16>,
    left_k: Vec<u16>,
}

impl WtaScratch {
    fn prepare(&mut self, w: usize, d: usize) {
        if self.iota.len() != d {
            self.iota = (0..d as u16).collect();
            self.iota32 = (0..d as u32).collect();
        }
        self.right_cost.clear();
        self.right_cost.resize(w, i16::MAX);
        self.right_k.clear();
        self.right_k.resize(w, u16::MAX);
        self.left_k.clear();
        self.left_k.resize(w, u16::MAX);
    }
}

// ---------------------------------------------------------------- post filters

/// 3x3 median over the valid values of each valid pixel's neighbourhood; invalid stays invalid.
fn median3x3_valid(disp: &[f32], w: usize, h: usize, kernel: Kernel) -> Vec<f32> {
    let mut out = vec![f32::INFINITY; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        dispatch(
            kernel,
            #[inline(always)]
            || median_row(disp, w, h, y, row),
        )
    });
    out
}

/// Row `y` of [`median3x3_valid`].
#[inline(always)]
fn median_row(disp: &[f32], w: usize, h: usize, y: usize, row: &mut [f32]) {
    {
        let interior = y > 0 && y + 1 < h && w >= 3;
        // Fast path, vectorised over x: the network on every interior pixel. Its result is
        // used only where all nine values are valid (counted next).
        let mut invalid_near = vec![9u8; w];
        if interior {
            let (a, b, c) = (
                &disp[(y - 1) * w..y * w],
                &disp[y * w..(y + 1) * w],
                &disp[(y + 1) * w..(y + 2) * w],
            );
            for x in 1..w - 1 {
                row[x] = median9([
                    a[x - 1],
                    a[x],
                    a[x + 1],
                    b[x - 1],
                    b[x],
                    b[x + 1],
                    c[x - 1],
                    c[x],
                    c[x + 1],
                ]);
            }
            let col: Vec<u8> = (0..w)
                .map(|x| u8::from(!a[x].is_finite()) + u8::from(!b[x].is_finite()) + u8::from(!c[x].is_finite()))
                .collect();
            for x in 1..w - 1 {
                invalid_near[x] = col[x - 1] + col[x] + col[x + 1];
            }
        }
        let mut vals = [0f32; 9];
        for (x, o) in row.iter_mut().enumerate() {
            let centre = disp[y * w + x];
            if !centre.is_finite() {
                *o = f32::INFINITY;
                continue;
            }
            if invalid_near[x] == 0 {
                continue;
            }
            let mut n = 0;
            for yy in y.saturating_sub(1)..(y + 2).min(h) {
                for xx in x.saturating_sub(1)..(x + 2).min(w) {
                    let v = disp[yy * w + xx];
                    if v.is_finite() {
                        vals[n] = v;
                        n += 1;
                    }
                }
            }
            let v = &mut vals[..n];
            insertion_sort(v);
            *o = if n % 2 == 1 {
                v[n / 2]
            } else {
                0.5 * (v[n / 2 - 1] + v[n / 2])
            };
        }
    }
}

/// Median of nine values with a fixed 19-exchange network (branch-free, the common case);
/// written on scalars so that LLVM vectorises the caller's loop over pixels.
#[inline(always)]
fn median9(p: [f32; 9]) -> f32 {
    let [mut p0, mut p1, mut p2, mut p3, mut p4, mut p5, mut p6, mut p7, mut p8] = p;
    macro_rules! cx {
        ($a:ident, $b:ident) => {
            // Plain compares (inputs are finite here) map to single min/max instructions.
            let lo = if $a < $b { $a } else { $b };
            let hi = if $a < $b { $b } else { $a };
            $a = lo;
            $b = hi;
        };
    }
    cx!(p1, p2);
    cx!(p4, p5);
    cx!(p7, p8);
    cx!(p0, p1);
    cx!(p3, p4);
    cx!(p6, p7);
    cx!(p1, p2);
    cx!(p4, p5);
    cx!(p7, p8);
    cx!(p0, p3);
    cx!(p5, p8);
    cx!(p4, p7);
    cx!(p3, p6);
    cx!(p1, p4);
    cx!(p2, p5);
    cx!(p4, p7);
    cx!(p4, p2);
    cx!(p6, p4);
    // Last exchange: only its low side (the median) is needed.
    let _ = (p0, p1, p3, p5, p6, p7, p8);
    if p4 < p2 {
        p4
    } else {
        p2
    }
}

/// Sorts at most nine finite values; faster than the general sort at this size.
fn insertion_sort(v: &mut [f32]) {
    for i in 1..v.len() {
        let x = v[i];
        let mut j = i;
        while j > 0 && v[j - 1] > x {
            v[j] = v[j - 1];
            j -= 1;
        }
        v[j] = x;
    }
}

/// Invalidates 4-connected regions of similar disparity smaller than `max_size` pixels.
///
/// The image is cut into two strips labelled in parallel; components that meet across the cut
/// are then joined with a union-find, so the result is exactly that of one flood fill.
fn filter_speckles(disp: &mut [f32], w: usize, h: usize, max_size: usize, range_px: f32) {
    if w == 0 || h == 0 {
        return;
    }
    let mid = if h >= 32 { h / 2 } else { h };
    let strips = [(0, mid), (mid, h)];
    let labelled: Vec<(Vec<u32>, Vec<u32>)> = strips
        .par_iter()
        .map(|&(y0, y1)| label_components(&disp[y0 * w..y1 * w], w, range_px))
        .collect();
    // Global label = strip offset + local label (0 stays "no label"; sizes[0] is 0).
    let offset = [0u32, (labelled[0].1.len() - 1) as u32];
    let mut size: Vec<u32> = labelled[0].1.clone();
    size.extend_from_slice(&labelled[1].1[1..]);
    let mut parent: Vec<u32> = (0..size.len() as u32).collect();
    fn root(parent: &mut [u32], mut a: u32) -> u32 {
        while parent[a as usize] != a {
            parent[a as usize] = parent[parent[a as usize] as usize];
            a = parent[a as usize];
        }
        a
    }
    if mid > 0 && mid < h {
        let (above, below) = (&labelled[0].0[(mid - 1) * w..mid * w], &labelled[1].0[..w]);
        for x in 0..w {
            let (la, lb) = (above[x], below[x]);
            if la == 0 || lb == 0 {
                continue;
            }
            if (disp[(mid - 1) * w + x] - disp[mid * w + x]).abs() > range_px {
                continue;
            }
            let (ra, rb) = (root(&mut parent, la), root(&mut parent, lb + offset[1]));
            if ra != rb {
                let (keep, gone) = (ra.min(rb), ra.max(rb));
                parent[gone as usize] = keep;
                size[keep as usize] += size[gone as usize];
            }
        }
    }
    let small: Vec<bool> = (0..size.len() as u32)
        .map(|l| (size[root(&mut parent, l) as usize] as usize) < max_size)
        .collect();
    disp.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let (strip, y_local) = if y < mid { (0, y) } else { (1, y - mid) };
        let labels = &labelled[strip].0[y_local * w..(y_local + 1) * w];
        for (v, &l) in row.iter_mut().zip(labels) {
            if l != 0 && small[(l + offset[strip]) as usize] {
                *v = f32::INFINITY;
            }
        }
    });
}

/// Labels of the valid pixels of `disp` (rows of width `w`): 4-neighbours within `range_px`
/// share a label. Returns the labels (0 where invalid, else from 1) and each label's pixel
/// count (`sizes[0]` is 0).
fn label_components(disp: &[f32], w: usize, range_px: f32) -> (Vec<u32>, Vec<u32>) {
    let c = imaging::label_components(
        w,
        disp.len() / w,
        imaging::Connectivity::Four,
        |i| disp[i].is_finite(),
        |i, j| (disp[i] - disp[j]).abs() <= range_px,
    );
    (c.labels, c.sizes)
}

/// Fills each run of invalid pixels in a row with the smaller of the valid values bounding it.
fn fill_background(disp: &mut [f32], w: usize) {
    for row in disp.chunks_exact_mut(w) {
        let mut x = 0;
        while x < w {
            if row[x].is_finite() {
                x += 1;
                continue;
            }
            let start = x;
            while x < w && !row[x].is_finite() {
                x += 1;
            }
            let left = if start > 0 { row[start - 1] } else { f32::INFINITY };
            let right = if x < w { row[x] } else { f32::INFINITY };
            let fill = left.min(right);
            if fill.is_finite() {
                row[start..x].fill(fill);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median9_network_matches_sorting() {
        let mut state = 99u32;
        for _ in 0..20_000 {
            let mut v = [0f32; 9];
            for x in &mut v {
                state = state.wrapping_mul(1664525).wrapping_add(1013904223);
                *x = (state >> 28) as f32; // small range: many ties
            }
            let mut sorted = v;
            sorted.sort_by(f32::total_cmp);
            assert_eq!(median9(v), sorted[4], "{v:?}");
        }
    }

    #[test]
    fn fill_background_takes_the_farther_side() {
        let mut row = vec![f32::INFINITY, 5.0, f32::INFINITY, f32::INFINITY, 9.0, f32::INFINITY];
        fill_background(&mut row, 6);
        assert_eq!(row, vec![5.0, 5.0, 5.0, 5.0, 9.0, 9.0]);
    }

    /// Straightforward single flood fill, the reference for the two-strip version.
    fn speckles_reference(disp: &mut [f32], w: usize, max_size: usize, range_px: f32) {
        let (labels, sizes) = label_components(disp, w, range_px);
        for (v, l) in disp.iter_mut().zip(labels) {
            if l != 0 && (sizes[l as usize] as usize) < max_size {
                *v = f32::INFINITY;
            }
        }
    }

    #[test]
    fn two_strip_speckle_filter_equals_one_flood_fill() {
        let (w, h) = (57, 71);
        let mut state = 5u32;
        let mut d: Vec<f32> = (0..w * h)
            .map(|_| {
                state = state.wrapping_mul(1664525).wrapping_add(1013904223);
                match state >> 29 {
                    0 => f32::INFINITY,
                    v => (v / 2) as f32 * 3.0,
                }
            })
            .collect();
        // A long region crossing the cut that is only big enough as a whole.
        for y in 20..50 {
            d[y * w + 10] = 100.0;
        }
        for max_size in [1, 3, 8, 25, 40] {
            let mut a = d.clone();
            let mut b = d.clone();
            filter_speckles(&mut a, w, h, max_size, 1.0);
            speckles_reference(&mut b, w, max_size, 1.0);
            assert!(
                a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
                "max_size {max_size}"
            );
        }
        let mut a = d.clone();
        filter_speckles(&mut a, w, h, 25, 1.0);
        assert_eq!(a[35 * w + 10], 100.0, "30-pixel column across the cut survives");
    }

    #[test]
    fn speckles_below_size_are_removed() {
        let (w, h) = (10, 10);
        let mut d = vec![1.0f32; w * h];
        d[55] = 30.0;
        d[56] = 30.5;
        filter_speckles(&mut d, w, h, 3, 1.0);
        assert!(!d[55].is_finite() && !d[56].is_finite());
        assert_eq!(d.iter().filter(|v| v.is_finite()).count(), 98);
    }
}
