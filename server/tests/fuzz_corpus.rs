//! Replays the committed fuzz corpora of the server's targets (`fuzz/corpus/request_path`,
//! `fuzz/corpus/record_codec`) and their regression inputs (`fuzz/regressions/...`) through
//! the targets' bodies (`vln_server::fuzzing`), on stable: every input the fuzzer kept must
//! still pass. `VLN_FUZZ_WRITE_SEEDS=1 cargo test --release -p vln-server --test fuzz_corpus
//! -- --ignored` writes the seed inputs the corpora started from.

use std::path::{Path, PathBuf};

use vln_server::fuzzing;
use vln_server::record::SessionRecord;

fn fuzz_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz")
}

/// Runs `body` on every file of the target's corpus and regressions; returns how many ran.
fn replay(target: &str, body: fn(&[u8])) -> usize {
    let mut ran = 0;
    for dir in ["corpus", "regressions"] {
        let dir = fuzz_dir().join(dir).join(target);
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        let mut files: Vec<PathBuf> = entries.filter_map(|e| Some(e.ok()?.path())).collect();
        files.sort();
        for file in files {
            let data = std::fs::read(&file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
            body(&data);
            ran += 1;
        }
    }
    ran
}

#[test]
fn the_request_path_corpus_passes() {
    let ran = replay("request_path", fuzzing::request_path);
    assert!(ran >= 10, "only {ran} inputs in fuzz/corpus/request_path");
}

#[test]
fn the_record_codec_corpus_passes() {
    let ran = replay("record_codec", fuzzing::record_codec);
    assert!(ran >= 10, "only {ran} inputs in fuzz/corpus/record_codec");
}

#[test]
fn the_seed_inputs_pass() {
    for (name, data) in fuzzing::seed_inputs() {
        eprintln!("seed {name}");
        fuzzing::request_path(&data);
    }
}

#[test]
#[ignore = "writes the seed inputs into fuzz/corpus (VLN_FUZZ_WRITE_SEEDS=1)"]
fn write_seed_inputs() {
    if std::env::var_os("VLN_FUZZ_WRITE_SEEDS").is_none() {
        return;
    }
    let write = |target: &str, name: &str, data: &[u8]| {
        let dir = fuzz_dir().join("corpus").join(target);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(format!("seed-{name}")), data).unwrap();
    };
    for (name, data) in fuzzing::seed_inputs() {
        write("request_path", &name, &data);
    }
    let record = fuzzing::sample_record();
    write("record_codec", "v3", &record.encode());
    write(
        "record_codec",
        "v3-empty",
        &SessionRecord::default().encode(),
    );
    let mut v2 = b"VLNS\x02".to_vec();
    v2.extend_from_slice(&[4, 0, b'a', b'b', b'1', b'2', 1, 0, b'e']);
    v2.extend_from_slice(&[3, 0, 0, 0]);
    v2.extend_from_slice(&7u64.to_le_bytes());
    v2.extend_from_slice(&[1, 0, 0, 0, 101, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0x80, 0x3f]);
    v2.extend_from_slice(&[2, 0, 0, 0, 8, 3]);
    write("record_codec", "v2", &v2);
    let mut v1 = v2[..v2.len() - 6].to_vec();
    v1[4] = 1;
    write("record_codec", "v1", &v1);
}
