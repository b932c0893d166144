//! BERT uncased WordPiece tokenization of instructions (the `tokenizers` crate).

use std::io::Read;
use std::path::Path;

use tokenizers::decoders::wordpiece::WordPiece as WordPieceDecoder;
use tokenizers::models::wordpiece::WordPiece;
use tokenizers::normalizers::bert::BertNormalizer;
use tokenizers::pre_tokenizers::bert::BertPreTokenizer;
use tokenizers::processors::bert::BertProcessing;
use tokenizers::Tokenizer;

use crate::error::{ModelError, Result};

/// A tokenized instruction: `[CLS] w_1 .. w_n [SEP]`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Tokenized {
    /// Token ids, `[CLS]` first and `[SEP]` last.
    pub ids: Vec<u32>,
    /// The WordPiece strings of `ids`.
    pub tokens: Vec<String>,
    /// True when the instruction was longer than the maximum and its tail was cut off.
    pub truncated: bool,
}

/// BERT uncased WordPiece tokenizer with a maximum length (special tokens included).
#[derive(Clone)]
pub struct InstructionTokenizer {
    inner: Tokenizer,
    max_tokens: usize,
    sep: (String, u32),
}

impl std::fmt::Debug for InstructionTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("InstructionTokenizer")
            .field("vocab_size", &self.vocab_size())
            .field("max_tokens", &self.max_tokens)
            .finish()
    }
}

fn tok_err(context: &str, e: impl std::fmt::Display) -> ModelError {
    ModelError::Tokenizer(format!("{context}: {e}"))
}

impl InstructionTokenizer {
    /// Loads a Hugging Face `tokenizer.json`. Any truncation or padding configured in the file is
    /// replaced by this type's own truncation to `max_tokens`.
    pub fn from_file(path: &Path, max_tokens: usize) -> Result<Self> {
        if !path.exists() {
            return Err(ModelError::io(
                path,
                std::io::Error::new(std::io::ErrorKind::NotFound, "tokenizer.json not found"),
            ));
        }
        let mut inner =
            Tokenizer::from_file(path).map_err(|e| tok_err(&path.display().to_string(), e))?;
        inner
            .with_truncation(None)
            .map_err(|e| tok_err("disabling truncation", e))?;
        inner.with_padding(None);
        Self::wrap(inner, max_tokens)
    }

    /// Builds the BERT uncased tokenizer (lower-casing normalizer, BERT pre-tokenizer, WordPiece,
    /// `[CLS]`/`[SEP]` post-processing) from a `vocab.txt`, or a gzipped `vocab.txt.gz`.
    pub fn from_vocab(vocab_txt: &Path, max_tokens: usize) -> Result<Self> {
        let bytes = std::fs::read(vocab_txt).map_err(|e| ModelError::io(vocab_txt, e))?;
        let text = if bytes.starts_with(&[0x1f, 0x8b]) {
            let mut s = String::new();
            flate2::read::GzDecoder::new(&bytes[..])
                .read_to_string(&mut s)
                .map_err(|e| ModelError::io(vocab_txt, e))?;
            s
        } else {
            String::from_utf8(bytes).map_err(|e| {
                ModelError::Tokenizer(format!("{}: not UTF-8: {e}", vocab_txt.display()))
            })?
        };
        let mut vocab = serde_json::Map::new();
        for (i, line) in text.lines().enumerate() {
            let token = line.trim_end_matches('\r');
            if token.is_empty() {
                continue;
            }
            vocab
                .entry(token.to_string())
                .or_insert(serde_json::Value::from(i as u32));
        }
        for special in ["[CLS]", "[SEP]", "[UNK]", "[PAD]"] {
            if !vocab.contains_key(special) {
                return Err(ModelError::Tokenizer(format!(
                    "{}: vocabulary has no {special} token",
                    vocab_txt.display()
                )));
            }
        }
        let id = |t: &str| vocab[t].as_u64().unwrap_or(0) as u32;
        let cls = ("[CLS]".to_string(), id("[CLS]"));
        let sep = ("[SEP]".to_string(), id("[SEP]"));
        // The WordPiece model's own serde form (its vocabulary map type is not public).
        let model_json = serde_json::json!({
            "type": "WordPiece",
            "unk_token": "[UNK]",
            "continuing_subword_prefix": "##",
            "max_input_chars_per_word": 100,
            "vocab": vocab,
        })
        .to_string();
        let model: WordPiece =
            serde_json::from_str(&model_json).map_err(|e| tok_err("building WordPiece", e))?;
        let mut inner = Tokenizer::new(model);
        inner
            .with_normalizer(Some(BertNormalizer::new(true, true, None, true)))
            .map_err(|e| tok_err("normalizer", e))?;
        inner.with_pre_tokenizer(Some(BertPreTokenizer));
        inner.with_post_processor(Some(BertProcessing::new(sep, cls)));
        inner.with_decoder(Some(WordPieceDecoder::new("##".to_string(), true)));
        Self::wrap(inner, max_tokens)
    }

    fn wrap(inner: Tokenizer, max_tokens: usize) -> Result<Self> {
        if max_tokens < 3 {
            return Err(ModelError::Config(format!(
                "max_instruction_tokens: expected at least 3 ([CLS] word [SEP]), got {max_tokens}"
            )));
        }
        let sep_id = inner
            .token_to_id("[SEP]")
            .ok_or_else(|| ModelError::Tokenizer("vocabulary has no [SEP] token".into()))?;
        Ok(InstructionTokenizer {
            inner,
            max_tokens,
            sep: ("[SEP]".to_string(), sep_id),
        })
    }

    /// Tokenizes an instruction to `[CLS] .. [SEP]`. An instruction without words is an error;
    /// one longer than the maximum keeps its first `max_tokens - 1` tokens plus `[SEP]` and is
    /// marked `truncated`.
    pub fn encode(&self, text: &str) -> Result<Tokenized> {
        if text.trim().is_empty() {
            return Err(ModelError::EmptyInstruction);
        }
        let enc = self
            .inner
            .encode(text, true)
            .map_err(|e| tok_err("encoding instruction", e))?;
        let mut ids = enc.get_ids().to_vec();
        let mut tokens = enc.get_tokens().to_vec();
        if ids.len() <= 2 {
            return Err(ModelError::EmptyInstruction);
        }
        let truncated = ids.len() > self.max_tokens;
        if truncated {
            ids.truncate(self.max_tokens - 1);
            tokens.truncate(self.max_tokens - 1);
            ids.push(self.sep.1);
            tokens.push(self.sep.0.clone());
        }
        Ok(Tokenized {
            ids,
            tokens,
            truncated,
        })
    }

    /// Vocabulary size, added tokens included.
    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    /// Maximum tokens per instruction, `[CLS]` and `[SEP]` included.
    pub fn max_tokens(&self) -> usize {
        self.max_tokens
    }

    /// The id of a token, if it is in the vocabulary.
    pub fn token_to_id(&self, token: &str) -> Option<u32> {
        self.inner.token_to_id(token)
    }

    /// Writes the tokenizer as a Hugging Face `tokenizer.json`.
    pub fn save(&self, path: &Path) -> Result<()> {
        self.inner
            .save(path, true)
            .map_err(|e| tok_err(&path.display().to_string(), e))
    }
}
