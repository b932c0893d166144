//! The body of the tokenizer fuzz target (`fuzz/fuzz_targets/tokenizer.rs`), a plain function
//! so that its committed corpus replays on stable as an ordinary test
//! (`tests/fuzz_corpus.rs`).

use std::sync::OnceLock;

use crate::error::ModelError;
use crate::navigator::Navigator;
use crate::tokenizer::InstructionTokenizer;

/// The instruction length the target truncates at (short, so truncation is reached).
pub const SHORT_MAX_TOKENS: usize = 20;
/// A length no fuzz input reaches with fewer words than bytes (libFuzzer's inputs are 4 KiB).
const LONG_MAX_TOKENS: usize = 1 << 16;

fn tokenizers() -> &'static (InstructionTokenizer, InstructionTokenizer) {
    static TOKENIZERS: OnceLock<(InstructionTokenizer, InstructionTokenizer)> = OnceLock::new();
    TOKENIZERS.get_or_init(|| {
        let path = Navigator::bundled_dir().join("tokenizer.json");
        let load = |max| {
            InstructionTokenizer::from_file(&path, max)
                .unwrap_or_else(|e| panic!("the bundled tokenizer: {e}"))
        };
        (load(SHORT_MAX_TOKENS), load(LONG_MAX_TOKENS))
    })
}

/// Tokenizes arbitrary bytes (as UTF-8 when they are, else lossily) with the bundled
/// tokenizer: never a panic, and never an error other than "empty instruction"; a result is
/// `[CLS] .. [SEP]` within the maximum, ids in the vocabulary, one string per id,
/// deterministic, and its tail is cut exactly when the whole instruction is longer.
pub fn tokenizer(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    let (short, long) = tokenizers();
    let cls = short.token_to_id("[CLS]");
    let sep = short.token_to_id("[SEP]");
    let got = match short.encode(&text) {
        Ok(t) => t,
        Err(ModelError::EmptyInstruction) => {
            assert!(
                matches!(long.encode(&text), Err(ModelError::EmptyInstruction)),
                "empty for one maximum, not for another"
            );
            return;
        }
        Err(e) => panic!("tokenizing {text:?}: {e}"),
    };
    assert_eq!(got.ids.len(), got.tokens.len(), "one string per id");
    assert!(
        (3..=SHORT_MAX_TOKENS).contains(&got.ids.len()),
        "{} tokens",
        got.ids.len()
    );
    assert_eq!(got.ids.first().copied(), cls, "[CLS] first");
    assert_eq!(got.ids.last().copied(), sep, "[SEP] last");
    let vocab = short.vocab_size() as u32;
    assert!(
        got.ids.iter().all(|&id| id < vocab),
        "an id outside the vocabulary"
    );
    assert_eq!(
        short.encode(&text).ok(),
        Some(got.clone()),
        "not deterministic"
    );
    let whole = match long.encode(&text) {
        Ok(t) => t,
        Err(e) => panic!("{text:?} tokenizes at {SHORT_MAX_TOKENS} tokens but not at more: {e}"),
    };
    assert!(
        !whole.truncated,
        "{} tokens for {} bytes",
        whole.ids.len(),
        data.len()
    );
    assert_eq!(got.truncated, whole.ids.len() > SHORT_MAX_TOKENS);
    let kept = got.ids.len() - 1;
    assert_eq!(
        got.ids[..kept],
        whole.ids[..kept],
        "truncation keeps the head"
    );
    if !got.truncated {
        assert_eq!(got, whole);
    }
}
