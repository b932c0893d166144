//! Which arithmetic the dense layers of [`crate::Navigator`] use: the requested [`Precision`]
//! and the [`ComputePath`] it resolves to on this CPU.

use std::fmt;
use std::str::FromStr;

use crate::cpu_features::CpuFeatures;
use crate::error::ModelError;
use crate::kernels::{Bf16Kernel, PackedPrecision};

/// Requested precision of the dense layers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Precision {
    /// f32 everywhere (exact against the reference computation).
    #[default]
    F32,
    /// bf16 weights and activations with f32 accumulation in the dense layers (layer norms,
    /// softmax, attention and the GRU gates stay f32); f32 where the CPU has no bf16 kernel.
    Bf16,
    /// bf16 where the CPU has AMX or AVX512-BF16, else f32.
    Auto,
}

impl Precision {
    /// `f32`, `bf16` or `auto`.
    pub fn as_str(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
            Precision::Auto => "auto",
        }
    }
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Precision {
    type Err = ModelError;

    fn from_str(s: &str) -> Result<Self, ModelError> {
        match s.trim().to_ascii_lowercase().as_str() {
            "f32" | "fp32" => Ok(Precision::F32),
            "bf16" => Ok(Precision::Bf16),
            "auto" => Ok(Precision::Auto),
            other => Err(ModelError::InvalidInput {
                field: "precision".into(),
                message: format!("expected f32, bf16 or auto, got {other:?}"),
            }),
        }
    }
}

/// The kernel the dense layers run, as resolved on this CPU.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ComputePath {
    /// AMX tiles, bf16 x bf16 -> f32.
    AmxBf16,
    /// AVX512-BF16 dot products, bf16 x bf16 -> f32.
    Avx512Bf16,
    /// The packed AVX-512 f32 kernel.
    Avx512F32,
    /// The packed AVX-512 kernel with f16 weights (f32 arithmetic).
    Avx512F16Weights,
    /// candle's matmul, f32 (no AVX-512, or packing turned off).
    CandleF32,
}

impl ComputePath {
    /// `amx-bf16`, `avx512-bf16`, `avx512-f32`, `avx512-f16w` or `candle-f32`.
    pub fn name(self) -> &'static str {
        match self {
            ComputePath::AmxBf16 => "amx-bf16",
            ComputePath::Avx512Bf16 => "avx512-bf16",
            ComputePath::Avx512F32 => "avx512-f32",
            ComputePath::Avx512F16Weights => "avx512-f16w",
            ComputePath::CandleF32 => "candle-f32",
        }
    }

    /// True for the bf16 paths.
    pub fn is_bf16(self) -> bool {
        matches!(self, ComputePath::AmxBf16 | ComputePath::Avx512Bf16)
    }

    /// How the dense layers are packed for this path (`None`: not packed, candle matmul).
    pub fn packing(self) -> Option<PackedPrecision> {
        match self {
            ComputePath::AmxBf16 => Some(PackedPrecision::Bf16(Bf16Kernel::Amx)),
            ComputePath::Avx512Bf16 => Some(PackedPrecision::Bf16(Bf16Kernel::Avx512)),
            ComputePath::Avx512F32 => Some(PackedPrecision::F32),
            ComputePath::Avx512F16Weights => Some(PackedPrecision::F16),
            ComputePath::CandleF32 => None,
        }
    }

    /// Every path this machine can run (for tests and benchmarks that force each one).
    pub fn available() -> Vec<ComputePath> {
        let f = CpuFeatures::get();
        let mut v = Vec::new();
        if f.amx_bf16 {
            v.push(ComputePath::AmxBf16);
        }
        if f.avx512bf16 {
            v.push(ComputePath::Avx512Bf16);
        }
        if f.avx512f {
            v.push(ComputePath::Avx512F32);
            v.push(ComputePath::Avx512F16Weights);
        }
        v.push(ComputePath::CandleF32);
        v
    }
}

impl fmt::Display for ComputePath {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Resolves a request on a machine with `features`.
///
/// * `packed == false` or no AVX-512: [`ComputePath::CandleF32`].
/// * `F32`: the packed f32 kernel (f16 weights when `f16_weights`).
/// * `Bf16` / `Auto`: `bf16_kernel` if given and available, else the best bf16 kernel (AMX,
///   then AVX512-BF16), else the f32 path as for `F32`.
pub fn resolve(
    features: CpuFeatures,
    packed: bool,
    precision: Precision,
    f16_weights: bool,
    bf16_kernel: Option<Bf16Kernel>,
) -> ComputePath {
    if !packed || !features.avx512f {
        return ComputePath::CandleF32;
    }
    let f32_path = if f16_weights {
        ComputePath::Avx512F16Weights
    } else {
        ComputePath::Avx512F32
    };
    if precision == Precision::F32 {
        return f32_path;
    }
    let amx = features.amx_bf16 && features.avx512bf16;
    let avx = features.avx512bf16;
    match bf16_kernel {
        Some(Bf16Kernel::Avx512) if avx => ComputePath::Avx512Bf16,
        _ if amx => ComputePath::AmxBf16,
        _ if avx => ComputePath::Avx512Bf16,
        _ => f32_path,
    }
}
