//! The packed AVX-512 linear kernel against a plain triple loop, on odd sizes (partial row tiles
//! and partial column panels).

use vln_model::kernels::PackedLinear;

#[test]
fn packed_linear_matches_naive_product() {
    if !PackedLinear::supported() {
        eprintln!("SKIPPED: no AVX-512 on this CPU (the plain candle matmul is used instead)");
        return;
    }
    for &(m, k, n) in &[(1, 7, 5), (13, 19, 45), (16, 64, 96), (9, 33, 70)] {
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
