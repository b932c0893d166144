//! Replays the committed corpus of the loaders fuzz target (`fuzz/corpus/loaders`) and its
//! regression inputs (`fuzz/regressions/loaders`) through the target's body
//! (`vln_env::fuzzing::loaders`), on stable.

use std::path::{Path, PathBuf};

#[test]
fn the_loaders_corpus_passes() {
    let fuzz = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz");
    let mut ran = 0;
    for dir in ["corpus", "regressions"] {
        let Ok(entries) = std::fs::read_dir(fuzz.join(dir).join("loaders")) else {
            continue;
        };
        let mut files: Vec<PathBuf> = entries.filter_map(|e| Some(e.ok()?.path())).collect();
        files.sort();
        for file in files {
            let data = std::fs::read(&file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
            vln_env::fuzzing::loaders(&data);
            ran += 1;
        }
    }
    assert!(ran >= 10, "only {ran} inputs in fuzz/corpus/loaders");
}
