//! The real R2R data path end to end, with geometry-only features: every instruction of
//! R2R_train and R2R_val_seen tokenizes with the BERT uncased WordPiece vocabulary, and every
//! path is walked step by step through candidates and a feature source.

use std::borrow::Cow;
use std::collections::{HashMap, HashSet};

use vln_env::data::bundled_r2r_dir;
use vln_env::{
    candidates, load_r2r, read_maybe_gz, view_heading, Connectivity, EnvError, FeatureSource, VIEWS,
};

/// BERT uncased basic tokenization plus greedy longest-match-first WordPiece (as in BERT's
/// `tokenization.py`), enough to check that instructions map onto the vocabulary.
struct WordPiece {
    vocab: HashMap<String, u32>,
}

impl WordPiece {
    fn load() -> Self {
        let text = read_maybe_gz(&bundled_r2r_dir().join("bert-base-uncased-vocab.txt")).unwrap();
        let vocab = text
            .lines()
            .enumerate()
            .map(|(i, w)| (w.to_string(), i as u32))
            .collect();
        WordPiece { vocab }
    }

    fn basic(text: &str) -> Vec<String> {
        let mut words = Vec::new();
        let mut cur = String::new();
        for ch in text.chars().flat_map(char::to_lowercase) {
            if ch.is_whitespace() || ch.is_control() {
                if !cur.is_empty() {
                    words.push(std::mem::take(&mut cur));
                }
            } else if ch.is_ascii_punctuation() || (!ch.is_alphanumeric() && !ch.is_ascii()) {
                if !cur.is_empty() {
                    words.push(std::mem::take(&mut cur));
                }
                words.push(ch.to_string());
            } else {
                cur.push(ch);
            }
        }
        if !cur.is_empty() {
            words.push(cur);
        }
        words
    }

    fn encode(&self, text: &str) -> Vec<u32> {
        let unk = self.vocab["[UNK]"];
        let mut ids = vec![self.vocab["[CLS]"]];
        for word in Self::basic(text) {
            let chars: Vec<char> = word.chars().collect();
            let mut pieces = Vec::new();
            let mut start = 0;
            let mut ok = true;
            while start < chars.len() {
                let mut end = chars.len();
                let mut found = None;
                while end > start {
                    let mut piece: String = chars[start..end].iter().collect();
                    if start > 0 {
                        piece.insert_str(0, "##");
                    }
                    if let Some(&id) = self.vocab.get(&piece) {
                        found = Some(id);
                        break;
                    }
                    end -= 1;
                }
                match found {
                    Some(id) => {
                        pieces.push(id);
                        start = end;
                    }
                    None => {
                        ok = false;
                        break;
                    }
                }
            }
            if ok {
                ids.extend(pieces);
            } else {
                ids.push(unk);
            }
        }
        ids.push(self.vocab["[SEP]"]);
        ids
    }
}

/// A deterministic geometry-only source: view `v` of viewpoint `p` holds `dim` values derived
/// from a hash of (scan, viewpoint) and `v`, so a lookup can be checked independently.
struct HashFeatures {
    dim: usize,
}

fn fnv(s: &str, seed: u64) -> u64 {
    s.bytes().fold(seed ^ 0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

fn expected_value(scan: &str, viewpoint: &str, view: usize, k: usize) -> f32 {
    let h = fnv(viewpoint, fnv(scan, 0));
    ((h.rotate_left((view * 7 + k) as u32 % 64) % 1000) as f32) / 1000.0
}

impl FeatureSource for HashFeatures {
    fn dim(&self) -> usize {
        self.dim
    }
    fn view_features(&self, scan: &str, viewpoint: &str) -> vln_env::Result<Cow<'_, [f32]>> {
        if viewpoint.len() != 32 {
            return Err(EnvError::Features(format!("no features for '{viewpoint}'")));
        }
        let mut out = Vec::with_capacity(VIEWS * self.dim);
        for v in 0..VIEWS {
            for k in 0..self.dim {
                out.push(expected_value(scan, viewpoint, v, k));
            }
        }
        Ok(Cow::Owned(out))
    }
}

#[test]
fn real_r2r_train_and_val_seen_go_through_the_pipeline() {
    let conn = Connectivity::load_bundled().unwrap();
    let wp = WordPiece::load();
    let features = HashFeatures { dim: 8 };
    let dir = bundled_r2r_dir();
    for (file, expected) in [("R2R_train.json", 14_039), ("R2R_val_seen.json", 1_021)] {
        let eps = load_r2r(&dir.join(file), &conn).unwrap();
        assert_eq!(eps.len(), expected);

        let (mut tokens, mut unknown, mut longest) = (0usize, 0usize, 0usize);
        let unk = wp.vocab["[UNK]"];
        for e in &eps {
            let ids = wp.encode(&e.instruction);
            assert!(ids.len() > 3, "{}: empty instruction", e.instr_id);
            tokens += ids.len();
            unknown += ids.iter().filter(|&&i| i == unk).count();
            longest = longest.max(ids.len());
        }
        // real R2R text is ordinary English: almost nothing falls outside the vocabulary
        assert!(
            unknown * 1000 < tokens,
            "{file}: {unknown} [UNK] of {tokens} tokens"
        );
        assert!(
            longest < 300,
            "{file}: longest instruction {longest} tokens"
        );

        let mut walked = HashSet::new();
        let mut steps = 0usize;
        for e in &eps {
            if !walked.insert(e.path_id) {
                continue; // one walk per path; its instructions share it
            }
            let g = conn.get(&e.scan).unwrap();
            let path = e.path_indices(g).unwrap();
            let mut heading = e.heading;
            for w in path.windows(2) {
                let cands = candidates(g, w[0], heading);
                let next = cands
                    .iter()
                    .find(|c| c.viewpoint == w[1])
                    .expect("the next viewpoint is a candidate");
                let here = &g.viewpoint(w[0]).id;
                let pano = features.view_features(&e.scan, here).unwrap();
                assert_eq!(pano.len(), VIEWS * features.dim());
                let row = &pano[next.view_index * features.dim()..][..features.dim()];
                for (k, &x) in row.iter().enumerate() {
                    assert_eq!(x, expected_value(&e.scan, here, next.view_index, k));
                }
                // the chosen view looks within 15 degrees (plus rounding) of the candidate
                let abs = heading + next.heading;
                let off = vln_env::normalize_angle(abs - view_heading(next.view_index));
                assert!(
                    off.abs() <= 15f64.to_radians() + 1e-9,
                    "{}: {off}",
                    e.instr_id
                );
                heading = abs;
                steps += 1;
            }
            // the final viewpoint has features too (the agent's STOP observation)
            let last = &g.viewpoint(*path.last().unwrap()).id;
            features.view_features(&e.scan, last).unwrap();
        }
        assert!(
            steps >= 4 * walked.len(),
            "{file}: {steps} steps over {} paths",
            walked.len()
        );
    }
}
