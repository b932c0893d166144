//! Comparing model outputs.

/// The largest absolute difference of two equally long slices (panics when the lengths
/// differ: a test comparing different shapes is wrong).
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "lengths differ");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}
