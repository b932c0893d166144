//! BERT uncased WordPiece tokenization: ids checked against the vocabulary by hand.

use std::path::PathBuf;

use vln_model::{InstructionTokenizer, ModelError};

fn vocab_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../data/r2r/bert-base-uncased-vocab.txt.gz")
}

fn vocab_lines() -> Vec<String> {
    use std::io::Read;
    let bytes = std::fs::read(vocab_path()).unwrap();
    let mut s = String::new();
    flate2::read::GzDecoder::new(&bytes[..])
        .read_to_string(&mut s)
        .unwrap();
    s.lines().map(|l| l.to_string()).collect()
}

fn id(lines: &[String], tok: &str) -> u32 {
    lines
        .iter()
        .position(|l| l == tok)
        .unwrap_or_else(|| panic!("{tok} not in vocab")) as u32
}

#[test]
fn encodes_cls_words_sep_lowercased_with_wordpieces() {
    let tok = InstructionTokenizer::from_vocab(&vocab_path(), 80).unwrap();
    let lines = vocab_lines();
    assert_eq!(tok.vocab_size(), 30522);
    let t = tok
        .encode("Walk past the Sofa, then STOP at the countertop.")
        .unwrap();
    // "countertop" is split into WordPieces: "counter" + "##top".
    let want = [
        "[CLS]", "walk", "past", "the", "sofa", ",", "then", "stop", "at", "the", "counter",
        "##top", ".", "[SEP]",
    ];
    assert_eq!(t.tokens, want);
    let ids: Vec<u32> = want.iter().map(|w| id(&lines, w)).collect();
    assert_eq!(t.ids, ids);
    assert!(!t.truncated);
    assert_eq!((t.ids[0], *t.ids.last().unwrap()), (101, 102));
}

#[test]
fn long_instruction_is_truncated_and_flagged() {
    let tok = InstructionTokenizer::from_vocab(&vocab_path(), 10).unwrap();
    let t = tok
        .encode("go go go go go go go go go go go go go go")
        .unwrap();
    assert!(t.truncated);
    assert_eq!(t.ids.len(), 10);
    assert_eq!(t.ids[0], 101);
    assert_eq!(t.ids[9], 102);
    assert_eq!(t.tokens[9], "[SEP]");
    let exact = tok.encode("go go go go go go go go").unwrap(); // 8 words + 2 = 10
    assert!(!exact.truncated);
    assert_eq!(exact.ids.len(), 10);
}

#[test]
fn empty_instruction_is_an_error() {
    let tok = InstructionTokenizer::from_vocab(&vocab_path(), 80).unwrap();
    for text in ["", "   ", "\n\t"] {
        assert!(
            matches!(tok.encode(text), Err(ModelError::EmptyInstruction)),
            "{text:?}"
        );
    }
}

#[test]
fn save_and_reload_gives_the_same_encoding() {
    let tok = InstructionTokenizer::from_vocab(&vocab_path(), 80).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("tokenizer.json");
    tok.save(&p).unwrap();
    let back = InstructionTokenizer::from_file(&p, 80).unwrap();
    let text = "Exit the bedroom, go down the hallway and wait by the red chair.";
    assert_eq!(tok.encode(text).unwrap(), back.encode(text).unwrap());
    assert!(InstructionTokenizer::from_file(&dir.path().join("missing.json"), 80).is_err());
}
