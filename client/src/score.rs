//! `vln-client score`: offline R2R evaluation of a submission file.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use vln_env::{data, load_r2r, read_submission, score_submission, Connectivity, Summary};

/// Arguments of `vln-client score`.
#[derive(Debug, Args)]
pub struct ScoreArgs {
    /// R2R episode file (`.json` or `.json.gz`) whose episodes are scored.
    #[arg(long, env = "VLN_EPISODES")]
    pub episodes: PathBuf,

    /// Folder of `<scan>_connectivity.json[.gz]` graphs [default: the repository's bundled graphs].
    #[arg(long, env = "VLN_CONNECTIVITY")]
    pub connectivity: Option<PathBuf>,

    /// Submission: `[{"instr_id": .., "trajectory": [[viewpoint, heading, elevation], ..]}]`.
    #[arg(long, env = "VLN_TRAJECTORIES")]
    pub trajectories: PathBuf,

    /// Print one JSON object (tl, ne, osr, sr, spl, ndtw, sdtw, episodes) instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Loads the episodes, graphs and submission, scores them and prints the summary.
pub fn run(args: &ScoreArgs) -> anyhow::Result<()> {
    let summary = score(args)?;
    let mut out = std::io::stdout().lock();
    if args.json {
        writeln!(out, "{}", serde_json::to_string(&summary)?)?;
    } else {
        write!(out, "{}", format_table(&summary))?;
    }
    Ok(())
}

/// The summary of scoring `args.trajectories` against `args.episodes`.
pub fn score(args: &ScoreArgs) -> anyhow::Result<Summary> {
    let dir = args
        .connectivity
        .clone()
        .unwrap_or_else(data::bundled_connectivity_dir);
    let conn = Connectivity::load_dir(&dir)
        .with_context(|| format!("loading connectivity graphs from {}", dir.display()))?;
    let episodes = load_r2r(&args.episodes, &conn)
        .with_context(|| format!("loading episodes from {}", args.episodes.display()))?;
    let subs = read_submission(&args.trajectories)
        .with_context(|| format!("reading trajectories from {}", args.trajectories.display()))?;
    let (summary, _) = score_submission(&episodes, &conn, &subs).with_context(|| {
        format!(
            "scoring {} against {}",
            args.trajectories.display(),
            args.episodes.display()
        )
    })?;
    Ok(summary)
}

/// The human-readable form: one metric a line.
pub fn format_table(s: &Summary) -> String {
    format!(
        "episodes  {}\n\
         TL        {:.2} m\n\
         NE        {:.2} m\n\
         OSR       {:.4}\n\
         SR        {:.4}\n\
         SPL       {:.4}\n\
         nDTW      {:.4}\n\
         SDTW      {:.4}\n",
        s.episodes, s.tl, s.ne, s.osr, s.sr, s.spl, s.ndtw, s.sdtw
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use vln_env::submission::ground_truth_submission;
    use vln_env::write_submission;

    #[test]
    fn scores_ground_truth_of_val_seen_from_files() {
        let conn = Connectivity::load_bundled().unwrap();
        let episodes = data::bundled_r2r_dir().join("R2R_val_seen.json");
        let eps = load_r2r(&episodes, &conn).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let trajectories = dir.path().join("gt.json");
        write_submission(&trajectories, &ground_truth_submission(&eps)).unwrap();
        let args = ScoreArgs {
            episodes,
            connectivity: None,
            trajectories,
            json: true,
        };
        let s = score(&args).unwrap();
        assert_eq!((s.episodes, s.sr, s.ne), (1_021, 1.0, 0.0));
        let json: serde_json::Value = serde_json::to_value(s).unwrap();
        for key in ["tl", "ne", "osr", "sr", "spl", "ndtw", "sdtw", "episodes"] {
            assert!(json.get(key).is_some(), "{key}");
        }
        assert!(format_table(&s).contains("SPL       1.0000"));
    }

    #[test]
    fn missing_trajectories_are_reported() {
        let episodes = data::bundled_r2r_dir().join("R2R_val_seen.json");
        let dir = tempfile::tempdir().unwrap();
        let trajectories = dir.path().join("empty.json");
        std::fs::write(&trajectories, "[]").unwrap();
        let args = ScoreArgs {
            episodes,
            connectivity: None,
            trajectories,
            json: false,
        };
        let e = format!("{:#}", score(&args).unwrap_err());
        assert!(
            e.contains("1021 of 1021 episodes have no trajectory"),
            "{e}"
        );
    }
}
