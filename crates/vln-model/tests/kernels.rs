//! The packed AVX-512 linear kernel against a plain triple loop, on odd sizes (partial row tiles
//! and partial column panels); the bf16 kernels (AMX, AVX512-BF16) against a scalar bf16-multiply /
//! f32-accumulate reference.

use rand::SeedableRng;
use vln_model::kernels::{Bf16Kernel, Epilogue, PackedLinear, PackedPrecision};

#[test]
fn packed_linear_matches_naive_product() {
    if !PackedLinear::supported() {
        eprintln!("SKIPPED: no AVX-512 on this CPU (the plain candle matmul is used instead)");
        return;
    }
    // The last two have small weights and many rows: split into row chunks (one partial).
    for &(m, k, n) in &[
        (1, 7, 5),
        (13, 19, 45),
        (16, 64, 96),
        (9, 33, 70),
        (300, 90, 40),
        (1000, 50, 200),
    ] {
        let w: Vec<f32> = (0..n * k)
            .map(|i| ((i * 31 % 97) as f32 - 48.0) / 40.0)
            .collect();
        let b: Vec<f32> = (0..n).map(|i| i as f32 * 0.01 - 0.2).collect();
        let x: Vec<f32> = (0..m * k)
            .map(|i| ((i * 17 % 89) as f32 - 44.0) / 30.0)
            .collect();
        let p = PackedLinear::pack(&w, Some(&b), n, k);
        let mut out = vec![f32::NAN; m * n];
        p.forward(&x, m, &mut out);
        for r in 0..m {
            for c in 0..n {
                let want: f64 = b[c] as f64
                    + (0..k)
                        .map(|i| x[r * k + i] as f64 * w[c * k + i] as f64)
                        .sum::<f64>();
                let got = out[r * n + c] as f64;
                assert!(
                    (got - want).abs() <= 1e-4,
                    "({m},{k},{n}) [{r}][{c}]: {got} vs {want}"
                );
            }
        }
    }
}

#[test]
fn packed_f16_weights_match_the_rounded_product() {
    if !PackedLinear::supported() {
        eprintln!("SKIPPED: no AVX-512 on this CPU");
        return;
    }
    let (m, k, n) = (10, 37, 70);
    let w: Vec<f32> = (0..n * k)
        .map(|i| ((i * 31 % 97) as f32 - 48.0) / 40.0)
        .collect();
    let x: Vec<f32> = (0..m * k)
        .map(|i| ((i * 17 % 89) as f32 - 44.0) / 30.0)
        .collect();
    let p = PackedLinear::pack_with(&w, None, n, k, vln_model::kernels::PackedPrecision::F16);
    let mut out = vec![0f32; m * n];
    p.forward(&x, m, &mut out);
    for r in 0..m {
        for c in 0..n {
            let want: f64 = (0..k)
                .map(|i| x[r * k + i] as f64 * half::f16::from_f32(w[c * k + i]).to_f64())
                .sum();
            assert!((out[r * n + c] as f64 - want).abs() <= 1e-4, "[{r}][{c}]");
        }
    }
}

/// The bf16 kernels available on this CPU (none: the bf16 tests only check the fallback).
fn bf16_kernels() -> Vec<Bf16Kernel> {
    [Bf16Kernel::Amx, Bf16Kernel::Avx512]
        .into_iter()
        .filter(|k| k.available())
        .collect()
}

fn bf16(v: f32) -> f32 {
    half::bf16::from_f32(v).to_f32()
}

/// Scalar reference of the bf16 kernels: inputs rounded to bf16 (round-to-nearest-even), each
/// product exact in f32, added into an f32 accumulator pair by pair of k in the order of the
/// `vdpbf16ps` definition (`k = 2p + 1` then `k = 2p`, k zero-padded), the bias added last.
/// The AVX512-BF16 kernel must equal it bit for bit; the AMX unit sums in its own order, so it
/// is held to the summation error bound of [`bf16_bound_holds`] (as is AVX512-BF16).
fn bf16_reference(x: &[f32], w: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
    let mut out = vec![0f32; m * n];
    for r in 0..m {
        for c in 0..n {
            let mut acc = 0f32;
            let term = |i: usize| {
                if i < k {
                    bf16(x[r * k + i]) * bf16(w[c * k + i])
                } else {
                    0.0
                }
            };
            for p in 0..k.div_ceil(2) {
                acc += term(2 * p + 1);
                acc += term(2 * p);
            }
            out[r * n + c] = acc + b[c];
        }
    }
    out
}

/// Error bound of an f32 sum of `k` exact products plus a bias against the exact (f64) sum:
/// `(k + 1) u sum |terms|`, `u = 2^-24` (standard recursive-summation bound, first order).
fn bf16_bound_holds(got: f32, x: &[f32], w: &[f32], b: f32) -> (bool, f64) {
    let mut exact = b as f64;
    let mut abs = (b as f64).abs();
    for (a, c) in x.iter().zip(w) {
        let p = bf16(*a) as f64 * bf16(*c) as f64;
        exact += p;
        abs += p.abs();
    }
    let bound = (x.len() as f64 + 1.0) * 2f64.powi(-24) * abs * 1.01;
    (
        (got as f64 - exact).abs() <= bound,
        (got as f64 - exact).abs(),
    )
}

#[test]
fn bf16_kernels_match_the_scalar_reference() {
    let kernels = bf16_kernels();
    if kernels.is_empty() {
        eprintln!("SKIPPED: no AVX512-BF16 / AMX on this CPU (the f32 kernel is used instead)");
        return;
    }
    use rand::Rng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    // Partial row tiles (1, 7, 17, 40, 70 rows), odd k (padding to 32), partial panels, K
    // longer than one AMX slice (768) and several row chunks per product (300 rows).
    for &(m, k, n) in &[
        (1, 7, 5),
        (7, 37, 45),
        (17, 64, 96),
        (40, 100, 70),
        (70, 768, 33),
        (300, 90, 40),
    ] {
        let w: Vec<f32> = (0..n * k).map(|_| rng.random_range(-1.0..1.0)).collect();
        let b: Vec<f32> = (0..n).map(|_| rng.random_range(-0.5..0.5)).collect();
        let x: Vec<f32> = (0..m * k).map(|_| rng.random_range(-2.0..2.0)).collect();
        let want = bf16_reference(&x, &w, &b, m, k, n);
        for &kernel in &kernels {
            let p = PackedLinear::pack_with(&w, Some(&b), n, k, PackedPrecision::Bf16(kernel));
            assert_eq!(p.kernel_name(), kernel.name());
            let mut out = vec![f32::NAN; m * n];
            p.forward(&x, m, &mut out);
            let mut exact = 0usize;
            for r in 0..m {
                for c in 0..n {
                    let got = out[r * n + c];
                    let (ok, err) =
                        bf16_bound_holds(got, &x[r * k..(r + 1) * k], &w[c * k..(c + 1) * k], b[c]);
                    assert!(
                        ok,
                        "{kernel:?} ({m},{k},{n}) [{r}][{c}]: {got}, error {err}"
                    );
                    exact += (got.to_bits() == want[r * n + c].to_bits()) as usize;
                }
            }
            eprintln!(
                "{kernel:?} ({m},{k},{n}): {exact}/{} bit-identical to the sequential scalar sum",
                m * n
            );
            if kernel == Bf16Kernel::Avx512 {
                assert_eq!(exact, m * n, "AVX512-BF16 must be bit-exact ({m},{k},{n})");
            }
        }
    }
}

#[test]
fn bf16_request_without_a_bf16_kernel_falls_back_cleanly() {
    // Packing for a kernel this CPU lacks must never run its instructions: it falls back to
    // the next kernel down and still computes the product.
    let (m, k, n) = (3, 40, 20);
    let w: Vec<f32> = (0..n * k).map(|i| ((i % 13) as f32 - 6.0) / 8.0).collect();
    let x: Vec<f32> = (0..m * k).map(|i| ((i % 7) as f32 - 3.0) / 4.0).collect();
    if !PackedLinear::supported() {
        eprintln!("SKIPPED: no AVX-512 (packing is not used at all)");
        return;
    }
    let p = PackedLinear::pack_with(&w, None, n, k, PackedPrecision::Bf16(Bf16Kernel::Amx));
    let expected = match Bf16Kernel::Amx.or_fallback() {
        Some(kernel) => kernel.name(),
        None => "avx512-f32",
    };
    assert_eq!(p.kernel_name(), expected);
    let mut out = vec![0f32; m * n];
    p.forward(&x, m, &mut out);
    for r in 0..m {
        for c in 0..n {
            let want: f32 = (0..k).map(|i| x[r * k + i] * w[c * k + i]).sum();
            assert!((out[r * n + c] - want).abs() <= 2e-2, "[{r}][{c}]");
        }
    }
}

#[test]
fn bf16_padding_is_zero_even_after_a_product_that_left_infinities_behind() {
    let kernels = bf16_kernels();
    if kernels.is_empty() {
        eprintln!("SKIPPED: no AVX512-BF16 / AMX on this CPU (the f32 kernel is used instead)");
        return;
    }
    use rand::Rng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    for &kernel in &kernels {
        // A large product whose activations are all infinite fills the reused bf16 activation
        // buffer with infinities ...
        let (m0, k0, n0) = (64, 256, 32);
        let w0: Vec<f32> = (0..n0 * k0).map(|_| rng.random_range(-1.0..1.0)).collect();
        let p0 = PackedLinear::pack_with(&w0, None, n0, k0, PackedPrecision::Bf16(kernel));
        let mut out0 = vec![0f32; m0 * n0];
        p0.forward(&vec![f32::INFINITY; m0 * k0], m0, &mut out0);
        // ... then a smaller one with padded rows (m = 5) and padded k (k = 45): an infinity
        // left in the padding would turn into NaN against the zero-padded weights.
        let (m, k, n) = (5, 45, 20);
        let w: Vec<f32> = (0..n * k).map(|_| rng.random_range(-1.0..1.0)).collect();
        let b: Vec<f32> = (0..n).map(|_| rng.random_range(-0.5..0.5)).collect();
        let x: Vec<f32> = (0..m * k).map(|_| rng.random_range(-2.0..2.0)).collect();
        let p = PackedLinear::pack_with(&w, Some(&b), n, k, PackedPrecision::Bf16(kernel));
        let mut out = vec![f32::NAN; m * n];
        p.forward(&x, m, &mut out);
        for r in 0..m {
            for c in 0..n {
                let got = out[r * n + c];
                let (ok, err) =
                    bf16_bound_holds(got, &x[r * k..(r + 1) * k], &w[c * k..(c + 1) * k], b[c]);
                assert!(ok, "{kernel:?} [{r}][{c}]: {got}, error {err}");
            }
        }
    }
}

#[test]
fn the_gelu_epilogue_equals_the_product_then_gelu_bit_for_bit() {
    if !PackedLinear::supported() {
        eprintln!("SKIPPED: no AVX-512 on this CPU");
        return;
    }
    let mut precisions = vec![PackedPrecision::F32, PackedPrecision::F16];
    precisions.extend(bf16_kernels().into_iter().map(PackedPrecision::Bf16));
    // Partial row tiles and column panels; the last two take row chunks (small weights, many
    // rows) on the f32 kernel and several row chunks on the bf16 ones.
    for &(m, k, n) in &[
        (1, 7, 5),
        (13, 19, 45),
        (17, 64, 96),
        (300, 90, 40),
        (600, 50, 200),
    ] {
        let w: Vec<f32> = (0..n * k)
            .map(|i| ((i * 31 % 97) as f32 - 48.0) / 9.0)
            .collect();
        let b: Vec<f32> = (0..n).map(|i| i as f32 * 0.05 - 1.0).collect();
        let x: Vec<f32> = (0..m * k)
            .map(|i| ((i * 17 % 89) as f32 - 44.0) / 30.0)
            .collect();
        for &precision in &precisions {
            let p = PackedLinear::pack_with(&w, Some(&b), n, k, precision);
            let mut want = vec![f32::NAN; m * n];
            p.forward(&x, m, &mut want);
            // Sums well past GELU's clamp at |x / sqrt 2| = 4, on both sides.
            let (lo, hi) = want
                .iter()
                .fold((0f32, 0f32), |(a, b), &v| (a.min(v), b.max(v)));
            assert!(lo < -6.0 && hi > 6.0, "({m},{k},{n}): sums in {lo}..{hi}");
            vln_model::activation::gelu_slice_in_place(&mut want);
            let mut got = vec![f32::NAN; m * n];
            p.forward_with(&x, m, &mut got, Epilogue::BiasGelu);
            let same = got
                .iter()
                .zip(&want)
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(
                same,
                "({m},{k},{n}) {}: fused GELU differs",
                p.kernel_name()
            );
        }
    }
}

#[test]
fn split_bf16_products_are_within_two_to_the_minus_fifteen_of_the_exact_sum() {
    let kernels = bf16_kernels();
    if kernels.is_empty() {
        eprintln!("SKIPPED: no bf16 kernel on this CPU");
        return;
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    // Partial panels and row tiles, a k that is not a multiple of 32 (the three parts meet
    // inside tile rows), and the visual projection's shape.
    for &(m, k, n) in &[(1, 7, 5), (15, 45, 70), (33, 100, 64), (30, 2176, 192)] {
        let mut r = |len: usize, scale: f32| -> Vec<f32> {
            (0..len)
                .map(|_| rand::Rng::random_range(&mut rng, -scale..scale))
                .collect()
        };
        let (w, x, b) = (r(n * k, 0.2), r(m * k, 3.0), r(n, 0.5));
        for &kernel in &kernels {
            let split =
                PackedLinear::pack_with(&w, Some(&b), n, k, PackedPrecision::Bf16x3(kernel));
            let plain = PackedLinear::pack_with(&w, Some(&b), n, k, PackedPrecision::Bf16(kernel));
            assert!(
                split.kernel_name().ends_with("bf16x3"),
                "{}",
                split.kernel_name()
            );
            assert!(!split.is_bf16() && plain.is_bf16());
            let (mut got, mut rounded) = (vec![f32::NAN; m * n], vec![f32::NAN; m * n]);
            split.forward(&x, m, &mut got);
            plain.forward(&x, m, &mut rounded);
            let (mut worst, mut worst_plain) = (0f64, 0f64);
            for row in 0..m {
                for col in 0..n {
                    let terms = (0..k).map(|i| x[row * k + i] as f64 * w[col * k + i] as f64);
                    let size: f64 = terms.clone().map(f64::abs).sum::<f64>() + b[col].abs() as f64;
                    let want = terms.sum::<f64>() + b[col] as f64;
                    let at = row * n + col;
                    worst = worst.max((got[at] as f64 - want).abs() / size);
                    worst_plain = worst_plain.max((rounded[at] as f64 - want).abs() / size);
                }
            }
            let what = format!("({m},{k},{n}) {}", kernel.name());
            eprintln!("{what}: split {worst:.2e}, plain bf16 {worst_plain:.2e}");
            assert!(worst <= 2f64.powi(-15), "{what}: split error {worst:e}");
            // Plain bf16 is off by its rounding (2^-9 per input): the split is far closer.
            if k >= 45 {
                assert!(
                    worst * 16.0 < worst_plain,
                    "{what}: {worst:e} vs {worst_plain:e}"
                );
            }
        }
    }
}
