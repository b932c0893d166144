//! The exact-erf GELU of the inference path, vectorised: `0.5 x (1 + erf(x / sqrt 2))` with
//! erf as the odd/even rational approximation used by Eigen and XLA (inputs clamped to
//! [-4, 4]; maximum absolute error below 5e-7 against erf in f64, so GELU is within
//! 3e-7 (1 + |x|)). candle's `gelu_erf` calls a
//! scalar `erff` per element, which was 5% of a bert-base step at batch 32.

use candle_core::{CpuStorage, CustomOp1, InplaceOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

// The published coefficients, kept digit for digit.
#[allow(clippy::excessive_precision)]
const ALPHA: [f32; 7] = [
    -1.609_603_3e-2,
    -2.954_599_8e-3,
    -7.349_906_3e-4,
    -5.692_506_4e-5,
    -2.101_024e-6,
    2.770_681_4e-8,
    -2.726_142_3e-10,
];
#[allow(clippy::excessive_precision)]
const BETA: [f32; 5] = [
    -1.426_473_9e-2,
    -7.373_329e-3,
    -1.682_827e-3,
    -2.133_740_6e-4,
    -1.456_607_2e-5,
];

/// erf(x) by the rational approximation (scalar form; the loops below vectorise it).
#[inline(always)]
pub fn erf_approx(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let mut p = ALPHA[6];
    for c in ALPHA[..6].iter().rev() {
        p = p * x2 + c;
    }
    let mut q = BETA[4];
    for c in BETA[..4].iter().rev() {
        q = q * x2 + c;
    }
    x * p / q
}

/// GELU of one value.
#[inline(always)]
pub fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + erf_approx(x * std::f32::consts::FRAC_1_SQRT_2))
}

#[inline(always)]
fn gelu_chunk(src: &[f32], dst: &mut [f32]) {
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = gelu(s);
    }
}

#[inline(always)]
fn gelu_chunk_in_place(x: &mut [f32]) {
    for v in x.iter_mut() {
        *v = gelu(*v);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gelu_chunk_avx512(src: &[f32], dst: &mut [f32]) {
    gelu_chunk(src, dst)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gelu_chunk_avx2(src: &[f32], dst: &mut [f32]) {
    gelu_chunk(src, dst)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gelu_chunk_in_place_avx512(x: &mut [f32]) {
    gelu_chunk_in_place(x)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gelu_chunk_in_place_avx2(x: &mut [f32]) {
    gelu_chunk_in_place(x)
}

/// GELU of a few values in place on the calling thread, in AVX-512: a product's epilogue on
/// the row it just stored (`kernels::Epilogue::BiasGelu`), the same bits as [`gelu_slice`].
///
/// # Safety
/// The CPU must have AVX-512F.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn gelu_row_in_place_avx512(x: &mut [f32]) {
    gelu_chunk_in_place(x)
}

/// [`gelu_slice`] over `x` itself: no output buffer to allocate, zero and fill.
pub fn gelu_slice_in_place(x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    let (wide, avx2) = (
        crate::cpu_features::CpuFeatures::get().avx512f,
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma"),
    );
    x.par_chunks_mut(16 * 1024).for_each(|c| {
        #[cfg(target_arch = "x86_64")]
        {
            // SAFETY: each variant runs only where the CPU has its features.
            if wide {
                return unsafe { gelu_chunk_in_place_avx512(c) };
            }
            if avx2 {
                return unsafe { gelu_chunk_in_place_avx2(c) };
            }
        }
        gelu_chunk_in_place(c)
    });
}

/// GELU of every element of `src` into `dst` (same length), in parallel chunks, with the
/// widest vector unit this CPU has.
pub fn gelu_slice(src: &[f32], dst: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    let (wide, avx2) = (
        crate::cpu_features::CpuFeatures::get().avx512f,
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma"),
    );
    dst.par_chunks_mut(16 * 1024)
        .zip(src.par_chunks(16 * 1024))
        .for_each(|(d, s)| {
            #[cfg(target_arch = "x86_64")]
            {
                // SAFETY: each variant runs only where the CPU has its features.
                if wide {
                    return unsafe { gelu_chunk_avx512(s, d) };
                }
                if avx2 {
                    return unsafe { gelu_chunk_avx2(s, d) };
                }
            }
            gelu_chunk(s, d)
        });
}

struct GeluErf;

impl CustomOp1 for GeluErf {
    fn name(&self) -> &'static str {
        "gelu-erf-vectorised"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let src = match storage {
            CpuStorage::F32(v) => match layout.contiguous_offsets() {
                Some((a, b)) => &v[a..b],
                None => candle_core::bail!("gelu: expected a contiguous tensor"),
            },
            _ => candle_core::bail!("gelu: expected f32"),
        };
        let mut out = vec![0f32; src.len()];
        gelu_slice(src, &mut out);
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }
}

struct GeluErfInPlace;

impl InplaceOp1 for GeluErfInPlace {
    fn name(&self) -> &'static str {
        "gelu-erf-vectorised-in-place"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> Result<()> {
        let (a, b) = match layout.contiguous_offsets() {
            Some(r) => r,
            None => candle_core::bail!("gelu: expected a contiguous tensor"),
        };
        match storage {
            CpuStorage::F32(v) => gelu_slice_in_place(&mut v[a..b]),
            _ => candle_core::bail!("gelu: expected f32"),
        }
        Ok(())
    }
}

/// [`gelu_erf`] that overwrites `x` in place, for a product's fresh output that nothing else
/// holds (the caller's guarantee: candle cannot tell whether another handle shares the
/// storage): no output buffer to allocate, zero and fill. Only a contiguous f32 CPU tensor
/// that spans its whole storage and is outside any gradient graph is overwritten; anything
/// else gets a new tensor as from [`gelu_erf`].
pub fn gelu_erf_fresh(x: Tensor) -> Result<Tensor> {
    if crate::attention::owns_whole_f32_storage(&x) {
        x.inplace_op1(&GeluErfInPlace)?;
        Ok(x)
    } else {
        gelu_erf(&x)
    }
}

/// GELU (exact-erf form) for the no-grad inference path: vectorised on f32 CPU tensors,
/// candle's `gelu_erf` otherwise.
pub fn gelu_erf(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?.apply_op1_no_bwd(&GeluErf)
    } else {
        x.gelu_erf()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn in_place_gelu_equals_the_copying_one_and_leaves_views_alone() {
        let data: Vec<f32> = (0..40_000).map(|i| (i as f32 - 20_000.0) * 3e-4).collect();
        let dev = candle_core::Device::Cpu;
        let fresh = Tensor::from_vec(data.clone(), (200, 200), &dev).unwrap();
        let copied = gelu_erf(&fresh).unwrap();
        let in_place = gelu_erf_fresh(fresh).unwrap();
        let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(flat(&in_place), flat(&copied));
        // A view of part of a storage gets a new tensor; its source is left as it was.
        let whole = Tensor::from_vec(data.clone(), (200, 200), &dev).unwrap();
        let part = whole.narrow(0, 10, 5).unwrap();
        let g = gelu_erf_fresh(part).unwrap();
        assert_eq!(flat(&whole), data);
        assert_eq!(flat(&g), flat(&copied.narrow(0, 10, 5).unwrap()));
    }

    /// erf in f64 by its Maclaurin series (|x| <= 3) or the continued fraction of erfc.
    fn erf64(x: f64) -> f64 {
        let ax = x.abs();
        let v = if ax <= 3.0 {
            let (mut term, mut sum, mut n) = (ax, ax, 0.0);
            while term.abs() > 1e-17 * sum.abs() {
                n += 1.0;
                term *= -ax * ax / n;
                sum += term / (2.0 * n + 1.0);
            }
            2.0 / std::f64::consts::PI.sqrt() * sum
        } else {
            // erfc(x) = exp(-x^2)/sqrt(pi) * 1/(x + 1/2/(x + 1/(x + 3/2/(x + ...)))).
            let mut f = ax;
            for k in (1..60).rev() {
                f = ax + (k as f64 / 2.0) / f;
            }
            1.0 - (-ax * ax).exp() / std::f64::consts::PI.sqrt() / f
        };
        v.copysign(x)
    }

    #[test]
    fn erf_approximation_is_within_its_bound() {
        let mut worst = 0f64;
        for i in -12_000..=12_000 {
            let x = i as f64 / 1000.0;
            worst = worst.max((erf_approx(x as f32) as f64 - erf64(x)).abs());
        }
        assert!(worst < 5e-7, "max |erf error| {worst}");
        // The reference itself, at hand-checked points.
        assert!((erf64(1.0) - 0.842_700_792_949_714_9).abs() < 1e-15);
        assert!((erf64(3.5) - 0.999_999_256_901_627_7).abs() < 1e-13);
    }

    #[test]
    fn gelu_matches_the_f64_formula_on_every_vector_path() {
        let src: Vec<f32> = (0..40_003).map(|i| (i as f32 - 20_000.0) * 7e-4).collect();
        let mut out = vec![0f32; src.len()];
        gelu_slice(&src, &mut out);
        for (&x, &y) in src.iter().zip(&out) {
            let want = 0.5 * x as f64 * (1.0 + erf64(x as f64 / 2f64.sqrt()));
            assert!(
                // 0.5 |x| times erf's absolute error, plus f32 rounding of the result.
                (y as f64 - want).abs() <= 3e-7 * (1.0 + (x as f64).abs()),
                "gelu({x}) = {y}, want {want}"
            );
        }
        let mut plain = vec![0f32; src.len()];
        gelu_chunk(&src, &mut plain);
        assert_eq!(
            plain, out,
            "vector and scalar forms evaluate the same expression"
        );
    }

    #[test]
    fn tensor_op_matches_candle_gelu_erf() {
        let dev = candle_core::Device::Cpu;
        let x = Tensor::randn(0f32, 3.0, (7, 300), &dev).unwrap();
        let a = gelu_erf(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let b = x
            .gelu_erf()
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let worst = a
            .iter()
            .zip(&b)
            .map(|(p, q)| (p - q).abs())
            .fold(0f32, f32::max);
        assert!(worst < 2e-6, "max difference {worst}");
    }
}
