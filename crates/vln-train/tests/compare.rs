//! Paired comparison of two evaluations against hand-worked means and errors.

use vln_env::{EpisodeScore, Summary};
use vln_train::compare::{format_comparison, paired};
use vln_train::eval::Evaluation;

fn score(sr: f64, spl: f64) -> EpisodeScore {
    EpisodeScore {
        tl: 10.0 + spl,
        ne: if sr > 0.0 { 1.0 } else { 6.0 },
        osr: sr,
        sr,
        spl,
        ndtw: 0.5,
        sdtw: 0.5 * sr,
    }
}

fn evaluation(split: &str, ids: &[&str], srs: &[f64]) -> Evaluation {
    let scores: Vec<(String, EpisodeScore)> = ids
        .iter()
        .zip(srs)
        .map(|(id, &sr)| (id.to_string(), score(sr, 0.8 * sr)))
        .collect();
    let all: Vec<EpisodeScore> = scores.iter().map(|(_, s)| *s).collect();
    Evaluation {
        split: split.into(),
        summary: Summary::from_scores(&all),
        standard_error: Summary::standard_errors(&all),
        memory: None,
        memory_standard_error: None,
        scores,
        trajectories: Vec::new(),
    }
}

const IDS: [&str; 6] = ["e_0", "e_1", "e_2", "e_3", "e_4", "e_5"];

#[test]
fn shared_successes_make_the_paired_error_smaller_than_the_unpaired_one() {
    // Same SR (4/6); they differ on two episodes only.
    let a = evaluation("val_unseen", &IDS, &[1.0, 1.0, 1.0, 1.0, 0.0, 0.0]);
    let b = evaluation("val_unseen", &IDS, &[1.0, 1.0, 1.0, 0.0, 1.0, 0.0]);
    let c = paired(&a, &b).unwrap();
    assert_eq!(c.episodes, 6);
    assert!(c.difference.sr.abs() < 1e-12);
    // Differences [0, 0, 0, 1, -1, 0]: sample variance 2/5, error sqrt(0.4 / 6).
    assert!((c.paired_standard_error.sr - (0.4f64 / 6.0).sqrt()).abs() < 1e-12);
    // Each run: variance (4 (1/3)^2 + 2 (2/3)^2) / 5 = 4/15; unpaired sqrt(2 * 4/15 / 6).
    let unpaired = (2.0 * 4.0 / 15.0 / 6.0f64).sqrt();
    assert!((c.unpaired_standard_error.sr - unpaired).abs() < 1e-12);
    assert!(c.paired_standard_error.sr < c.unpaired_standard_error.sr);
    assert_eq!((c.success_only_a, c.success_only_b), (1, 1));
}

#[test]
fn a_mean_difference_and_its_error_by_hand() {
    let a = evaluation("val_unseen", &IDS, &[1.0, 1.0, 1.0, 1.0, 0.0, 0.0]);
    let b = evaluation("val_unseen", &IDS, &[0.0, 1.0, 1.0, 0.0, 1.0, 0.0]);
    let c = paired(&a, &b).unwrap();
    // Differences [1, 0, 0, 1, -1, 0]: mean 1/6; squared deviations sum 102/36, over 5.
    assert!((c.difference.sr - 1.0 / 6.0).abs() < 1e-12);
    let se = (102.0f64 / 36.0 / 5.0 / 6.0).sqrt();
    assert!((c.paired_standard_error.sr - se).abs() < 1e-12);
    // SPL = 0.8 SR here, so its difference and error scale by 0.8; the means are the runs'.
    assert!((c.difference.spl - 0.8 / 6.0).abs() < 1e-12);
    assert!((c.paired_standard_error.spl - 0.8 * se).abs() < 1e-12);
    assert!((c.a.sr - 4.0 / 6.0).abs() < 1e-12 && (c.b.sr - 3.0 / 6.0).abs() < 1e-12);
    assert_eq!((c.success_only_a, c.success_only_b), (2, 1));
    let text = format_comparison(&c, "runs/a", "runs/b");
    assert!(
        text.contains("6 paired episodes: A = runs/a, B = runs/b"),
        "{text}"
    );
    assert!(text.contains("+0.167"), "{text}");
    assert!(text.contains("on A only: 2, on B only: 1"), "{text}");
}

#[test]
fn different_episodes_are_refused() {
    let a = evaluation("val_unseen", &IDS, &[1.0; 6]);
    let mut ids = IDS;
    ids[3] = "other";
    let b = evaluation("val_unseen", &ids, &[1.0; 6]);
    let e = paired(&a, &b).unwrap_err().to_string();
    assert!(
        e.contains("episode 3 is e_3 in one evaluation and other"),
        "{e}"
    );
    let short = evaluation("val_unseen", &IDS[..5], &[1.0; 5]);
    let e = paired(&a, &short).unwrap_err().to_string();
    assert!(e.contains("6 episodes of val_unseen against 5"), "{e}");
    let seen = evaluation("val_seen", &IDS, &[1.0; 6]);
    assert!(paired(&a, &seen).is_err());
}
