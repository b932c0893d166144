//! `vln-client features`: convert the standard precomputed-feature TSV into the project's
//! memory-mapped store, and describe a store.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use vln_env::{convert_tsv, FeatureStore, StorePrecision};

/// Arguments of `vln-client features`.
#[derive(Debug, Args)]
pub struct FeaturesArgs {
    #[command(subcommand)]
    command: FeaturesCommand,
}

#[derive(Debug, Subcommand)]
enum FeaturesCommand {
    /// Convert a TSV (`scanId, viewpointId, image_w, image_h, vfov, features` with base64
    /// 36 x D float32 features, e.g. ResNet-152 D = 2048) into a binary feature store.
    Convert(ConvertArgs),
    /// Print what a feature store holds (rows, dimension, precision).
    Info {
        /// The feature store to describe.
        store: PathBuf,
    },
}

/// Arguments of `vln-client features convert`.
#[derive(Debug, Args)]
struct ConvertArgs {
    /// Input TSV, read line by line (never loaded whole).
    #[arg(long)]
    tsv: PathBuf,
    /// Output store file.
    #[arg(long)]
    out: PathBuf,
    /// Storage precision: f32 is exact, f16 halves the size.
    #[arg(long, value_enum, default_value_t = Precision::F32)]
    precision: Precision,
}

/// Storage precision of a converted store.
#[derive(Debug, Clone, Copy, ValueEnum)]
enum Precision {
    F32,
    F16,
}

impl From<Precision> for StorePrecision {
    fn from(p: Precision) -> Self {
        match p {
            Precision::F32 => StorePrecision::F32,
            Precision::F16 => StorePrecision::F16,
        }
    }
}

/// Runs `vln-client features ...`.
pub fn run(args: &FeaturesArgs) -> anyhow::Result<()> {
    match &args.command {
        FeaturesCommand::Convert(c) => {
            let rows = convert(c)?;
            println!(
                "wrote {rows} viewpoints to {} ({:?})",
                c.out.display(),
                c.precision
            );
        }
        FeaturesCommand::Info { store } => println!("{}", describe(store)?),
    }
    Ok(())
}

fn convert(c: &ConvertArgs) -> anyhow::Result<usize> {
    convert_tsv(&c.tsv, &c.out, c.precision.into())
        .with_context(|| format!("converting {} into {}", c.tsv.display(), c.out.display()))
}

fn describe(path: &std::path::Path) -> anyhow::Result<String> {
    use vln_env::FeatureSource;
    let store = FeatureStore::open(path)
        .with_context(|| format!("opening feature store {}", path.display()))?;
    Ok(format!(
        "{}: {} viewpoints, 36 views x {} floats, {:?}",
        path.display(),
        store.len(),
        store.dim(),
        store.precision()
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use base64::Engine;
    use vln_env::FeatureSource;

    /// A two-viewpoint TSV in the standard layout, features `i * 0.5 + row` (exact in f16).
    fn write_tsv(path: &std::path::Path, dim: usize) {
        let mut text = String::new();
        for (row, vp) in ["vpA", "vpB"].iter().enumerate() {
            let floats: Vec<u8> = (0..36 * dim)
                .flat_map(|i| (i as f32 * 0.5 + row as f32).to_le_bytes())
                .collect();
            let b64 = base64::engine::general_purpose::STANDARD.encode(floats);
            text.push_str(&format!("scan1\t{vp}\t640\t480\t60\t{b64}\n"));
        }
        std::fs::write(path, text).unwrap();
    }

    #[test]
    fn converts_a_tsv_into_a_store_that_reads_back() {
        let dir = tempfile::tempdir().unwrap();
        let tsv = dir.path().join("feat.tsv");
        write_tsv(&tsv, 4);
        for precision in [Precision::F32, Precision::F16] {
            let out = dir.path().join(format!("feat.{precision:?}.store"));
            let args = ConvertArgs {
                tsv: tsv.clone(),
                out: out.clone(),
                precision,
            };
            assert_eq!(convert(&args).unwrap(), 2);
            let store = FeatureStore::open(&out).unwrap();
            assert_eq!(store.dim(), 4);
            let b = store.view_features("scan1", "vpB").unwrap();
            assert_eq!(b[0], 1.0);
            assert_eq!(b[143], 143.0 * 0.5 + 1.0);
            assert!(describe(&out).unwrap().contains("2 viewpoints"));
        }
    }

    #[test]
    fn a_missing_tsv_is_named_in_the_error() {
        let dir = tempfile::tempdir().unwrap();
        let args = ConvertArgs {
            tsv: dir.path().join("absent.tsv"),
            out: dir.path().join("x.store"),
            precision: Precision::F32,
        };
        let err = format!("{:#}", convert(&args).unwrap_err());
        assert!(err.contains("absent.tsv"), "{err}");
    }
}
