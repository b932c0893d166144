//! Replays the committed corpus of the tokenizer fuzz target (`fuzz/corpus/tokenizer`) and
//! its regression inputs (`fuzz/regressions/tokenizer`) through the target's body
//! (`vln_model::fuzzing::tokenizer`), on stable.

use std::path::{Path, PathBuf};

#[test]
fn the_tokenizer_corpus_passes() {
    let fuzz = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz");
    let mut ran = 0;
    for dir in ["corpus", "regressions"] {
        let Ok(entries) = std::fs::read_dir(fuzz.join(dir).join("tokenizer")) else {
            continue;
        };
        let mut files: Vec<PathBuf> = entries.filter_map(|e| Some(e.ok()?.path())).collect();
        files.sort();
        for file in files {
            let data = std::fs::read(&file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
            vln_model::fuzzing::tokenizer(&data);
            ran += 1;
        }
    }
    assert!(ran >= 10, "only {ran} inputs in fuzz/corpus/tokenizer");
}
