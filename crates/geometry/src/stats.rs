//! Robust statistics the measurement code shares (window sampling, surface fits, pose
//! averaging).

/// The median of `values` (the mean of the two middle values for an even count), sorting
/// them in place; NaN for an empty slice.
///
/// ```
/// let mut v = [3.0, -1.0, 2.0, 10.0];
/// assert_eq!(geometry::median(&mut v), 2.5);
/// assert!(geometry::median(&mut []).is_nan());
/// ```
pub fn median(values: &mut [f64]) -> f64 {
    values.sort_unstable_by(f64::total_cmp);
    let n = values.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    }
}
