//! Generating a benchmark world and writing it in the real formats.

use std::collections::{BTreeMap, BTreeSet, HashSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{mpsc, Mutex};
use std::time::Instant;

use super::concepts::ConceptEmbeddings;
use super::language::PathFacts;
use super::layout::SceneLayout;
use super::render::{RenderParams, SceneRenderer};
use super::rng::SplitMix64;
use super::splits::{
    path_length, plan_split, PathOrigin, PlannedPath, ScanContext, SourcePath, Split,
};
use super::stats::{words, BenchmarkSummary, SplitStats};
use super::{split_file, BenchmarkConfig, FEATURES_FILE, GENERATOR_VERSION, SUMMARY_FILE};
use crate::data::{bundled_connectivity_dir, bundled_r2r_dir, read_maybe_gz, resolve_maybe_gz};
use crate::episodes::{parse_r2r_paths, write_r2r, R2rPath};
use crate::error::{EnvError, Result};
use crate::features::{FeatureStoreWriter, StorePrecision};
use crate::graph::Connectivity;
use crate::panorama::VIEWS;

/// Runs `f` over `items` on all cores (std threads), keeping the order of the results.
pub(super) fn par_map<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let workers = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .min(items.len().max(1));
    let next = AtomicUsize::new(0);
    let slots: Mutex<Vec<Option<R>>> = Mutex::new((0..items.len()).map(|_| None).collect());
    std::thread::scope(|s| {
        for _ in 0..workers {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(item) = items.get(i) else { break };
                let r = f(item);
                if let Ok(mut slots) = slots.lock() {
                    slots[i] = Some(r);
                }
            });
        }
    });
    slots
        .into_inner()
        .unwrap_or_default()
        .into_iter()
        .flatten()
        .collect()
}

/// The R2R paths of a bundled file that lie on loaded graphs, and every scan the file names.
fn read_source(path: &Path, conn: &Connectivity) -> Result<(Vec<SourcePath>, BTreeSet<String>)> {
    let name = resolve_maybe_gz(path).display().to_string();
    let entries = parse_r2r_paths(&name, &read_maybe_gz(path)?)?;
    let mut seen = HashSet::new();
    let mut scans = BTreeSet::new();
    let mut out = Vec::new();
    for e in entries {
        scans.insert(e.scan.clone());
        if !seen.insert(e.path_id) {
            continue;
        }
        let Ok(graph) = conn.get(&e.scan) else {
            continue;
        };
        let Some(path) = e
            .path
            .iter()
            .map(|id| graph.index_of(id))
            .collect::<Option<Vec<_>>>()
        else {
            continue;
        };
        out.push(SourcePath {
            path_id: e.path_id,
            scan: e.scan,
            path,
            heading: e.heading,
        });
    }
    Ok((out, scans))
}

pub(super) struct SplitOutput {
    split: Split,
    pub(super) entries: Vec<R2rPath>,
    pub(super) stats: SplitStats,
    memory_ids: Vec<String>,
}

/// One path's entry with its instructions, and which of them need memory.
struct PathOutput {
    entry: R2rPath,
    memory: Vec<usize>,
    words: Vec<usize>,
    length: f64,
    hops: usize,
}

fn describe_path(
    p: &PlannedPath,
    contexts: &BTreeMap<&str, ScanContext<'_>>,
    config: &BenchmarkConfig,
) -> Option<PathOutput> {
    let ctx = contexts.get(p.scan.as_str())?;
    let facts = PathFacts::new(ctx.graph, ctx.layout, &p.path, p.heading);
    let mut instructions = Vec::with_capacity(config.instructions_per_path);
    let mut memory = Vec::new();
    let mut word_counts = Vec::with_capacity(config.instructions_per_path);
    for k in 0..config.instructions_per_path {
        let mut rng =
            SplitMix64::for_tag(config.seed, &format!("instr/{}/{}/{k}", p.scan, p.path_id));
        let ins = facts.describe(&mut rng);
        if ins.needs_memory {
            memory.push(k);
        }
        word_counts.push(words(&ins.text).count());
        instructions.push(ins.text);
    }
    let length = path_length(ctx.graph, &p.path);
    Some(PathOutput {
        entry: R2rPath {
            distance: Some((length * 100.0).round() / 100.0),
            scan: p.scan.clone(),
            path_id: p.path_id,
            path: p
                .path
                .iter()
                .map(|&i| ctx.graph.viewpoint(i).id.clone())
                .collect(),
            heading: p.heading,
            instructions,
        },
        memory,
        words: word_counts,
        length,
        hops: p.path.len() - 1,
    })
}

pub(super) fn write_split(
    split: Split,
    planned: &[PlannedPath],
    contexts: &BTreeMap<&str, ScanContext<'_>>,
    config: &BenchmarkConfig,
) -> SplitOutput {
    // Every path's phrasings come from their own streams: the order of the work is free.
    let described = par_map(planned, |p| describe_path(p, contexts, config));
    let mut entries = Vec::with_capacity(planned.len());
    let mut memory_ids = Vec::new();
    let (mut hops, mut lengths, mut word_counts) = (Vec::new(), Vec::new(), Vec::new());
    let mut scans = BTreeSet::new();
    for out in described.into_iter().flatten() {
        scans.insert(out.entry.scan.clone());
        memory_ids.extend(
            out.memory
                .iter()
                .map(|k| format!("{}_{k}", out.entry.path_id)),
        );
        word_counts.extend(out.words);
        hops.push(out.hops);
        lengths.push(out.length);
        entries.push(out.entry);
    }
    let mean = |v: &[f64]| {
        if v.is_empty() {
            0.0
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let instructions = word_counts.len();
    let stats = SplitStats {
        split: split.name().to_string(),
        scans: scans.len(),
        paths: entries.len(),
        r2r_paths: planned
            .iter()
            .filter(|p| p.origin == PathOrigin::R2r)
            .count(),
        counting_paths: planned
            .iter()
            .filter(|p| p.origin == PathOrigin::Counting)
            .count(),
        instructions,
        memory_instructions: memory_ids.len(),
        memory_share: if instructions == 0 {
            0.0
        } else {
            memory_ids.len() as f64 / instructions as f64
        },
        hops_mean: mean(&hops.iter().map(|h| *h as f64).collect::<Vec<_>>()),
        hops_min: hops.iter().copied().min().unwrap_or(0),
        hops_max: hops.iter().copied().max().unwrap_or(0),
        length_mean: mean(&lengths),
        length_min: lengths
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min)
            .min(f64::MAX),
        length_max: lengths.iter().copied().fold(0.0, f64::max),
        words_mean: mean(&word_counts.iter().map(|w| *w as f64).collect::<Vec<_>>()),
    };
    SplitOutput {
        split,
        entries,
        stats,
        memory_ids,
    }
}

/// Renders every viewpoint of every scan (in parallel) into one f16 feature store, in scan order.
pub(super) fn write_features(
    path: &Path,
    contexts: &[ScanContext<'_>],
    config: &BenchmarkConfig,
    params: RenderParams,
) -> Result<usize> {
    let embeddings = ConceptEmbeddings::new(config.seed, config.dim);
    let mut writer = FeatureStoreWriter::create(path, config.dim, StorePrecision::F16)?;
    let workers = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .min(contexts.len().max(1));
    let next = AtomicUsize::new(0);
    let panorama = VIEWS * config.dim;
    let mut written = 0;
    std::thread::scope(|s| -> Result<()> {
        let (tx, rx) = mpsc::sync_channel::<(usize, Vec<f32>)>(workers);
        for _ in 0..workers {
            let tx = tx.clone();
            let (next, embeddings) = (&next, &embeddings);
            s.spawn(move || loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(ctx) = contexts.get(i) else { break };
                let renderer =
                    SceneRenderer::new(ctx.graph, ctx.layout, embeddings, params, config.seed);
                let mut buf = vec![0f32; ctx.graph.len() * panorama];
                for (v, out) in buf.chunks_exact_mut(panorama).enumerate() {
                    renderer.render(v, out);
                }
                if tx.send((i, buf)).is_err() {
                    break;
                }
            });
        }
        drop(tx);
        let mut pending: BTreeMap<usize, Vec<f32>> = BTreeMap::new();
        let mut want = 0;
        for (i, buf) in rx {
            pending.insert(i, buf);
            while let Some(buf) = pending.remove(&want) {
                let ctx = &contexts[want];
                for (v, row) in buf.chunks_exact(panorama).enumerate() {
                    writer.add(ctx.scan, &ctx.graph.viewpoint(v).id, row)?;
                    written += 1;
                }
                want += 1;
            }
        }
        Ok(())
    })?;
    writer.finish()?;
    Ok(written)
}

pub(super) fn io_err(path: &Path) -> impl Fn(std::io::Error) -> EnvError + '_ {
    move |e| EnvError::io(path, e)
}

/// The graphs, layouts and real R2R paths a world is planned on.
pub(super) struct Sources {
    conn: Connectivity,
    scan_ids: Vec<String>,
    layouts: Vec<SceneLayout>,
    train_src: Vec<SourcePath>,
    val_src: Vec<SourcePath>,
    train_scans: BTreeSet<String>,
    val_scans: BTreeSet<String>,
}

impl Sources {
    pub(super) fn load(config: &BenchmarkConfig) -> Result<Self> {
        config.validate()?;
        let conn = if config.scans.is_empty() {
            Connectivity::load_bundled()?
        } else {
            let scans: Vec<&str> = config.scans.iter().map(String::as_str).collect();
            Connectivity::load_scans(&bundled_connectivity_dir(), &scans)?
        };
        let r2r = bundled_r2r_dir();
        let (train_src, train_scans) = read_source(&r2r.join("R2R_train.json"), &conn)?;
        let (val_src, val_scans) = read_source(&r2r.join("R2R_val_seen.json"), &conn)?;
        let mut scan_ids: Vec<String> = conn.scans().map(String::from).collect();
        scan_ids.sort_unstable();
        let graphs: Vec<_> = scan_ids
            .iter()
            .map(|s| conn.get(s))
            .collect::<Result<Vec<_>>>()?;
        let layouts: Vec<SceneLayout> = par_map(&graphs, |g| SceneLayout::build(g, config.seed));
        Ok(Sources {
            conn,
            scan_ids,
            layouts,
            train_src,
            val_src,
            train_scans,
            val_scans,
        })
    }

    /// The scans of R2R's training split (which `val_seen` shares) among `contexts`.
    pub(super) fn seen<'c>(&self, contexts: &[ScanContext<'c>]) -> Vec<ScanContext<'c>> {
        contexts
            .iter()
            .filter(|c| self.train_scans.contains(c.scan))
            .map(copy_context)
            .collect()
    }

    /// Every scan with its graph and layout, in scan order.
    pub(super) fn contexts(&self) -> Result<Vec<ScanContext<'_>>> {
        self.scan_ids
            .iter()
            .zip(&self.layouts)
            .map(|(scan, layout)| {
                Ok(ScanContext {
                    scan,
                    graph: self.conn.get(scan)?,
                    layout,
                })
            })
            .collect()
    }
}

pub(super) fn copy_context<'a>(c: &ScanContext<'a>) -> ScanContext<'a> {
    ScanContext {
        scan: c.scan,
        graph: c.graph,
        layout: c.layout,
    }
}

/// The pairs a split's plan holds: (scan, start, goal).
pub(super) type PairSet = HashSet<(String, usize, usize)>;

/// The planned paths of each split, in order.
pub(super) type Plans = Vec<(Split, Vec<PlannedPath>)>;

/// Plans the three standard splits, in their fixed order and with their own random streams,
/// and returns them with every start-goal pair they hold.
pub(super) fn plan_standard(
    config: &BenchmarkConfig,
    src: &Sources,
    contexts: &[ScanContext<'_>],
) -> Result<(Plans, PairSet)> {
    let seen = src.seen(contexts);
    let unseen: Vec<ScanContext<'_>> = contexts
        .iter()
        .filter(|c| !src.train_scans.contains(c.scan) && !src.val_scans.contains(c.scan))
        .map(copy_context)
        .collect();
    if seen.is_empty() || unseen.is_empty() {
        return Err(EnvError::Invalid(format!(
            "benchmark config '{}': needs at least one R2R training scan and one scan in neither \
             R2R_train nor R2R_val_seen (got {} and {})",
            config.name,
            seen.len(),
            unseen.len()
        )));
    }
    let mut exclude = HashSet::new();
    let sizes = |paths| config.plan_sizes(paths);
    let plans = vec![
        (
            Split::Train,
            plan_split(
                Split::Train,
                &seen,
                &src.train_src,
                sizes(config.train_paths),
                &mut exclude,
                config.seed,
            ),
        ),
        (
            Split::ValSeen,
            plan_split(
                Split::ValSeen,
                &seen,
                &src.val_src,
                sizes(config.val_seen_paths),
                &mut exclude,
                config.seed,
            ),
        ),
        (
            Split::ValUnseen,
            plan_split(
                Split::ValUnseen,
                &unseen,
                &[],
                sizes(config.val_unseen_paths),
                &mut exclude,
                config.seed,
            ),
        ),
    ];
    Ok((plans, exclude))
}

/// Plans and phrases every split: the three standard ones first ([`plan_standard`]), then the
/// augmented training paths (`config.aug_paths`, training scans only, no start-goal pair of a
/// standard split), so that the standard splits do not depend on whether or how many
/// augmented paths there are.
fn plan_outputs(
    config: &BenchmarkConfig,
    src: &Sources,
    contexts: &[ScanContext<'_>],
) -> Result<Vec<SplitOutput>> {
    let (mut plans, mut exclude) = plan_standard(config, src, contexts)?;
    if config.aug_paths > 0 {
        // `exclude` now holds every standard start-goal pair.
        plans.push((
            Split::TrainAug,
            plan_split(
                Split::TrainAug,
                &src.seen(contexts),
                &[],
                config.plan_sizes(config.aug_paths),
                &mut exclude,
                config.seed,
            ),
        ));
    }
    let by_scan: BTreeMap<&str, ScanContext<'_>> =
        contexts.iter().map(|c| (c.scan, copy_context(c))).collect();
    Ok(plans
        .iter()
        .map(|(split, planned)| write_split(*split, planned, &by_scan, config))
        .collect())
}

/// Writes only the R2R files of `config`'s world (the three standard splits and, when
/// `config.aug_paths > 0`, `R2R_train_aug.json`) into `dir`, without features or summary, and
/// returns their statistics: what a check of the episode files needs, in a fraction of the
/// time of [`generate`] (no rendering).
pub fn write_episodes(config: &BenchmarkConfig, dir: &Path) -> Result<Vec<SplitStats>> {
    let src = Sources::load(config)?;
    let contexts = src.contexts()?;
    let outputs = plan_outputs(config, &src, &contexts)?;
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    for o in &outputs {
        write_r2r(&split_file(dir, o.split), &o.entries)?;
    }
    Ok(outputs.into_iter().map(|o| o.stats).collect())
}

/// What [`write_recapture`] wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Recapture {
    /// The training scans rendered, in store order.
    pub scans: Vec<String>,
    /// Viewpoints written.
    pub viewpoints: usize,
}

/// Renders the training scans of `config`'s world (the scans of R2R's training split, which
/// `val_seen` shares; never an unseen one) through draw `capture` (> 0) of the sensor noise
/// into a feature store at `out`: the same houses, objects and decor as the world's own
/// `features.f16.store`, photographed again. Training on several captures keeps a model from
/// recognising a view by its particular noise; evaluation stays on the world's own features.
pub fn write_recapture(config: &BenchmarkConfig, capture: u32, out: &Path) -> Result<Recapture> {
    if capture == 0 {
        return Err(EnvError::Invalid(
            "capture: expected a draw > 0 (0 is the world's own features.f16.store)".into(),
        ));
    }
    let src = Sources::load(config)?;
    let contexts: Vec<ScanContext<'_>> = src
        .contexts()?
        .iter()
        .filter(|c| src.train_scans.contains(c.scan))
        .map(copy_context)
        .collect();
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(io_err(parent))?;
    }
    let params = RenderParams {
        capture,
        ..config.render_params()
    };
    let viewpoints = write_features(out, &contexts, config, params)?;
    Ok(Recapture {
        scans: contexts.iter().map(|c| c.scan.to_string()).collect(),
        viewpoints,
    })
}

/// Generates the world of `config` into `out` (replacing what is there) and returns its summary.
///
/// The files are first written to a sibling temporary folder which then replaces `out`, so a
/// reader never sees a half-written world.
pub fn generate(config: &BenchmarkConfig, out: &Path) -> Result<BenchmarkSummary> {
    let started = Instant::now();
    let src = Sources::load(config)?;
    let contexts = src.contexts()?;
    let outputs = plan_outputs(config, &src, &contexts)?;
    let layouts = &src.layouts;

    // write into a temporary sibling, then swap it in
    let parent = out
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."));
    std::fs::create_dir_all(&parent).map_err(io_err(&parent))?;
    let leaf = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| config.name.clone());
    let tmp = parent.join(format!(".{leaf}.tmp-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;

    for o in &outputs {
        write_r2r(&split_file(&tmp, o.split), &o.entries)?;
    }
    let viewpoints = write_features(
        &tmp.join(FEATURES_FILE),
        &contexts,
        config,
        config.render_params(),
    )?;

    // The vocabulary of the standard splits (what the statistics quote); the augmented file
    // uses the same grammar, and the words it adds are listed apart.
    let vocab_of = |keep: &dyn Fn(Split) -> bool| -> BTreeSet<String> {
        outputs
            .iter()
            .filter(|o| keep(o.split))
            .flat_map(|o| o.entries.iter())
            .flat_map(|e| e.instructions.iter())
            .flat_map(|t| words(t).collect::<Vec<_>>())
            .collect()
    };
    let vocabulary = vocab_of(&|s| s != Split::TrainAug);
    let aug_new_words: Vec<String> = vocab_of(&|s| s == Split::TrainAug)
        .difference(&vocabulary)
        .cloned()
        .collect();
    let summary = BenchmarkSummary {
        version: GENERATOR_VERSION,
        config: config.clone(),
        scans: contexts.len(),
        viewpoints,
        rooms: layouts.iter().map(|l| l.rooms.len()).sum(),
        objects: layouts.iter().map(|l| l.objects.len()).sum(),
        doors: layouts.iter().map(|l| l.doors.len()).sum(),
        splits: outputs.iter().map(|o| o.stats.clone()).collect(),
        vocabulary_size: vocabulary.len(),
        vocabulary: vocabulary.into_iter().collect(),
        aug_new_words,
        memory_instr_ids: outputs
            .iter()
            .map(|o| (o.split.name().to_string(), o.memory_ids.clone()))
            .collect(),
        generation_seconds: started.elapsed().as_secs_f64(),
    };
    let summary_path = tmp.join(SUMMARY_FILE);
    let json = serde_json::to_string_pretty(&summary).map_err(|source| EnvError::Json {
        what: summary_path.display().to_string(),
        source,
    })?;
    std::fs::write(&summary_path, json).map_err(io_err(&summary_path))?;

    if out.exists() {
        std::fs::remove_dir_all(out).map_err(io_err(out))?;
    }
    std::fs::rename(&tmp, out).map_err(io_err(out))?;
    Ok(summary)
}
