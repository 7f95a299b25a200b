//! Reading DINOv2 checkpoints: HF `model.safetensors` or original torch-hub `.pth` files, mapped
//! through ONE explicit key table onto our parameter names, strictly (every missing or
//! unexpected key is reported by name, every shape is checked).

use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::io::Read;
use std::path::Path;

use burn::store::pytorch_reader::{DType as PtDType, PytorchReader};
use safetensors::{Dtype as StDtype, SafeTensors};

use super::Dinov2Error;
use super::arch::{Dinov2Arch, MlpKind, ShapeFacts};

/// A tensor read from a checkpoint, converted to f32, row-major.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct RawTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// The naming scheme of a checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeyFormat {
    /// HuggingFace `facebook/dinov2-*` `model.safetensors` names (`embeddings.cls_token`,
    /// `encoder.layer.{i}.attention.attention.query.weight`, ...).
    HuggingFace,
    /// Original torch-hub names (`cls_token`, `blocks.{i}.attn.qkv.weight`, ...).
    TorchHub,
}

/// When a table row applies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum When {
    Always,
    Registers,
    QkvBias,
    LayerScale,
    Gelu,
    SwiGlu,
    /// Accepted when present and not used (the mask token is for masked-image training only).
    IgnoredIfPresent,
}

/// One row: (our name, HF name(s) (several are concatenated along dim 0), torch-hub name, when).
type Row = (&'static str, &'static [&'static str], &'static str, When);

/// Global tensors. Our names are the original DINOv2 ones.
const GLOBAL_KEYS: &[Row] = &[
    (
        "cls_token",
        &["embeddings.cls_token"],
        "cls_token",
        When::Always,
    ),
    (
        "pos_embed",
        &["embeddings.position_embeddings"],
        "pos_embed",
        When::Always,
    ),
    (
        "register_tokens",
        &["embeddings.register_tokens"],
        "register_tokens",
        When::Registers,
    ),
    (
        "mask_token",
        &["embeddings.mask_token"],
        "mask_token",
        When::IgnoredIfPresent,
    ),
    (
        "patch_embed.proj.weight",
        &["embeddings.patch_embeddings.projection.weight"],
        "patch_embed.proj.weight",
        When::Always,
    ),
    (
        "patch_embed.proj.bias",
        &["embeddings.patch_embeddings.projection.bias"],
        "patch_embed.proj.bias",
        When::Always,
    ),
    (
        "norm.weight",
        &["layernorm.weight"],
        "norm.weight",
        When::Always,
    ),
    ("norm.bias", &["layernorm.bias"], "norm.bias", When::Always),
];

/// Per-block tensors, relative to `blocks.{i}.` (ours, torch-hub) and `encoder.layer.{i}.` (HF).
const BLOCK_KEYS: &[Row] = &[
    (
        "norm1.weight",
        &["norm1.weight"],
        "norm1.weight",
        When::Always,
    ),
    ("norm1.bias", &["norm1.bias"], "norm1.bias", When::Always),
    (
        "attn.qkv.weight",
        &[
            "attention.attention.query.weight",
            "attention.attention.key.weight",
            "attention.attention.value.weight",
        ],
        "attn.qkv.weight",
        When::Always,
    ),
    (
        "attn.qkv.bias",
        &[
            "attention.attention.query.bias",
            "attention.attention.key.bias",
            "attention.attention.value.bias",
        ],
        "attn.qkv.bias",
        When::QkvBias,
    ),
    (
        "attn.proj.weight",
        &["attention.output.dense.weight"],
        "attn.proj.weight",
        When::Always,
    ),
    (
        "attn.proj.bias",
        &["attention.output.dense.bias"],
        "attn.proj.bias",
        When::Always,
    ),
    (
        "ls1.gamma",
        &["layer_scale1.lambda1"],
        "ls1.gamma",
        When::LayerScale,
    ),
    (
        "norm2.weight",
        &["norm2.weight"],
        "norm2.weight",
        When::Always,
    ),
    ("norm2.bias", &["norm2.bias"], "norm2.bias", When::Always),
    (
        "mlp.fc1.weight",
        &["mlp.fc1.weight"],
        "mlp.fc1.weight",
        When::Gelu,
    ),
    (
        "mlp.fc1.bias",
        &["mlp.fc1.bias"],
        "mlp.fc1.bias",
        When::Gelu,
    ),
    (
        "mlp.fc2.weight",
        &["mlp.fc2.weight"],
        "mlp.fc2.weight",
        When::Gelu,
    ),
    (
        "mlp.fc2.bias",
        &["mlp.fc2.bias"],
        "mlp.fc2.bias",
        When::Gelu,
    ),
    (
        "mlp.w12.weight",
        &["mlp.weights_in.weight"],
        "mlp.w12.weight",
        When::SwiGlu,
    ),
    (
        "mlp.w12.bias",
        &["mlp.weights_in.bias"],
        "mlp.w12.bias",
        When::SwiGlu,
    ),
    (
        "mlp.w3.weight",
        &["mlp.weights_out.weight"],
        "mlp.w3.weight",
        When::SwiGlu,
    ),
    (
        "mlp.w3.bias",
        &["mlp.weights_out.bias"],
        "mlp.w3.bias",
        When::SwiGlu,
    ),
    (
        "ls2.gamma",
        &["layer_scale2.lambda1"],
        "ls2.gamma",
        When::LayerScale,
    ),
];

impl KeyFormat {
    fn block_prefix(self, i: usize) -> String {
        match self {
            KeyFormat::HuggingFace => format!("encoder.layer.{i}."),
            KeyFormat::TorchHub => format!("blocks.{i}."),
        }
    }

    /// The file's name(s) of one table row.
    fn sources(self, row: &Row, prefix: &str) -> Vec<String> {
        match self {
            KeyFormat::HuggingFace => row.1.iter().map(|k| format!("{prefix}{k}")).collect(),
            KeyFormat::TorchHub => vec![format!("{prefix}{}", row.2)],
        }
    }

    /// The file's name of a table row looked up by our name (for shape facts).
    fn file_key(self, ours: &str, block: Option<usize>) -> String {
        let (rows, prefix) = match block {
            Some(i) => (BLOCK_KEYS, self.block_prefix(i)),
            None => (GLOBAL_KEYS, String::new()),
        };
        rows.iter()
            .find(|r| r.0 == ours)
            .map(|r| self.sources(r, &prefix).swap_remove(0))
            .unwrap_or_default()
    }
}

/// Our name of a block tensor: `blocks.{i}.{rest}`.
/// Remove parameter `key` from a map made by [`take_params`].
pub(crate) fn take_param(
    map: &mut BTreeMap<String, RawTensor>,
    key: &str,
) -> Result<RawTensor, Dinov2Error> {
    // take_params guarantees presence; a miss here is an internal inconsistency, reported like
    // any missing key rather than panicking.
    map.remove(key).ok_or_else(|| Dinov2Error::Keys {
        missing: vec![key.to_string()],
        unexpected: vec![],
    })
}

pub(crate) fn block_key(i: usize, rest: &str) -> String {
    format!("blocks.{i}.{rest}")
}

/// Hex SHA-256 of a file.
pub(crate) fn sha256_file(path: &Path) -> Result<String, Dinov2Error> {
    crate::hash::sha256_file(path).map_err(|source| Dinov2Error::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn is_pickle_container(path: &Path) -> Result<bool, Dinov2Error> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("safetensors") => return Ok(false),
        Some("pth" | "pt" | "bin" | "ckpt") => return Ok(true),
        _ => {}
    }
    let mut head = [0u8; 4];
    let mut file = File::open(path).map_err(|source| Dinov2Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let n = file.read(&mut head).map_err(|source| Dinov2Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    // ZIP (torch >= 1.6) or a legacy pickle stream (protocol 2: 0x80 0x02).
    Ok((n >= 2 && &head[..2] == b"PK") || (n >= 1 && head[0] == 0x80))
}

fn f32_from(key: &str, dtype: &str, bytes: &[u8]) -> Result<Vec<f32>, Dinov2Error> {
    let data = match dtype {
        "f32" => bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        "f16" => bytes
            .chunks_exact(2)
            .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        "bf16" => bytes
            .chunks_exact(2)
            .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        "f64" => bytes
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32)
            .collect(),
        other => {
            return Err(Dinov2Error::UnsupportedDtype {
                key: key.to_string(),
                dtype: other.to_string(),
            });
        }
    };
    Ok(data)
}

/// Read every tensor of a weight file (safetensors, or a torch `.pth` state dict) as f32.
pub(crate) fn read_weight_file(path: &Path) -> Result<BTreeMap<String, RawTensor>, Dinov2Error> {
    let mut out = BTreeMap::new();
    if is_pickle_container(path)? {
        let reader = PytorchReader::new(path).map_err(|source| Dinov2Error::Pytorch {
            path: path.to_path_buf(),
            source,
        })?;
        for (name, tensor) in reader.tensors() {
            let dtype = match tensor.dtype() {
                PtDType::F32 => "f32",
                PtDType::F16 => "f16",
                PtDType::BF16 => "bf16",
                PtDType::F64 => "f64",
                other => {
                    return Err(Dinov2Error::UnsupportedDtype {
                        key: name.clone(),
                        dtype: format!("{other:?}"),
                    });
                }
            };
            // The reader hands out native-endian bytes; only little-endian hosts are supported
            // by it, so the little-endian decoding below is exact.
            let bytes = tensor.read().map_err(|source| Dinov2Error::Io {
                path: path.to_path_buf(),
                source,
            })?;
            let data = f32_from(name, dtype, &bytes)?;
            out.insert(
                name.clone(),
                RawTensor {
                    shape: tensor.shape().to_vec(),
                    data,
                },
            );
        }
    } else {
        let bytes = std::fs::read(path).map_err(|source| Dinov2Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let st = SafeTensors::deserialize(&bytes).map_err(|source| Dinov2Error::Safetensors {
            path: path.to_path_buf(),
            source,
        })?;
        for (name, view) in st.tensors() {
            let dtype = match view.dtype() {
                StDtype::F32 => "f32",
                StDtype::F16 => "f16",
                StDtype::BF16 => "bf16",
                StDtype::F64 => "f64",
                other => {
                    return Err(Dinov2Error::UnsupportedDtype {
                        key: name.clone(),
                        dtype: format!("{other:?}"),
                    });
                }
            };
            let data = f32_from(&name, dtype, view.data())?;
            out.insert(
                name,
                RawTensor {
                    shape: view.shape().to_vec(),
                    data,
                },
            );
        }
    }
    Ok(out)
}

/// Which naming scheme a checkpoint uses.
pub(crate) fn detect_format(raw: &BTreeMap<String, RawTensor>) -> Result<KeyFormat, Dinov2Error> {
    if raw.contains_key("embeddings.cls_token") {
        Ok(KeyFormat::HuggingFace)
    } else if raw.contains_key("cls_token") {
        Ok(KeyFormat::TorchHub)
    } else {
        Err(Dinov2Error::UnknownKeyFormat {
            sample: raw.keys().take(8).cloned().collect(),
        })
    }
}

/// Gather the architecture-relevant facts from the tensor shapes.
pub(crate) fn shape_facts(
    raw: &BTreeMap<String, RawTensor>,
    format: KeyFormat,
) -> Result<ShapeFacts, Dinov2Error> {
    let shape = |ours: &str, block: Option<usize>| {
        raw.get(&format.file_key(ours, block))
            .map(|t| t.shape.clone())
    };
    let required = |ours: &str| {
        let key = format.file_key(ours, None);
        raw.get(&key)
            .map(|t| t.shape.clone())
            .ok_or_else(|| Dinov2Error::Keys {
                missing: vec![key],
                unexpected: vec![],
            })
    };
    let cls = required("cls_token")?;
    let proj = required("patch_embed.proj.weight")?;
    let pos = required("pos_embed")?;
    let bad = |key: &str, s: &[usize]| {
        Dinov2Error::Unsupported(format!("`{}` has shape {s:?}", format.file_key(key, None)))
    };
    let dim = *cls.last().ok_or_else(|| bad("cls_token", &cls))?;
    if proj.len() != 4 || proj[2] != proj[3] {
        return Err(bad("patch_embed.proj.weight", &proj));
    }
    if pos.len() != 3 {
        return Err(bad("pos_embed", &pos));
    }
    let registers = shape("register_tokens", None)
        .map(|s| if s.len() == 3 { s[1] } else { 0 })
        .unwrap_or(0);
    let block_prefix = match format {
        KeyFormat::HuggingFace => "encoder.layer.",
        KeyFormat::TorchHub => "blocks.",
    };
    let depth = raw
        .keys()
        .filter_map(|k| k.strip_prefix(block_prefix))
        .filter_map(|rest| rest.split('.').next()?.parse::<usize>().ok())
        .max()
        .map_or(0, |m| m + 1);
    let matrix_rows = |ours: &str| -> Result<Option<usize>, Dinov2Error> {
        match shape(ours, Some(0)) {
            Some(s) if s.len() == 2 => Ok(Some(s[0])),
            Some(s) => Err(Dinov2Error::Unsupported(format!(
                "`{}` has shape {s:?}, expected a matrix",
                format.file_key(ours, Some(0))
            ))),
            None => Ok(None),
        }
    };
    let mlp = if let Some(rows) = matrix_rows("mlp.fc1.weight")? {
        Some((MlpKind::Gelu, rows))
    } else {
        matrix_rows("mlp.w12.weight")?.map(|rows| (MlpKind::SwiGlu, rows / 2))
    };
    Ok(ShapeFacts {
        dim,
        channels: proj[1],
        patch: proj[2],
        pos_tokens: pos[1],
        registers,
        depth,
        mlp,
        layer_scale: shape("ls1.gamma", Some(0)).is_some(),
        qkv_bias: shape("attn.qkv.bias", Some(0)).is_some(),
    })
}

/// The shape our parameter must have.
fn expected_shape(ours: &str, arch: &Dinov2Arch) -> Vec<usize> {
    let (d, h, p) = (arch.dim, arch.mlp_hidden, arch.patch);
    match ours {
        "cls_token" => vec![1, 1, d],
        "pos_embed" => vec![1, 1 + arch.pos_grid * arch.pos_grid, d],
        "register_tokens" => vec![1, arch.registers, d],
        "patch_embed.proj.weight" => vec![d, 3, p, p],
        "attn.qkv.weight" => vec![3 * d, d],
        "attn.qkv.bias" => vec![3 * d],
        "attn.proj.weight" => vec![d, d],
        "mlp.fc1.weight" => vec![h, d],
        "mlp.fc1.bias" => vec![h],
        "mlp.fc2.weight" | "mlp.w3.weight" => vec![d, h],
        "mlp.w12.weight" => vec![2 * h, d],
        "mlp.w12.bias" => vec![2 * h],
        _ => vec![d], // norms, biases of width D, layer scales
    }
}

fn applies(when: When, arch: &Dinov2Arch) -> bool {
    match when {
        When::Always | When::IgnoredIfPresent => true,
        When::Registers => arch.registers > 0,
        When::QkvBias => arch.qkv_bias,
        When::LayerScale => arch.layer_scale,
        When::Gelu => arch.mlp == MlpKind::Gelu,
        When::SwiGlu => arch.mlp == MlpKind::SwiGlu,
    }
}

/// Map a checkpoint onto our parameter names, strictly.
///
/// Returns our-name -> tensor (q/k/v concatenated into `attn.qkv` for HF files). Fails with every
/// missing and unexpected file key at once, or with the first shape mismatch.
pub(crate) fn take_params(
    mut raw: BTreeMap<String, RawTensor>,
    format: KeyFormat,
    arch: &Dinov2Arch,
) -> Result<BTreeMap<String, RawTensor>, Dinov2Error> {
    // (our full name, the row's short name, file names, when)
    let mut plan: Vec<(String, &'static str, Vec<String>, When)> = Vec::new();
    for row in GLOBAL_KEYS.iter().filter(|r| applies(r.3, arch)) {
        plan.push((row.0.to_string(), row.0, format.sources(row, ""), row.3));
    }
    for i in 0..arch.depth {
        let prefix = format.block_prefix(i);
        for row in BLOCK_KEYS.iter().filter(|r| applies(r.3, arch)) {
            plan.push((
                block_key(i, row.0),
                row.0,
                format.sources(row, &prefix),
                row.3,
            ));
        }
    }
    let known: BTreeSet<&String> = plan.iter().flat_map(|p| p.2.iter()).collect();
    let missing: Vec<String> = plan
        .iter()
        .filter(|p| p.3 != When::IgnoredIfPresent)
        .flat_map(|p| p.2.iter())
        .filter(|k| !raw.contains_key(*k))
        .cloned()
        .collect();
    let unexpected: Vec<String> = raw.keys().filter(|k| !known.contains(k)).cloned().collect();
    if !missing.is_empty() || !unexpected.is_empty() {
        return Err(Dinov2Error::Keys {
            missing,
            unexpected,
        });
    }
    let mut params = BTreeMap::new();
    for (ours, short, sources, when) in plan {
        if when == When::IgnoredIfPresent {
            continue;
        }
        let parts: Vec<(String, RawTensor)> = sources
            .into_iter()
            .filter_map(|k| raw.remove(&k).map(|t| (k, t)))
            .collect();
        let part_expected = {
            let mut s = expected_shape(short, arch);
            s[0] /= parts.len().max(1);
            s
        };
        for (key, t) in &parts {
            if t.shape != part_expected {
                return Err(Dinov2Error::ShapeMismatch {
                    key: key.clone(),
                    expected: part_expected,
                    found: t.shape.clone(),
                });
            }
        }
        let mut data = Vec::new();
        for (_, t) in &parts {
            data.extend_from_slice(&t.data);
        }
        params.insert(
            ours,
            RawTensor {
                shape: expected_shape(short, arch),
                data,
            },
        );
    }
    Ok(params)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_names_are_unique_per_format() {
        for format in [KeyFormat::HuggingFace, KeyFormat::TorchHub] {
            let mut seen = BTreeSet::new();
            for row in GLOBAL_KEYS {
                for k in format.sources(row, "") {
                    assert!(seen.insert(k.clone()), "{k}");
                }
            }
            for row in BLOCK_KEYS {
                for k in format.sources(row, &format.block_prefix(0)) {
                    assert!(seen.insert(k.clone()), "{k}");
                }
            }
        }
    }

    #[test]
    fn hf_qkv_comes_from_three_tensors_in_query_key_value_order() {
        let row = BLOCK_KEYS.iter().find(|r| r.0 == "attn.qkv.weight");
        let sources = row.map(|r| KeyFormat::HuggingFace.sources(r, "encoder.layer.3."));
        assert_eq!(
            sources,
            Some(vec![
                "encoder.layer.3.attention.attention.query.weight".to_string(),
                "encoder.layer.3.attention.attention.key.weight".to_string(),
                "encoder.layer.3.attention.attention.value.weight".to_string(),
            ])
        );
    }
}
