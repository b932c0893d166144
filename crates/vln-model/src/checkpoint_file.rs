//! Reads a model checkpoint in any format and layout the reference code (Recurrent VLN-BERT)
//! and the project write, without PyTorch.
//!
//! # Formats ([`CheckpointFormat`])
//!
//! The format is detected from the file's first bytes, never from its name: any extension,
//! or none (upstream's `best_val_unseen`), is read the same way.
//!
//! * **safetensors**: an 8-byte little-endian header length, then the JSON header, which
//!   starts with `{`.
//! * **PyTorch ZIP** (`torch.save` since PyTorch 1.6): a ZIP archive, `PK\x03\x04`.
//! * **PyTorch legacy** (`torch.save(..., _use_new_zipfile_serialization=False)` and PyTorch
//!   0.1.10 to 1.5): a pickle stream that starts with torch's magic number
//!   `0x1950a86a20f9469cfc6c` (looked for in the first 64 bytes, in both the binary `LONG1`
//!   encoding of pickle protocol 2 and up and the decimal text of protocols 0 and 1).
//!
//! Anything else (including the pre-0.1.10 TAR container and a plain pickle without tensors)
//! is refused with an error that names the formats tried. The two torch containers are
//! parsed by the `pytorch-reader` crate: nested dicts (and lists) are flattened into dotted
//! names (`vln_bert.state_dict.<tensor name>`, `vln_bert.optimizer.state.0.exp_avg`; integer
//! dict keys such as the optimizer's parameter indices become strings), and a tensor's bytes
//! are read only when that tensor is used, so the optimizer state of an agent checkpoint is
//! never loaded.
//!
//! # Layouts ([`CheckpointLayout`])
//!
//! * **bare state_dict**: a dict of tensors (`torch.save(model.state_dict())`, or any
//!   safetensors file).
//! * **`state_dict` key**: `{'state_dict': {...}, ...}` (e.g. with `epoch`, `optimizer`).
//! * **agent checkpoint**: upstream Recurrent VLN-BERT's `Seq2SeqAgent.save` (agent.py),
//!   `{'vln_bert': {'epoch', 'state_dict', 'optimizer'}, 'critic': {'epoch', 'state_dict',
//!   'optimizer'}}`. The model is `vln_bert.state_dict`, the critic `critic.state_dict`
//!   (optional: an agent checkpoint without a usable critic reads with `critic: None`).
//!
//! The layout is chosen in that order of evidence: a `vln_bert` dict holding a `state_dict`
//! dict makes an agent checkpoint, else a `state_dict` dict at the top makes the second
//! layout, else a dict whose every key names a tensor is a bare state_dict. Anything else is
//! an error that lists the top-level keys found.
//!
//! # Tensors
//!
//! Every leading `module.` (as `nn.DataParallel` writes them, possibly repeated) is stripped
//! from the model's and the critic's tensor names; two names that collide after stripping are
//! an error. Float tensors (f32, f16, bf16, f64) are converted to f32 CPU tensors. Integer
//! and bool tensors (e.g. BERT's `embeddings.position_ids` int64 buffer) are **not**
//! converted: they are listed in [`CheckpointContents::ignored`] with their dtype and shape.
//! The `_metadata` entry torch attaches to a state_dict (per-module version numbers, no
//! tensors) is skipped without a mention. Everything else read but not used (optimizer
//! states, epochs, other keys) is listed in [`CheckpointContents::ignored`], sorted, one
//! readable entry each: `vln_bert.epoch = 5`, `vln_bert.optimizer (12 tensors)`.

use std::collections::HashMap;
use std::fmt;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use pytorch_reader::{DType as TorchDType, PickleValue, PytorchReader};

use crate::error::{ModelError, Result};

/// The container a checkpoint file is stored in, detected from its content.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CheckpointFormat {
    /// safetensors: 8-byte little-endian header length, then a JSON header starting with `{`.
    Safetensors,
    /// `torch.save` ZIP archive (PyTorch 1.6 and later), `PK\x03\x04`.
    TorchZip,
    /// `torch.save` legacy pickle stream (`_use_new_zipfile_serialization=False`), opened by
    /// torch's magic number.
    TorchLegacy,
}

/// How the tensors are arranged inside a checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CheckpointLayout {
    /// A dict of tensors (`model.state_dict()`, or a safetensors file).
    BareStateDict,
    /// `{'state_dict': {...}, ...}`.
    StateDictKey,
    /// Upstream Recurrent VLN-BERT's agent checkpoint (agent.py `Seq2SeqAgent.save`):
    /// `{'vln_bert': {'epoch', 'state_dict', 'optimizer'}, 'critic': {'epoch', 'state_dict',
    /// 'optimizer'}}`.
    AgentCheckpoint,
}

/// What [`read_checkpoint`] found in a file.
#[derive(Debug)]
pub struct CheckpointContents {
    /// The container the file was stored in.
    pub format: CheckpointFormat,
    /// How the tensors were arranged in it.
    pub layout: CheckpointLayout,
    /// The model's tensors as f32 candle tensors (CPU), names with every leading `module.`
    /// (DataParallel) stripped.
    pub model: HashMap<String, Tensor>,
    /// For [`CheckpointLayout::AgentCheckpoint`]: `critic.state_dict`'s tensors (names stripped
    /// of `module.`), when present.
    pub critic: Option<HashMap<String, Tensor>>,
    /// Everything read but not used, as readable entries, sorted (e.g.
    /// `vln_bert.optimizer (12 tensors)`, `vln_bert.epoch = 5`, and integer tensors such as
    /// `vln_bert.state_dict.vln_bert.bert.embeddings.position_ids (I64 tensor [1, 40], not a
    /// float: not converted)`).
    pub ignored: Vec<String>,
}

impl CheckpointFormat {
    /// How many leading bytes [`CheckpointFormat::detect`] looks at.
    pub const DETECT_BYTES: usize = 64;

    /// The format of a file from its first bytes (at least [`Self::DETECT_BYTES`] of them
    /// when the file is that long), or `None` when it is none of the three.
    pub fn detect(header: &[u8]) -> Option<Self> {
        if header.starts_with(b"PK\x03\x04") {
            Some(Self::TorchZip)
        } else if starts_like_safetensors(header) {
            Some(Self::Safetensors)
        } else if starts_with_torch_magic(header) {
            Some(Self::TorchLegacy)
        } else {
            None
        }
    }

    /// A short name for reports: `safetensors`, `torch.save zip`, `torch.save legacy`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Safetensors => "safetensors",
            Self::TorchZip => "torch.save zip",
            Self::TorchLegacy => "torch.save legacy",
        }
    }
}

impl fmt::Display for CheckpointFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl CheckpointLayout {
    /// A short name for reports.
    pub fn name(self) -> &'static str {
        match self {
            Self::BareStateDict => "state_dict",
            Self::StateDictKey => "dict with `state_dict`",
            Self::AgentCheckpoint => "agent checkpoint (`vln_bert.state_dict`)",
        }
    }
}

impl fmt::Display for CheckpointLayout {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The largest safetensors JSON header accepted (as the safetensors crate does).
const SAFETENSORS_MAX_HEADER: u64 = 100_000_000;

fn starts_like_safetensors(header: &[u8]) -> bool {
    let Some(len) = header.first_chunk::<8>().map(|b| u64::from_le_bytes(*b)) else {
        return false;
    };
    (2..=SAFETENSORS_MAX_HEADER).contains(&len) && header.get(8) == Some(&b'{')
}

/// torch's legacy magic number 0x1950a86a20f9469cfc6c as pickle protocol >= 2 writes it
/// (little-endian bytes of a `LONG1`).
const TORCH_MAGIC_BYTES: [u8; 10] = [0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19];
/// The same number as protocols 0 and 1 write it (decimal text).
const TORCH_MAGIC_TEXT: &[u8] = b"119547037146038801333356";

fn starts_with_torch_magic(header: &[u8]) -> bool {
    let window = &header[..header.len().min(CheckpointFormat::DETECT_BYTES)];
    window
        .windows(TORCH_MAGIC_BYTES.len())
        .any(|w| w == TORCH_MAGIC_BYTES)
        || window
            .windows(TORCH_MAGIC_TEXT.len())
            .any(|w| w == TORCH_MAGIC_TEXT)
}

const FORMATS_TRIED: &str = "tried safetensors (8-byte little-endian header length, then `{`), \
     torch.save zip (`PK\\x03\\x04`) and torch.save legacy (a pickle starting with torch's \
     magic number 0x1950a86a20f9469cfc6c)";

const LAYOUTS_EXPECTED: &str = "expected a state_dict, a dict with `state_dict`, or an agent \
     checkpoint with `vln_bert.state_dict`";

/// Reads a checkpoint: detects its format from its content, its layout from its keys, and
/// returns the model's (and an agent checkpoint's critic's) tensors as f32.
pub fn read_checkpoint(path: &Path) -> Result<CheckpointContents> {
    let header = read_header(path)?;
    let Some(format) = CheckpointFormat::detect(&header) else {
        let len = std::fs::metadata(path)
            .map_err(|e| ModelError::io(path, e))?
            .len();
        let found = if len == 0 {
            "the file is empty".to_string()
        } else {
            let shown: Vec<String> = header.iter().take(16).map(|b| format!("{b:02x}")).collect();
            format!(
                "the file ({len} bytes) starts with bytes {}",
                shown.join(" ")
            )
        };
        return Err(ModelError::weights(
            path,
            format!("not a checkpoint: {FORMATS_TRIED}; {found}"),
        ));
    };
    match format {
        CheckpointFormat::Safetensors => read_safetensors(path),
        CheckpointFormat::TorchZip | CheckpointFormat::TorchLegacy => read_torch(path, format),
    }
}

fn read_header(path: &Path) -> Result<Vec<u8>> {
    use std::io::Read;
    let file = std::fs::File::open(path).map_err(|e| ModelError::io(path, e))?;
    let mut header = Vec::with_capacity(CheckpointFormat::DETECT_BYTES);
    file.take(CheckpointFormat::DETECT_BYTES as u64)
        .read_to_end(&mut header)
        .map_err(|e| ModelError::io(path, e))?;
    Ok(header)
}

fn read_safetensors(path: &Path) -> Result<CheckpointContents> {
    let bytes = std::fs::read(path).map_err(|e| ModelError::io(path, e))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| ModelError::weights(path, format!("read as safetensors: {e}")))?;
    let mut model = HashMap::new();
    let mut ignored = Vec::new();
    let mut origin: HashMap<String, String> = HashMap::new();
    for (name, view) in st.tensors() {
        use safetensors::Dtype as S;
        if !matches!(view.dtype(), S::F32 | S::F16 | S::BF16 | S::F64) {
            ignored.push(format!(
                "{name} ({:?} tensor {:?}, not a float: not converted)",
                view.dtype(),
                view.shape()
            ));
            continue;
        }
        let tensor = candle_core::safetensors::Load::load(&view, &Device::Cpu)
            .and_then(|t| {
                if t.dtype() == DType::F32 {
                    Ok(t)
                } else {
                    t.to_dtype(DType::F32)
                }
            })
            .map_err(|e| ModelError::weights(path, format!("{name}: {e}")))?;
        insert_stripped(path, &mut model, &mut origin, &name, tensor)?;
    }
    ignored.sort();
    Ok(CheckpointContents {
        format: CheckpointFormat::Safetensors,
        layout: CheckpointLayout::BareStateDict,
        model,
        critic: None,
        ignored,
    })
}

/// The tensors of a torch file, flattened to dotted names, with their bytes not yet read.
type TorchTensors = HashMap<String, pytorch_reader::Tensor>;

fn read_torch(path: &Path, format: CheckpointFormat) -> Result<CheckpointContents> {
    let torch_err = |e: pytorch_reader::PytorchError| {
        ModelError::weights(path, format!("read as {format}: {e}"))
    };
    // The structure (tensors appear as `Unsupported("torch.Tensor")`), then the tensors
    // themselves under their flattened names; both parse only the pickle.
    let root = PytorchReader::read_pickle_data(path, None).map_err(torch_err)?;
    let PickleValue::Dict(root) = root else {
        return Err(ModelError::weights(
            path,
            format!(
                "{LAYOUTS_EXPECTED}; the {format} file holds a {}, not a dict",
                value_type(&root)
            ),
        ));
    };
    let tensors = PytorchReader::new(path).map_err(torch_err)?.into_tensors();

    let sub_dict = |value: Option<&PickleValue>, key: &str| -> bool {
        matches!(value, Some(PickleValue::Dict(d)) if matches!(d.get(key), Some(PickleValue::Dict(_))))
    };
    let layout = if sub_dict(root.get("vln_bert"), "state_dict") {
        CheckpointLayout::AgentCheckpoint
    } else if matches!(root.get("state_dict"), Some(PickleValue::Dict(_))) {
        CheckpointLayout::StateDictKey
    } else if root.keys().any(|k| tensors.contains_key(k))
        && root
            .keys()
            .all(|k| k == "_metadata" || tensors.contains_key(k))
    {
        CheckpointLayout::BareStateDict
    } else {
        let mut keys: Vec<&String> = root.keys().collect();
        keys.sort();
        return Err(ModelError::weights(
            path,
            format!("{LAYOUTS_EXPECTED}; found top-level keys: {keys:?}"),
        ));
    };

    let mut ignored = Vec::new();
    let (model, critic) = match layout {
        CheckpointLayout::BareStateDict => {
            let model = state_dict_tensors(path, &root, "", &tensors, &mut ignored)?;
            (model, None)
        }
        CheckpointLayout::StateDictKey => {
            for (key, value) in &root {
                if key != "state_dict" {
                    ignored.push(describe(key, value, &tensors));
                }
            }
            let Some(PickleValue::Dict(sd)) = root.get("state_dict") else {
                unreachable!("checked by the layout")
            };
            let model = state_dict_tensors(path, sd, "state_dict.", &tensors, &mut ignored)?;
            (model, None)
        }
        CheckpointLayout::AgentCheckpoint => {
            let mut model = None;
            let mut critic = None;
            for (key, value) in &root {
                match (key.as_str(), value) {
                    ("vln_bert", PickleValue::Dict(entry)) => {
                        model = Some(agent_entry(path, key, entry, &tensors, &mut ignored)?);
                    }
                    ("critic", PickleValue::Dict(entry))
                        if matches!(entry.get("state_dict"), Some(PickleValue::Dict(_))) =>
                    {
                        critic = Some(agent_entry(path, key, entry, &tensors, &mut ignored)?);
                    }
                    _ => ignored.push(describe(key, value, &tensors)),
                }
            }
            (model.expect("checked by the layout"), critic)
        }
    };
    ignored.sort();
    Ok(CheckpointContents {
        format,
        layout,
        model,
        critic,
        ignored,
    })
}

/// One entry of an agent checkpoint (`vln_bert` or `critic`): its `state_dict`'s tensors;
/// every other key (`epoch`, `optimizer`) is listed as ignored.
fn agent_entry(
    path: &Path,
    key: &str,
    entry: &HashMap<String, PickleValue>,
    tensors: &TorchTensors,
    ignored: &mut Vec<String>,
) -> Result<HashMap<String, Tensor>> {
    for (sub, value) in entry {
        if sub != "state_dict" {
            ignored.push(describe(&format!("{key}.{sub}"), value, tensors));
        }
    }
    let Some(PickleValue::Dict(sd)) = entry.get("state_dict") else {
        unreachable!("checked by the caller")
    };
    state_dict_tensors(path, sd, &format!("{key}.state_dict."), tensors, ignored)
}

/// The float tensors of the state dict `sd` found at `prefix` (`""` at the root, else ending
/// in `.`), converted to f32 under `module.`-stripped names. Integer/bool tensors and other
/// non-tensor entries (but torch's `_metadata`) go to `ignored`.
fn state_dict_tensors(
    path: &Path,
    sd: &HashMap<String, PickleValue>,
    prefix: &str,
    tensors: &TorchTensors,
    ignored: &mut Vec<String>,
) -> Result<HashMap<String, Tensor>> {
    let mut out = HashMap::new();
    let mut origin: HashMap<String, String> = HashMap::new();
    for (key, value) in sd {
        let full = format!("{prefix}{key}");
        let Some(tensor) = tensors.get(&full) else {
            if key != "_metadata" {
                ignored.push(describe(&full, value, tensors));
            }
            continue;
        };
        match torch_to_f32(tensor).map_err(|e| ModelError::weights(path, format!("{full}: {e}")))? {
            Some(t) => insert_stripped(path, &mut out, &mut origin, key, t)?,
            None => ignored.push(format!(
                "{full} ({:?} tensor {:?}, not a float: not converted)",
                tensor.dtype(),
                tensor.shape()
            )),
        }
    }
    Ok(out)
}

/// `name` with every leading `module.` removed.
fn strip_module(mut name: &str) -> &str {
    while let Some(rest) = name.strip_prefix("module.") {
        name = rest;
    }
    name
}

fn insert_stripped(
    path: &Path,
    out: &mut HashMap<String, Tensor>,
    origin: &mut HashMap<String, String>,
    name: &str,
    tensor: Tensor,
) -> Result<()> {
    let stripped = strip_module(name).to_string();
    if let Some(first) = origin.get(&stripped) {
        return Err(ModelError::weights(
            path,
            format!(
                "tensors `{first}` and `{name}` both become `{stripped}` once `module.` is stripped"
            ),
        ));
    }
    origin.insert(stripped.clone(), name.to_string());
    out.insert(stripped, tensor);
    Ok(())
}

/// A torch tensor's values as an f32 CPU tensor; `None` for integer and bool tensors.
fn torch_to_f32(tensor: &pytorch_reader::Tensor) -> candle_core::Result<Option<Tensor>> {
    let dtype = tensor.dtype();
    if !matches!(
        dtype,
        TorchDType::F32 | TorchDType::F64 | TorchDType::F16 | TorchDType::BF16
    ) {
        return Ok(None);
    }
    let bytes = tensor.read().map_err(candle_core::Error::wrap)?;
    let data: Vec<f32> = match dtype {
        TorchDType::F32 => bytes
            .chunks_exact(4)
            .map(|c| f32::from_ne_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        TorchDType::F64 => bytes
            .chunks_exact(8)
            .map(|c| f64::from_ne_bytes(c.try_into().expect("8 bytes")) as f32)
            .collect(),
        TorchDType::F16 => bytes
            .chunks_exact(2)
            .map(|c| half::f16::from_ne_bytes([c[0], c[1]]).to_f32())
            .collect(),
        TorchDType::BF16 => bytes
            .chunks_exact(2)
            .map(|c| half::bf16::from_ne_bytes([c[0], c[1]]).to_f32())
            .collect(),
        _ => unreachable!("checked above"),
    };
    Tensor::from_vec(data, tensor.shape().to_vec(), &Device::Cpu).map(Some)
}

/// A readable one-line description of an entry that is not used.
fn describe(path: &str, value: &PickleValue, tensors: &TorchTensors) -> String {
    if let Some(t) = tensors.get(path) {
        return format!("{path} ({:?} tensor {:?})", t.dtype(), t.shape());
    }
    let nested = format!("{path}.");
    let count = tensors.keys().filter(|k| k.starts_with(&nested)).count();
    if count > 0 {
        return format!(
            "{path} ({count} tensor{})",
            if count == 1 { "" } else { "s" }
        );
    }
    match value {
        PickleValue::None => format!("{path} = None"),
        PickleValue::Bool(b) => format!("{path} = {}", if *b { "True" } else { "False" }),
        PickleValue::Int(i) => format!("{path} = {i}"),
        PickleValue::Float(x) => format!("{path} = {x}"),
        PickleValue::String(s) => {
            let shown: String = s.chars().take(60).collect();
            let more = if shown.len() < s.len() { "..." } else { "" };
            format!("{path} = {shown:?}{more}")
        }
        PickleValue::Bytes(b) => format!("{path} (bytes, {} long)", b.len()),
        PickleValue::List(items) => format!("{path} (list of {} items)", items.len()),
        PickleValue::Dict(d) => format!("{path} (dict of {} entries)", d.len()),
        PickleValue::Unsupported(t) => format!("{path} ({t}, not read)"),
    }
}

fn value_type(value: &PickleValue) -> String {
    match value {
        PickleValue::None => "None".into(),
        PickleValue::Bool(_) => "bool".into(),
        PickleValue::Int(_) => "int".into(),
        PickleValue::Float(_) => "float".into(),
        PickleValue::String(_) => "str".into(),
        PickleValue::Bytes(_) => "bytes".into(),
        PickleValue::List(_) => "list".into(),
        PickleValue::Dict(_) => "dict".into(),
        PickleValue::Unsupported(t) => t.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn detects_formats_from_bytes() {
        let mut st = 20u64.to_le_bytes().to_vec();
        st.extend_from_slice(b"{\"a\":1}");
        assert_eq!(
            CheckpointFormat::detect(&st),
            Some(CheckpointFormat::Safetensors)
        );
        assert_eq!(
            CheckpointFormat::detect(b"PK\x03\x04rest"),
            Some(CheckpointFormat::TorchZip)
        );
        let mut legacy = vec![0x80, 0x02, 0x8a, 0x0a];
        legacy.extend_from_slice(&TORCH_MAGIC_BYTES);
        assert_eq!(
            CheckpointFormat::detect(&legacy),
            Some(CheckpointFormat::TorchLegacy)
        );
        assert_eq!(CheckpointFormat::detect(b""), None);
        assert_eq!(CheckpointFormat::detect(b"\x80\x02}q\x00."), None);
        assert_eq!(strip_module("module.module.a.module.b"), "a.module.b");
    }
}
