//! `vln-client features`: convert the standard precomputed-feature TSV into the project's
//! memory-mapped store, export a store back to that TSV, and describe a store.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use vln_env::{convert_tsv, export_tsv, FeatureStore, StorePrecision};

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
    /// Write a feature store as the standard TSV (the inverse of `convert`), for tools that
    /// read the TSV (the Python package's `grvln.r2r.FeatureTsv`, upstream agents).
    Export(ExportArgs),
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

/// Arguments of `vln-client features export`.
#[derive(Debug, Args)]
struct ExportArgs {
    /// The feature store to export.
    #[arg(long)]
    store: PathBuf,
    /// Output TSV (.gz compresses).
    #[arg(long)]
    out: PathBuf,
    /// Only these scans (comma-separated) [default: every scan of the store].
    #[arg(long, value_delimiter = ',')]
    scans: Vec<String>,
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
        FeaturesCommand::Export(e) => {
            let rows = export(e)?;
            println!("wrote {rows} viewpoints to {}", e.out.display());
        }
        FeaturesCommand::Info { store } => println!("{}", describe(store)?),
    }
    Ok(())
}

fn convert(c: &ConvertArgs) -> anyhow::Result<usize> {
    convert_tsv(&c.tsv, &c.out, c.precision.into())
        .with_context(|| format!("converting {} into {}", c.tsv.display(), c.out.display()))
}

fn export(e: &ExportArgs) -> anyhow::Result<usize> {
    let store = FeatureStore::open(&e.store)
        .with_context(|| format!("opening feature store {}", e.store.display()))?;
    let rows = export_tsv(&store, &e.out, &e.scans)
        .with_context(|| format!("exporting {} into {}", e.store.display(), e.out.display()))?;
    if rows == 0 && !e.scans.is_empty() {
        anyhow::bail!(
            "--scans: none of {} is in {}",
            e.scans.join(","),
            e.store.display()
        );
    }
    Ok(rows)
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
    fn export_then_convert_gives_the_store_back() {
        let dir = tempfile::tempdir().unwrap();
        let tsv = dir.path().join("feat.tsv");
        write_tsv(&tsv, 4);
        let store = dir.path().join("a.store");
        convert(&ConvertArgs {
            tsv: tsv.clone(),
            out: store.clone(),
            precision: Precision::F32,
        })
        .unwrap();
        let exported = dir.path().join("back.tsv");
        let args = ExportArgs {
            store: store.clone(),
            out: exported.clone(),
            scans: vec![],
        };
        assert_eq!(export(&args).unwrap(), 2);
        assert_eq!(
            std::fs::read_to_string(&exported).unwrap(),
            std::fs::read_to_string(&tsv).unwrap()
        );
        let none = ExportArgs {
            scans: vec!["nope".into()],
            ..args
        };
        let err = format!("{:#}", export(&none).unwrap_err());
        assert!(err.contains("--scans") && err.contains("nope"), "{err}");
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
