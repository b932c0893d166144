//! `vln-client benchmark`: generate the learnable benchmark world and score the reference agents
//! on it.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use vln_env::benchmark::{
    default_dir, ensure_at, generate, mirrored_file, relayout_file, run_baseline, split_file,
    write_mirrored_relayout, write_recapture, write_relayout, Baseline, BenchmarkConfig,
    BenchmarkSummary, Split, SUMMARY_FILE,
};
use vln_env::{load_r2r, Connectivity, Summary};

/// Generate the benchmark world or score the reference agents on it.
#[derive(Debug, Args)]
pub struct BenchmarkArgs {
    #[command(subcommand)]
    command: BenchmarkCommand,
}

#[derive(Debug, Subcommand)]
enum BenchmarkCommand {
    /// Generate the world: R2R_{train,val_seen,val_unseen}.json, the augmented training paths
    /// R2R_train_aug.json, features.f16.store, benchmark.json.
    Generate(GenerateArgs),
    /// Score the random-walk, always-forward and shortest-path-oracle agents.
    Baselines(BaselinesArgs),
    /// Render the training scans again through another draw of the sensor noise (a recapture:
    /// same houses, objects and decor), into a feature store (for `vln-train eval --features`).
    Recapture(RecaptureArgs),
    /// Lay the training houses afresh (variant K: the same graphs, new rooms, objects, doors,
    /// decor and noise) with new paths and instructions: R2R_train_relayout<K>.json and
    /// features.train_relayout<K>.f16.store beside the world's files, for the trainer's
    /// --train-files train,train_relayout<K>.
    Relayout(RelayoutArgs),
}

/// Which world: the full one or the small one used by tests and CI, with overrides.
#[derive(Debug, Args)]
struct WorldArgs {
    /// Use the small world (6 scans, D = 64) instead of the full one.
    #[arg(long, env = "VLN_BENCHMARK_SMALL")]
    small: bool,
    /// Seed of every random choice.
    #[arg(long, env = "VLN_BENCHMARK_SEED")]
    seed: Option<u64>,
    /// Feature dimension of one view.
    #[arg(long, env = "VLN_BENCHMARK_DIM")]
    dim: Option<usize>,
    /// Paths of the augmented training file R2R_train_aug.json (3 instructions each; training
    /// scans only; 0: no file). Default: 20000 (full world: 60 000 episodes, each seen about
    /// once by a 120 000-episode run at the trainer's default --aug-ratio 0.5), 600 with --small.
    #[arg(long, env = "VLN_BENCHMARK_AUG_PATHS")]
    aug_paths: Option<usize>,
    /// Restrict to these scans (comma-separated; they need R2R training scans and unseen ones).
    #[arg(long, value_delimiter = ',')]
    scans: Vec<String>,
    /// Output folder (default: `<repo>/.cache/<world name>`, or $VLN_BENCHMARK_DIR/<name>).
    #[arg(long, env = "VLN_BENCHMARK_OUT")]
    out: Option<PathBuf>,
}

impl WorldArgs {
    fn config(&self) -> BenchmarkConfig {
        let mut c = if self.small {
            BenchmarkConfig::small()
        } else {
            BenchmarkConfig::default()
        };
        if let Some(seed) = self.seed {
            c.seed = seed;
        }
        if let Some(dim) = self.dim {
            c.dim = dim;
        }
        if let Some(n) = self.aug_paths {
            c.aug_paths = n;
        }
        if !self.scans.is_empty() {
            c.scans = self.scans.clone();
        }
        c
    }

    fn dir(&self, config: &BenchmarkConfig) -> PathBuf {
        self.out.clone().unwrap_or_else(|| default_dir(config))
    }
}

#[derive(Debug, Args)]
struct GenerateArgs {
    #[command(flatten)]
    world: WorldArgs,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
struct BaselinesArgs {
    #[command(flatten)]
    world: WorldArgs,
    /// Only this split (train, val_seen, val_unseen, train_aug); default: the standard three.
    #[arg(long)]
    split: Option<String>,
    /// Seed of the random walk.
    #[arg(long, default_value_t = 0)]
    walk_seed: u64,
    /// Print one JSON object: {split: {baseline: {tl, ne, osr, sr, spl, ndtw, sdtw, episodes}}}.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
struct RecaptureArgs {
    #[command(flatten)]
    world: WorldArgs,
    /// Which draw of the noise (1, 2, ...; 0 is the world's own features.f16.store).
    #[arg(long)]
    capture: u32,
    /// The store to write (default: `<world folder>/features.capture<K>.f16.store`).
    #[arg(long = "store")]
    store: Option<PathBuf>,
}

#[derive(Debug, Args)]
struct RelayoutArgs {
    #[command(flatten)]
    world: WorldArgs,
    /// Which variant (1..=999; 0 is the world's own layout).
    #[arg(long)]
    variant: u32,
    /// Paths to lay (3 instructions each, the generator's full grammar and counting share).
    #[arg(long, default_value_t = 40_000)]
    paths: usize,
    /// The split name of the files (R2R_<NAME>.json, features.<NAME>.f16.store); default
    /// train_relayout<K>. A held-out variant under another name (e.g. val_relayout) can pick
    /// checkpoints: `vln-train train --selection-split val_relayout`. With --mirror the default
    /// is train_mirror<K>.
    #[arg(long)]
    name: Option<String>,
    /// Lay the mirror images of the training graphs (x negated: left and right swap, lengths
    /// stay; scan ids <scan>~m<K>): floor plans that no training house has. Mirrored variant K
    /// is a different house from plain variant K.
    #[arg(long)]
    mirror: bool,
}

/// Runs `vln-client benchmark ...`.
pub fn run(args: BenchmarkArgs) -> Result<()> {
    match args.command {
        BenchmarkCommand::Generate(a) => run_generate(a),
        BenchmarkCommand::Baselines(a) => run_baselines(a),
        BenchmarkCommand::Recapture(a) => run_recapture(a),
        BenchmarkCommand::Relayout(a) => run_relayout(a),
    }
}

fn run_relayout(args: RelayoutArgs) -> Result<()> {
    let config = args.world.config();
    let dir = args.world.dir(&config);
    let started = Instant::now();
    let name = args.name.clone().unwrap_or_else(|| {
        if args.mirror {
            mirrored_file(args.variant)
        } else {
            relayout_file(args.variant)
        }
    });
    let write = if args.mirror {
        write_mirrored_relayout
    } else {
        write_relayout
    };
    let r = write(&config, args.variant, args.paths, &name, &dir).with_context(|| {
        format!(
            "laying {}variant {} of '{}' into {}",
            if args.mirror { "mirrored " } else { "" },
            args.variant,
            config.name,
            dir.display()
        )
    })?;
    let st = &r.stats;
    println!(
        "{}variant {} of '{}': {} re-laid training scans ({} viewpoints, {} rooms, {} objects, {} \
         doors); {} paths, {} instructions ({:.1}% need memory, {} counting paths), {:.2} hops \
         and {:.1} m on average ({:.1} s)",
        if r.mirrored { "mirrored " } else { "" },
        r.variant,
        config.name,
        r.scans.len(),
        r.viewpoints,
        r.rooms,
        r.objects,
        r.doors,
        st.paths,
        st.instructions,
        100.0 * st.memory_share,
        st.counting_paths,
        st.hops_mean,
        st.length_mean,
        started.elapsed().as_secs_f64()
    );
    println!("  {}\n  {}", r.file.display(), r.store.display());
    Ok(())
}

fn run_recapture(args: RecaptureArgs) -> Result<()> {
    let config = args.world.config();
    let out = args.store.clone().unwrap_or_else(|| {
        args.world
            .dir(&config)
            .join(format!("features.capture{}.f16.store", args.capture))
    });
    let started = Instant::now();
    let r = write_recapture(&config, args.capture, &out)
        .with_context(|| format!("rendering capture {} into {}", args.capture, out.display()))?;
    println!(
        "capture {} of '{}': {} training scans, {} viewpoints in {} ({:.1} s)",
        args.capture,
        config.name,
        r.scans.len(),
        r.viewpoints,
        out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn run_generate(args: GenerateArgs) -> Result<()> {
    let config = args.world.config();
    let dir = args.world.dir(&config);
    let started = Instant::now();
    let summary = generate(&config, &dir).with_context(|| {
        format!(
            "generating benchmark '{}' into {}",
            config.name,
            dir.display()
        )
    })?;
    let seconds = started.elapsed().as_secs_f64();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print_summary(&summary, &dir, seconds);
    }
    Ok(())
}

fn print_summary(s: &BenchmarkSummary, dir: &Path, seconds: f64) {
    println!(
        "benchmark '{}' (seed {}, D = {}) in {} ({seconds:.1} s)",
        s.config.name,
        s.config.seed,
        s.config.dim,
        dir.display()
    );
    println!(
        "{} scans, {} viewpoints, {} rooms, {} objects, {} doors; vocabulary {} words",
        s.scans, s.viewpoints, s.rooms, s.objects, s.doors, s.vocabulary_size
    );
    println!(
        "{:<11} {:>6} {:>6} {:>6} {:>7} {:>8} {:>10} {:>12} {:>7}",
        "split", "scans", "paths", "r2r", "instr", "memory", "hops", "metres", "words"
    );
    for st in &s.splits {
        println!(
            "{:<11} {:>6} {:>6} {:>6} {:>7} {:>7.1}% {:>4.2} {}-{} {:>5.1} {:>4.1}-{:<4.1} {:>7.1}",
            st.split,
            st.scans,
            st.paths,
            st.r2r_paths,
            st.instructions,
            100.0 * st.memory_share,
            st.hops_mean,
            st.hops_min,
            st.hops_max,
            st.length_mean,
            st.length_min,
            st.length_max,
            st.words_mean
        );
    }
}

fn run_baselines(args: BaselinesArgs) -> Result<()> {
    let config = args.world.config();
    let dir = ensure_at(&args.world.dir(&config), &config)
        .with_context(|| format!("preparing benchmark '{}'", config.name))?;
    let splits: Vec<Split> = match &args.split {
        None => Split::ALL.to_vec(),
        Some(name) => match Split::from_name(name) {
            Some(s) => vec![s],
            None => {
                bail!(
                    "--split: unknown split '{name}' (expected train, val_seen, val_unseen or train_aug)"
                )
            }
        },
    };
    let conn = Connectivity::load_bundled().context("loading the bundled connectivity graphs")?;
    let mut table: Vec<(Split, Baseline, Summary)> = Vec::new();
    for split in splits {
        let file = split_file(&dir, split);
        let episodes = load_r2r(&file, &conn)?;
        for b in Baseline::ALL {
            table.push((split, b, run_baseline(b, &episodes, &conn, args.walk_seed)?));
        }
    }
    if args.json {
        let mut root = serde_json::Map::new();
        for (split, b, s) in &table {
            let entry = root
                .entry(split.name().to_string())
                .or_insert_with(|| serde_json::Value::Object(Default::default()));
            if let serde_json::Value::Object(m) = entry {
                m.insert(b.name().to_string(), serde_json::to_value(s)?);
            }
        }
        println!("{}", serde_json::to_string_pretty(&root)?);
    } else {
        println!(
            "benchmark in {} (summary: {})",
            dir.display(),
            dir.join(SUMMARY_FILE).display()
        );
        println!(
            "{:<11} {:<8} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6}",
            "split", "agent", "TL", "NE", "OSR", "SR", "SPL", "nDTW", "SDTW", "n"
        );
        for (split, b, s) in &table {
            println!(
                "{:<11} {:<8} {:>6.2} {:>6.2} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>6}",
                split.name(),
                b.name(),
                s.tl,
                s.ne,
                s.osr,
                s.sr,
                s.spl,
                s.ndtw,
                s.sdtw,
                s.episodes
            );
        }
    }
    Ok(())
}
