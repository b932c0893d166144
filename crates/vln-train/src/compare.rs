//! Paired comparison of two agents on the same episodes: the mean of the per-episode
//! differences and its standard error. Two runs evaluated on one split share every episode,
//! so the paired error of a difference is smaller than the two per-run errors combined
//! whenever the agents tend to succeed and fail on the same episodes.

use serde::Serialize;
use vln_env::{EpisodeScore, Summary};

use crate::error::{Result, TrainError};
use crate::eval::Evaluation;

/// Two evaluations of one split, episode by episode.
#[derive(Clone, Debug, Serialize)]
pub struct PairedComparison {
    /// The split.
    pub split: String,
    /// Episodes compared (all of the split's, in both).
    pub episodes: usize,
    /// The first agent's means.
    pub a: Summary,
    /// The second agent's means.
    pub b: Summary,
    /// Mean of the per-episode differences `a - b` (equal to `a - b` of the means).
    pub difference: Summary,
    /// Standard error of `difference` from the per-episode differences (sample standard
    /// deviation over sqrt(n)).
    pub paired_standard_error: Summary,
    /// The unpaired error of the same difference, `sqrt(se_a^2 + se_b^2)`, for comparison.
    pub unpaired_standard_error: Summary,
    /// Episodes only `a` succeeded on.
    pub success_only_a: usize,
    /// Episodes only `b` succeeded on.
    pub success_only_b: usize,
}

/// Pairs `a` and `b` episode by episode. Both must have scored the same episodes in the same
/// order (the same split and `--limit`): anything else is an error naming the first mismatch.
pub fn paired(a: &Evaluation, b: &Evaluation) -> Result<PairedComparison> {
    if a.split != b.split || a.scores.len() != b.scores.len() {
        return Err(TrainError::Data(format!(
            "paired comparison: {} episodes of {} against {} of {}; expected the same split and limit",
            a.scores.len(),
            a.split,
            b.scores.len(),
            b.split
        )));
    }
    let mut diffs = Vec::with_capacity(a.scores.len());
    let (mut only_a, mut only_b) = (0, 0);
    for (i, ((ida, sa), (idb, sb))) in a.scores.iter().zip(&b.scores).enumerate() {
        if ida != idb {
            return Err(TrainError::Data(format!(
                "paired comparison: episode {i} is {ida} in one evaluation and {idb} in the other"
            )));
        }
        only_a += usize::from(sa.sr > sb.sr);
        only_b += usize::from(sb.sr > sa.sr);
        diffs.push(sa.minus(sb));
    }
    let a_scores: Vec<EpisodeScore> = a.scores.iter().map(|(_, s)| *s).collect();
    let b_scores: Vec<EpisodeScore> = b.scores.iter().map(|(_, s)| *s).collect();
    let (sea, seb) = (
        Summary::standard_errors(&a_scores),
        Summary::standard_errors(&b_scores),
    );
    let unpaired = Summary::combine(&sea, &seb, |x, y| x.hypot(y));
    Ok(PairedComparison {
        split: a.split.clone(),
        episodes: diffs.len(),
        a: Summary::from_scores(&a_scores),
        b: Summary::from_scores(&b_scores),
        difference: Summary::from_scores(&diffs),
        paired_standard_error: Summary::standard_errors(&diffs),
        unpaired_standard_error: unpaired,
        success_only_a: only_a,
        success_only_b: only_b,
    })
}

/// Reads one metric of a summary.
type Metric = fn(&Summary) -> f64;

/// The comparison as text: one line per metric.
pub fn format_comparison(c: &PairedComparison, name_a: &str, name_b: &str) -> String {
    let mut out = format!(
        "{}, {} paired episodes: A = {name_a}, B = {name_b}\n{:<5} {:>8} {:>8} {:>8} {:>10} {:>12}\n",
        c.split, c.episodes, "", "A", "B", "A - B", "paired SE", "unpaired SE"
    );
    let rows: [(&str, Metric); 5] = [
        ("TL", |s| s.tl),
        ("NE", |s| s.ne),
        ("OSR", |s| s.osr),
        ("SR", |s| s.sr),
        ("SPL", |s| s.spl),
    ];
    for (name, f) in rows {
        out.push_str(&format!(
            "{name:<5} {:>8.3} {:>8.3} {:>+8.3} {:>10.3} {:>12.3}\n",
            f(&c.a),
            f(&c.b),
            f(&c.difference),
            f(&c.paired_standard_error),
            f(&c.unpaired_standard_error)
        ));
    }
    out.push_str(&format!(
        "success on A only: {}, on B only: {}\n",
        c.success_only_a, c.success_only_b
    ));
    out
}
