//! The hook's working point found where its wire ends on the instrument's mask.
//!
//! The model's working-tip keypoint is right to a pixel most of the time, but now and then
//! it lands on the hook's stem or wrist, 10-70 px from the tip, for a dozen frames in a row
//! (validation liver 101, `dissect bench tip`: p95 28 px), while the instrument's mask still
//! holds the whole wire. The working point is the end of the wire: the centre of its rounded
//! end, a wire's radius short of where the mask stops along the hook's bend-to-tip direction.
//! Given that direction and roughly where the tip is (the hook's drawing at the tip filter's
//! estimate), [`wire_end`] walks the mask along it to where the wire stops and centres the
//! point across it; what it gives along the wire comes from the mask, not from the estimate.
//!
//! The model also takes the char of an energy mark for instrument (dark and round, at the
//! tip): a mask that runs on from the wire into a mark led the walk 10-15 px past the tip on
//! the CI-sized run and validation chicken 101. Metal is bright and char nearly black (red
//! 40-55 against 150-230 on the wire there), so the walk counts a mask pixel as wire only
//! while it is at least `min_luma_ratio` as bright as the wire where the walk starts.

use imaging::GrayImage;

/// How the wire's end is searched.
#[derive(Clone, Debug, PartialEq)]
pub struct WireEndSearch {
    /// How far past the expected tip the walk may go, pixels.
    pub reach_px: f64,
    /// The band across the wire searched either side of the expected line, pixels beyond the
    /// wire's apparent radius.
    pub band_px: f64,
    /// A hook drawn shorter than this from bend to tip (seen nearly end-on): no search.
    pub min_hook_px: f64,
    /// Empty samples in a row that end the wire, pixels.
    pub gap_px: f64,
    /// The end found must lie at least this fraction of the way from the drawn bend to the
    /// drawn tip: a wire that stops nearer the bend is a hook whose last piece is hidden (under
    /// tissue, or behind its own stem), and where it stops is not the tip.
    pub min_along: f64,
    /// A mask pixel darker than this fraction of the wire's median brightness where the
    /// walk starts is not wire (char).
    pub min_luma_ratio: f64,
}

impl Default for WireEndSearch {
    fn default() -> Self {
        Self {
            reach_px: 16.0,
            band_px: 4.0,
            min_hook_px: 8.0,
            gap_px: 1.5,
            min_along: 0.7,
            min_luma_ratio: 0.5,
        }
    }
}

/// Sampling step along and across the wire, pixels.
const STEP_PX: f64 = 0.5;

/// The working point's pixel on `mask` (row after row, the size of `grey`, the image it was
/// predicted on): walking from midway between the drawn `bend_px` and `tip_px` towards the
/// tip, within the band across the wire, to where the mask (as bright as wire) stops, then
/// back by the wire's apparent `radius_px` and to the middle of the mask across it there.
/// `None` when the hook is drawn too short, its mid-point has no mask, the mask does not stop
/// within `reach_px` past the drawn tip, or it stops short of `min_along` of the drawn hook.
pub fn wire_end(
    mask: &[bool],
    grey: &GrayImage,
    tip_px: [f64; 2],
    bend_px: [f64; 2],
    radius_px: f64,
    search: &WireEndSearch,
) -> Option<[f64; 2]> {
    let (width, height) = grey.size();
    if mask.len() != width * height {
        return None;
    }
    let along = [tip_px[0] - bend_px[0], tip_px[1] - bend_px[1]];
    let length = along[0].hypot(along[1]);
    if length.is_nan() || length < search.min_hook_px {
        return None;
    }
    let d = [along[0] / length, along[1] / length];
    let n = [-d[1], d[0]];
    let at = |s: f64, t: f64| [tip_px[0] + s * d[0] + t * n[0], tip_px[1] + s * d[1] + t * n[1]];
    // The mask's brightness at `p`, `None` off the mask.
    let masked_luma = |p: [f64; 2]| {
        let (x, y) = (p[0].round(), p[1].round());
        let inside = x >= 0.0 && y >= 0.0 && (x as usize) < width && (y as usize) < height;
        (inside && mask[y as usize * width + x as usize]).then(|| grey.get(x as usize, y as usize))
    };
    let half = radius_px + search.band_px;
    let steps = (half / STEP_PX).ceil() as i64;
    let offsets = move || (-steps..=steps).map(|k| k as f64 * STEP_PX);
    let start = -0.5 * length;
    let mut wire_luma: Vec<u8> = offsets().filter_map(|t| masked_luma(at(start, t))).collect();
    if wire_luma.is_empty() {
        return None;
    }
    wire_luma.sort_unstable();
    let min_luma = search.min_luma_ratio * f64::from(wire_luma[wire_luma.len() / 2]);
    // The wire's samples across it at `s` along it: their offsets.
    let across = |s: f64| -> Vec<f64> {
        offsets()
            .filter(|&t| masked_luma(at(s, t)).is_some_and(|l| f64::from(l) >= min_luma))
            .collect()
    };
    let gap = (search.gap_px / STEP_PX).ceil() as usize;
    let (mut s, mut last_on, mut empty) = (start, start, 0);
    while s <= search.reach_px {
        if across(s).is_empty() {
            empty += 1;
            if empty >= gap {
                break;
            }
        } else {
            (last_on, empty) = (s, 0);
        }
        s += STEP_PX;
    }
    if empty < gap {
        return None;
    }
    let centre_s = (last_on - radius_px).max(start);
    if centre_s < -(1.0 - search.min_along) * length {
        return None;
    }
    let offsets = across(centre_s);
    // The run of samples nearest the expected line (another part of the mask may lie in the band).
    let nearest = *offsets.iter().min_by(|a, b| a.abs().total_cmp(&b.abs()))?;
    let (mut lo, mut hi) = (nearest, nearest);
    while offsets.contains(&(lo - STEP_PX)) {
        lo -= STEP_PX;
    }
    while offsets.contains(&(hi + STEP_PX)) {
        hi += STEP_PX;
    }
    Some(at(centre_s, 0.5 * (lo + hi)))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A mask of a wire of `radius` from `a` to `b` with rounded ends.
    fn capsule_mask(width: usize, height: usize, a: [f64; 2], b: [f64; 2], radius: f64) -> Vec<bool> {
        let ab = [b[0] - a[0], b[1] - a[1]];
        let mut mask = vec![false; width * height];
        for y in 0..height {
            for x in 0..width {
                let p = [x as f64, y as f64];
                let t =
                    (((p[0] - a[0]) * ab[0] + (p[1] - a[1]) * ab[1]) / (ab[0] * ab[0] + ab[1] * ab[1])).clamp(0.0, 1.0);
                mask[y * width + x] = (p[0] - a[0] - t * ab[0]).hypot(p[1] - a[1] - t * ab[1]) <= radius;
            }
        }
        mask
    }

    fn bright(width: usize, height: usize) -> GrayImage {
        GrayImage::filled(width, height, 200)
    }

    fn off(found: [f64; 2], truth: [f64; 2]) -> f64 {
        (found[0] - truth[0]).hypot(found[1] - truth[1])
    }

    /// The drawing of the hook `bend`-`tip` moved `along` px towards the tip and `across` px
    /// to its left: (drawn tip, drawn bend).
    fn drawn(bend: [f64; 2], tip: [f64; 2], along: f64, across: f64) -> ([f64; 2], [f64; 2]) {
        let l = off(tip, bend);
        let d = [(tip[0] - bend[0]) / l, (tip[1] - bend[1]) / l];
        let m = |p: [f64; 2]| [p[0] + along * d[0] + across * d[1], p[1] + along * d[1] - across * d[0]];
        (m(tip), m(bend))
    }

    #[test]
    fn finds_the_centre_of_the_wires_rounded_end_from_a_drawing_off_along_and_across() {
        let (w, h) = (120, 100);
        let (bend, tip, r) = ([30.0, 60.0], [80.5, 40.25], 3.0);
        let mask = capsule_mask(w, h, bend, tip, r);
        for (along, across) in [(-6.0, 2.0), (5.0, -2.5), (0.0, 0.0)] {
            let (drawn_tip, drawn_bend) = drawn(bend, tip, along, across);
            let found = wire_end(
                &mask,
                &bright(w, h),
                drawn_tip,
                drawn_bend,
                r,
                &WireEndSearch::default(),
            )
            .unwrap();
            assert!(
                off(found, tip) < 1.0,
                "drawn {along}/{across}: found {found:?}, true {tip:?}"
            );
        }
    }

    #[test]
    fn a_dark_mark_the_mask_runs_into_is_not_wire() {
        let (w, h) = (120, 100);
        let (bend, tip, r) = ([30.0, 60.0], [80.0, 40.0], 3.0);
        let mut mask = capsule_mask(w, h, bend, tip, r);
        // A char mark of 6 px radius touching the tip, in the mask as the model gives it.
        let mark = [87.0, 36.0];
        let mut grey = bright(w, h);
        for y in 0..h {
            for x in 0..w {
                if off([x as f64, y as f64], mark) <= 6.0 {
                    mask[y * w + x] = true;
                    if off([x as f64, y as f64], tip) > r {
                        grey.set(x, y, 45);
                    }
                }
            }
        }
        let (drawn_tip, drawn_bend) = drawn(bend, tip, 1.0, 0.5);
        let search = WireEndSearch::default();
        let found = wire_end(&mask, &grey, drawn_tip, drawn_bend, r, &search).unwrap();
        assert!(off(found, tip) < 1.0, "found {found:?}, true {tip:?}");
        // Without the brightness the walk goes on into the mark.
        let blind = WireEndSearch {
            min_luma_ratio: 0.0,
            ..search
        };
        let found = wire_end(&mask, &grey, drawn_tip, drawn_bend, r, &blind).unwrap();
        assert!(off(found, tip) > 3.0, "found {found:?}, true {tip:?}");
    }

    #[test]
    fn no_point_without_the_wire_or_its_end() {
        let (w, h) = (120, 100);
        let mask = capsule_mask(w, h, [30.0, 60.0], [80.0, 40.0], 3.0);
        let grey = bright(w, h);
        let search = WireEndSearch::default();
        // Drawn far from any mask: its mid-point is off the wire.
        assert_eq!(wire_end(&mask, &grey, [80.0, 90.0], [30.0, 95.0], 3.0, &search), None);
        // Drawn end-on (bend and tip a few pixels apart).
        assert_eq!(wire_end(&mask, &grey, [80.0, 40.0], [78.0, 41.0], 3.0, &search), None);
        // A wire that runs on past the reach: no end seen.
        let long = capsule_mask(w, h, [10.0, 50.0], [119.0, 50.0], 3.0);
        assert_eq!(wire_end(&long, &grey, [50.0, 50.0], [20.0, 50.0], 3.0, &search), None);
        // The wire stops halfway along the drawn hook (its last piece hidden).
        assert_eq!(wire_end(&mask, &grey, [105.0, 30.0], [55.0, 50.0], 3.0, &search), None);
        // A mask of another size than the image.
        assert_eq!(
            wire_end(&mask[1..], &grey, [80.0, 40.0], [30.0, 60.0], 3.0, &search),
            None
        );
    }
}
