//! The frozen-encoder feature cache: each image is encoded once, training reads the token grids.
//!
//! Layout (documented with a Python reader in `docs/cache.md`):
//! `<root>/<encoder slug>/encoder.json` (the full [`EncoderId`]) and
//! `<root>/<encoder slug>/<dtype>/{index.json, shard-NNNNNN.safetensors}`.
//! An entry is keyed by the SHA-256 of the image file bytes and whether the features are of the
//! horizontally flipped image ([`FeatureKey`]); its tensor, named `<hash>.orig` or `<hash>.flip`,
//! has shape `[D, h, w]`.
//!
//! # Crash safety
//! Every shard (one per encoded batch) and every rewrite of `index.json` goes through
//! [`adacrop_data::write_atomic`] (temporary file + fsync + rename), so a killed run leaves at
//! worst a stray temporary file (removed by an open once it is 10 minutes old) or a complete
//! shard that the index does not list yet; [`FeatureCache::open`] adopts such shards from their
//! safetensors header, and drops index entries whose shard is missing, too short or does not
//! hold them. Several processes may fill one folder at once: a shard's name is reserved by
//! creating the file exclusively, so no shard is ever replaced (see `docs/cache.md`).
//!
//! # Staleness
//! The folder is named by [`EncoderId::slug`] (name, weights hash prefix, input size) and
//! `encoder.json` must equal the full id on open, so another encoder, other weights or another
//! input size never sees these features.
//!
//! # Reading
//! Reads are streamed: an entry is read from its shard on demand (seek + read of exactly its
//! bytes); nothing but the index is held in memory.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use adacrop_data::{Dataset, Frame, Progress, write_atomic};
use burn::tensor::{Device, Tensor, TensorData};
use image::RgbImage;
use rayon::prelude::*;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::encoder::{Encoder, EncoderError, EncoderId};
use crate::preprocess::{PreprocessError, preprocess_items};

/// Format tag of `index.json`.
pub const INDEX_FORMAT: &str = "adacrop-feature-cache/1";
/// How old a temporary file must be before [`FeatureCache::open`] removes it as left over by a
/// killed run (a younger one may be another process's write in progress).
const STALE_TEMPORARY: std::time::Duration = std::time::Duration::from_secs(600);

/// How often [`FeatureCache::fill`] rewrites `index.json` while it writes shards (and once at
/// the end). Rewriting it after every shard made a long fill quadratic: the index grows with
/// the cache (about 375 bytes an entry), and a 10,000-frame stereo recording with flips is
/// 2,500 shards. A shard written since the last rewrite is adopted by the next
/// [`FeatureCache::open`] if the run dies, so nothing computed is lost.
const INDEX_REWRITE_INTERVAL: std::time::Duration = std::time::Duration::from_secs(30);
/// Name of the default cache folder inside a dataset.
pub const DEFAULT_CACHE_DIR: &str = ".adacrop-cache";

/// Why the cache could not be opened, filled or read.
#[derive(Debug, Error)]
pub enum CacheError {
    /// A filesystem operation failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// `index.json` or `encoder.json` could not be parsed or written.
    #[error("{path}: {message}")]
    Json {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The folder belongs to a different encoder id (same slug, different full id).
    #[error("cache folder {path} holds features of encoder {found:?}, not {expected:?}")]
    IdMismatch {
        /// The folder.
        path: PathBuf,
        /// The id asked for.
        expected: Box<EncoderId>,
        /// The id stored there.
        found: Box<EncoderId>,
    },
    /// `index.json` is of another format version or storage dtype than the folder it is in.
    #[error(
        "{path}: index of format {found_format:?} with dtype {found_dtype}, expected {expected_format:?} with dtype {expected_dtype}"
    )]
    WrongIndex {
        /// The index file.
        path: PathBuf,
        /// Its format tag.
        found_format: String,
        /// The format tag this version reads.
        expected_format: String,
        /// Its storage dtype.
        found_dtype: String,
        /// The folder's storage dtype.
        expected_dtype: String,
    },
    /// The key is not in the cache.
    #[error("no cached features for image {content_hash} (flipped: {flipped})")]
    Missing {
        /// Image content hash.
        content_hash: String,
        /// Flipped or not.
        flipped: bool,
    },
    /// An image could not be decoded.
    #[error("{path}: cannot decode image: {message}")]
    Image {
        /// The image file.
        path: PathBuf,
        /// The decoder's message.
        message: String,
    },
    /// Preprocessing failed.
    #[error(transparent)]
    Preprocess(#[from] PreprocessError),
    /// The encoder refused a batch (boxed: the encoder's error is large).
    #[error(transparent)]
    Encoder(Box<EncoderError>),
    /// A shard could not be serialised or parsed.
    #[error("{path}: safetensors: {message}")]
    Safetensors {
        /// The shard.
        path: PathBuf,
        /// The library's message.
        message: String,
    },
    /// Features of an unexpected shape (the encoder and its id disagree).
    #[error("encoder returned {got} values for a batch of {batch}, expected {expected} per image")]
    BadFeatures {
        /// Values returned.
        got: usize,
        /// Batch size.
        batch: usize,
        /// Expected values per image.
        expected: usize,
    },
    /// The encoder given to `fill` is not the one the cache was opened for.
    #[error("cache opened for encoder {cache:?} but filled with {encoder:?}")]
    WrongEncoder {
        /// The cache's id.
        cache: Box<EncoderId>,
        /// The encoder's id.
        encoder: Box<EncoderId>,
    },
    /// A batch size of zero.
    #[error("batch size must be at least 1")]
    ZeroBatch,
    /// Entries of different shapes in one `read_batch`.
    #[error("cannot batch features of shapes {0:?} and {1:?}")]
    ShapeMismatch(Vec<usize>, Vec<usize>),
    /// The dataset could not be read.
    #[error(transparent)]
    Data(#[from] adacrop_data::DataError),
}

impl From<EncoderError> for CacheError {
    fn from(e: EncoderError) -> Self {
        Self::Encoder(Box::new(e))
    }
}

/// Whether `e` is a file that does not exist (e.g. removed by another process meanwhile).
fn is_not_found(e: &CacheError) -> bool {
    matches!(e, CacheError::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound)
}

/// Remove `path`; one already gone (another process removed it first) is fine.
fn remove_if_present(path: &Path) -> Result<(), CacheError> {
    match std::fs::remove_file(path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(io_err(path)(e)),
        _ => Ok(()),
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> CacheError + '_ {
    move |source| CacheError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Storage precision of cached features (reads always return f32).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CacheDtype {
    /// IEEE half precision (the default: half the disk and read bandwidth).
    #[default]
    F16,
    /// IEEE single precision (bit-exact encoder output).
    F32,
}

impl CacheDtype {
    /// `f16` or `f32` (the folder name and the index's `dtype`).
    pub fn as_str(self) -> &'static str {
        match self {
            CacheDtype::F16 => "f16",
            CacheDtype::F32 => "f32",
        }
    }
    fn safetensors(self) -> Dtype {
        match self {
            CacheDtype::F16 => Dtype::F16,
            CacheDtype::F32 => Dtype::F32,
        }
    }
    fn bytes_per_value(self) -> usize {
        match self {
            CacheDtype::F16 => 2,
            CacheDtype::F32 => 4,
        }
    }
    fn encode(self, values: &[f32]) -> Vec<u8> {
        match self {
            CacheDtype::F16 => values
                .iter()
                .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
                .collect(),
            CacheDtype::F32 => values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }
    fn decode(self, bytes: &[u8]) -> Vec<f32> {
        match self {
            CacheDtype::F16 => bytes
                .chunks_exact(2)
                .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            CacheDtype::F32 => bytes
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
        }
    }
}

/// The key of one cached feature map.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct FeatureKey {
    /// Lowercase hex SHA-256 of the image file's bytes ([`content_hash`]).
    pub content_hash: String,
    /// Features of the horizontally mirrored image.
    pub flipped: bool,
}

impl FeatureKey {
    /// The key of an image file's features (reads and hashes the file).
    pub fn of_file(path: &Path, flipped: bool) -> Result<Self, CacheError> {
        Ok(Self {
            content_hash: hash_file(path)?,
            flipped,
        })
    }

    /// The safetensors tensor name: `<hash>.orig` or `<hash>.flip`.
    pub fn tensor_name(&self) -> String {
        format!(
            "{}.{}",
            self.content_hash,
            if self.flipped { "flip" } else { "orig" }
        )
    }

    /// Parse a tensor name written by [`FeatureKey::tensor_name`].
    pub fn from_tensor_name(name: &str) -> Option<Self> {
        let (hash, side) = name.rsplit_once('.')?;
        let flipped = match side {
            "orig" => false,
            "flip" => true,
            _ => return None,
        };
        let valid = hash.len() == 64
            && hash
                .bytes()
                .all(|b| b.is_ascii_hexdigit() && !b.is_ascii_uppercase());
        valid.then(|| Self {
            content_hash: hash.to_string(),
            flipped,
        })
    }
}

/// Lowercase hex SHA-256 of `bytes`.
pub fn content_hash(bytes: &[u8]) -> String {
    crate::hash::sha256_hex(bytes)
}

/// Lowercase hex SHA-256 of a file's bytes (streamed).
pub fn hash_file(path: &Path) -> Result<String, CacheError> {
    crate::hash::sha256_file(path).map_err(io_err(path))
}

/// Where the pixels of an entry to fill come from.
#[derive(Debug, Clone)]
pub enum ImageSource {
    /// An image already in memory.
    Image(RgbImage),
    /// An image file, decoded when (and only if) its features are missing.
    Path(PathBuf),
}

impl ImageSource {
    fn load(&self) -> Result<std::borrow::Cow<'_, RgbImage>, CacheError> {
        match self {
            ImageSource::Image(img) => Ok(std::borrow::Cow::Borrowed(img)),
            ImageSource::Path(path) => {
                let bytes = std::fs::read(path).map_err(io_err(path))?;
                let img = image::load_from_memory(&bytes).map_err(|e| CacheError::Image {
                    path: path.clone(),
                    message: e.to_string(),
                })?;
                Ok(std::borrow::Cow::Owned(img.into_rgb8()))
            }
        }
    }
}

/// Where one entry lives.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct IndexEntry {
    /// Shard file name (in the dtype folder).
    pub shard: String,
    /// Tensor name inside the shard.
    pub tensor: String,
    /// `[D, h, w]`.
    pub shape: Vec<usize>,
    /// Absolute byte offset of the tensor data in the shard file.
    pub offset: u64,
    /// Byte length of the tensor data.
    pub nbytes: u64,
}

/// The images of one dataset frame, by content hash (recorded by [`ensure_dataset_features`]).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameHashes {
    /// Hash of the left image file.
    pub left: String,
    /// Hash of the right image file (stereo frames).
    #[serde(default)]
    pub right: Option<String>,
}

/// The contents of `index.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheIndex {
    /// Always [`INDEX_FORMAT`].
    pub format: String,
    /// The encoder the features are from.
    pub encoder: EncoderId,
    /// Storage dtype of every tensor in this folder.
    pub dtype: CacheDtype,
    /// Entries by tensor name (`<hash>.orig` / `<hash>.flip`).
    pub entries: BTreeMap<String, IndexEntry>,
    /// Dataset frame id → image hashes (informational; for readers that start from frame ids).
    #[serde(default)]
    pub frames: BTreeMap<String, FrameHashes>,
}

/// A feature cache folder for one encoder id and dtype.
#[derive(Debug)]
pub struct FeatureCache {
    id: EncoderId,
    dtype: CacheDtype,
    dir: PathBuf,
    index: Mutex<CacheIndex>,
}

/// The environment variable that moves every dataset's default cache into one folder.
pub const CACHE_DIR_ENV: &str = "ADACROP_CACHE_DIR";

/// The cache root of a dataset: `$ADACROP_CACHE_DIR` when that is set and not empty (one cache
/// shared by every dataset, e.g. for datasets on read-only storage: entries are keyed by image
/// content, so datasets can share it), else `<dataset>/.adacrop-cache`.
pub fn default_cache_root(dataset_dir: &Path) -> PathBuf {
    match std::env::var_os(CACHE_DIR_ENV) {
        Some(dir) if !dir.is_empty() => PathBuf::from(dir),
        _ => dataset_dir.join(DEFAULT_CACHE_DIR),
    }
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Option<T>, CacheError> {
    match std::fs::read_to_string(path) {
        Ok(text) => serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| CacheError::Json {
                path: path.to_path_buf(),
                message: e.to_string(),
            }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(source) => Err(CacheError::Io {
            path: path.to_path_buf(),
            source,
        }),
    }
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), CacheError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| CacheError::Json {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    write_atomic(path, text.as_bytes()).map_err(io_err(path))
}

fn shard_number(name: &str) -> Option<u64> {
    name.strip_prefix("shard-")?
        .strip_suffix(".safetensors")?
        .parse()
        .ok()
}

/// A shard's tensors as listed by its safetensors header: `name -> (offset in the file, bytes)`.
type ShardHeader = HashMap<String, (u64, u64)>;

/// The tensors a shard's safetensors header lists, reading only the header.
fn shard_header(path: &Path) -> Result<ShardHeader, CacheError> {
    let bad = |message: String| CacheError::Safetensors {
        path: path.to_path_buf(),
        message,
    };
    let mut file = File::open(path).map_err(io_err(path))?;
    let mut len = [0u8; 8];
    file.read_exact(&mut len).map_err(io_err(path))?;
    let header_len = u64::from_le_bytes(len);
    let file_len = file.metadata().map_err(io_err(path))?.len();
    if header_len > file_len.saturating_sub(8) {
        return Err(bad(format!(
            "header of {header_len} bytes in a {file_len}-byte file"
        )));
    }
    let mut header = vec![0u8; header_len as usize];
    file.read_exact(&mut header).map_err(io_err(path))?;
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(&header).map_err(|e| bad(e.to_string()))?;
    let data_start = 8 + header_len;
    let mut tensors = HashMap::new();
    for (name, info) in header {
        if name == "__metadata__" {
            continue;
        }
        let offsets = info
            .get("data_offsets")
            .and_then(|o| o.as_array())
            .and_then(|o| Some((o.first()?.as_u64()?, o.get(1)?.as_u64()?)));
        match offsets {
            Some((start, end)) if start <= end => {
                tensors.insert(name, (data_start + start, end - start));
            }
            _ => return Err(bad(format!("tensor `{name}` has no valid data_offsets"))),
        }
    }
    Ok(tensors)
}

/// Parse a shard's safetensors header into index entries (tensors whose name is a feature key).
fn shard_entries(
    path: &Path,
    shard: &str,
    dtype: CacheDtype,
) -> Result<Vec<(String, IndexEntry)>, CacheError> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    entries_from_bytes(&bytes, path, shard, dtype)
}

/// Index entries of a serialised shard held in memory.
fn entries_from_bytes(
    bytes: &[u8],
    path: &Path,
    shard: &str,
    dtype: CacheDtype,
) -> Result<Vec<(String, IndexEntry)>, CacheError> {
    let st_err = |e: safetensors::SafeTensorError| CacheError::Safetensors {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let (header_len, metadata) = SafeTensors::read_metadata(bytes).map_err(st_err)?;
    let data_start = 8 + header_len as u64;
    let mut entries = Vec::new();
    for (name, info) in metadata.tensors() {
        if FeatureKey::from_tensor_name(&name).is_none() || info.dtype != dtype.safetensors() {
            continue;
        }
        let (start, end) = info.data_offsets;
        entries.push((
            name.clone(),
            IndexEntry {
                shard: shard.to_string(),
                tensor: name,
                shape: info.shape.clone(),
                offset: data_start + start as u64,
                nbytes: (end - start) as u64,
            },
        ));
    }
    entries.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(entries)
}

impl FeatureCache {
    /// Open (creating if needed) the cache of encoder `id` at `root/<id.slug()>/<dtype>`.
    ///
    /// Recovers from an interrupted run: removes stray temporary files, adopts complete shards
    /// the index does not list, and forgets entries whose shard is gone or truncated.
    pub fn open(root: &Path, id: &EncoderId, dtype: CacheDtype) -> Result<Self, CacheError> {
        let enc_dir = root.join(id.slug());
        let dir = enc_dir.join(dtype.as_str());
        std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        let id_path = enc_dir.join("encoder.json");
        match read_json::<EncoderId>(&id_path)? {
            Some(found) if &found != id => {
                return Err(CacheError::IdMismatch {
                    path: enc_dir,
                    expected: Box::new(id.clone()),
                    found: Box::new(found),
                });
            }
            Some(_) => {}
            None => write_json(&id_path, id)?,
        }
        let index_path = dir.join("index.json");
        let mut index = match read_json::<CacheIndex>(&index_path)? {
            Some(index) => {
                if index.format != INDEX_FORMAT || index.dtype != dtype {
                    return Err(CacheError::WrongIndex {
                        path: index_path,
                        found_format: index.format,
                        expected_format: INDEX_FORMAT.to_string(),
                        found_dtype: index.dtype.as_str().to_string(),
                        expected_dtype: dtype.as_str().to_string(),
                    });
                }
                if &index.encoder != id {
                    return Err(CacheError::IdMismatch {
                        path: index_path,
                        expected: Box::new(id.clone()),
                        found: Box::new(index.encoder),
                    });
                }
                index
            }
            None => CacheIndex {
                format: INDEX_FORMAT.to_string(),
                encoder: id.clone(),
                dtype,
                entries: BTreeMap::new(),
                frames: BTreeMap::new(),
            },
        };
        let mut changed = false;
        // Stray temporaries of a killed write (old ones only: a recent one may belong to a
        // writer in another process), and the shards on disk. An empty shard file is a name
        // another writer has reserved and not yet filled (see `write_shard`): left alone. A
        // file that another process renames or removes while this loop runs is skipped.
        let mut shards = BTreeMap::new();
        for entry in std::fs::read_dir(&dir).map_err(io_err(&dir))? {
            let entry = entry.map_err(io_err(&dir))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            let path = entry.path();
            let meta = match entry.metadata() {
                Ok(meta) => meta,
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
                Err(e) => return Err(io_err(&path)(e)),
            };
            // Stale only when provably old: a timestamp in the future (clock skew, a network
            // filesystem) is a write that may be in progress.
            let stale = meta
                .modified()
                .is_ok_and(|t| t.elapsed().is_ok_and(|age| age >= STALE_TEMPORARY));
            let temporary = name.starts_with('.') && name.contains(".tmp-");
            let shard = shard_number(&name).is_some();
            if temporary || (shard && meta.len() == 0) {
                // A stray temporary, or a reserved shard name its writer never filled.
                if stale {
                    remove_if_present(&path)?;
                }
            } else if shard {
                shards.insert(name, meta.len());
            }
        }
        // Entries whose shard is missing, too short, or does not hold that tensor at that
        // place (its header is checked: one entry can never read another's bytes). A header
        // that cannot be parsed (or a shard gone meanwhile) drops the shard's entries; any
        // other I/O error is an error, so that a passing fault never deletes a good shard.
        let listed: HashSet<&String> = index.entries.values().map(|e| &e.shard).collect();
        let mut headers: HashMap<String, Option<ShardHeader>> = HashMap::new();
        for shard in listed.into_iter().filter(|s| shards.contains_key(*s)) {
            let header = match shard_header(&dir.join(shard)) {
                Ok(header) => Some(header),
                Err(e) if is_not_found(&e) || matches!(e, CacheError::Safetensors { .. }) => None,
                Err(e) => return Err(e),
            };
            headers.insert(shard.clone(), header);
        }
        let before = index.entries.len();
        index.entries.retain(|_, e| {
            let (Some(&len), Some(Some(header))) = (shards.get(&e.shard), headers.get(&e.shard))
            else {
                return false;
            };
            e.offset + e.nbytes <= len && header.get(&e.tensor) == Some(&(e.offset, e.nbytes))
        });
        changed |= index.entries.len() != before;
        // Complete shards the index does not list (written, then killed before the index).
        let listed: HashSet<String> = index.entries.values().map(|e| e.shard.clone()).collect();
        for shard in shards.keys().filter(|s| !listed.contains(*s)) {
            let path = dir.join(shard);
            match shard_entries(&path, shard, dtype) {
                Ok(entries) => {
                    for (name, e) in entries {
                        index.entries.entry(name).or_insert(e);
                        changed = true;
                    }
                }
                Err(e) if is_not_found(&e) => {}
                // Unparseable: cannot come from an atomic write; remove it so it is recomputed.
                Err(CacheError::Safetensors { .. }) => remove_if_present(&path)?,
                Err(e) => return Err(e),
            }
        }
        if changed || !index_path.exists() {
            write_json(&index_path, &index)?;
        }
        Ok(Self {
            id: id.clone(),
            dtype,
            dir,
            index: Mutex::new(index),
        })
    }

    /// The encoder id the features are from.
    pub fn id(&self) -> &EncoderId {
        &self.id
    }

    /// The storage dtype.
    pub fn dtype(&self) -> CacheDtype {
        self.dtype
    }

    /// The folder holding `index.json` and the shards.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// How many entries are cached.
    pub fn len(&self) -> usize {
        self.lock().entries.len()
    }

    /// Whether nothing is cached.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, CacheIndex> {
        // A poisoned lock only means another thread panicked mid-update of the in-memory index;
        // the on-disk state is always consistent, so continue with what is there.
        self.index.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Whether features for `key` are cached.
    pub fn contains(&self, key: &FeatureKey) -> bool {
        self.lock().entries.contains_key(&key.tensor_name())
    }

    /// A copy of the index (e.g. to list entries).
    pub fn index(&self) -> CacheIndex {
        self.lock().clone()
    }

    /// Compute and store the features of every item whose key is missing, `batch` images per
    /// encoder call (and per shard). Returns how many entries it computed. Inputs are built on
    /// the default device.
    pub fn fill(
        &self,
        encoder: &dyn Encoder,
        items: &[(FeatureKey, ImageSource)],
        batch: usize,
        progress: &dyn Progress,
    ) -> Result<usize, CacheError> {
        if batch == 0 {
            return Err(CacheError::ZeroBatch);
        }
        if encoder.id() != self.id {
            return Err(CacheError::WrongEncoder {
                cache: Box::new(self.id.clone()),
                encoder: Box::new(encoder.id()),
            });
        }
        let mut seen = HashSet::new();
        let missing: Vec<&(FeatureKey, ImageSource)> = items
            .iter()
            .filter(|(key, _)| !self.contains(key) && seen.insert(key.clone()))
            .collect();
        progress.start(missing.len() as u64, "encoding");
        let device = crate::backend::default_device();
        let input_size = encoder.input_size();
        let (h, w) = (
            input_size.0 / crate::encoder::PATCH,
            input_size.1 / crate::encoder::PATCH,
        );
        let per = encoder.dim() * h * w;
        let mut last_rewrite = std::time::Instant::now();
        let chunks = missing.len().div_ceil(batch);
        for (c, chunk) in missing.chunks(batch).enumerate() {
            let images: Vec<std::borrow::Cow<'_, RgbImage>> = chunk
                .par_iter()
                .map(|(_, src)| src.load())
                .collect::<Result<_, _>>()?;
            let refs: Vec<(&RgbImage, bool)> = images
                .iter()
                .zip(chunk)
                .map(|(img, (key, _))| (img.as_ref(), key.flipped))
                .collect();
            let input = preprocess_items(&refs, input_size, &device)?;
            drop(images);
            let features = encoder.encode(input)?;
            let values: Vec<f32> = features
                .into_data()
                .try_into_vec_as::<f32>()
                .unwrap_or_default();
            if values.len() != per * chunk.len() {
                return Err(CacheError::BadFeatures {
                    got: values.len(),
                    batch: chunk.len(),
                    expected: per,
                });
            }
            let keys: Vec<FeatureKey> = chunk.iter().map(|(k, _)| k.clone()).collect();
            let rewrite = c + 1 == chunks || last_rewrite.elapsed() >= INDEX_REWRITE_INTERVAL;
            self.write_shard(&keys, &values, [encoder.dim(), h, w], rewrite)?;
            if rewrite {
                last_rewrite = std::time::Instant::now();
            }
            progress.inc(chunk.len() as u64);
        }
        progress.finish();
        Ok(missing.len())
    }

    /// Store precomputed features (`values` = `keys.len()` maps of `shape`, concatenated) as
    /// one new shard and index them.
    pub fn insert(
        &self,
        keys: &[FeatureKey],
        values: &[f32],
        shape: [usize; 3],
    ) -> Result<(), CacheError> {
        let per: usize = shape.iter().product();
        if values.len() != per * keys.len() {
            return Err(CacheError::BadFeatures {
                got: values.len(),
                batch: keys.len(),
                expected: per,
            });
        }
        self.write_shard(keys, values, shape, true)
    }

    /// Write one shard and index its entries in memory; with `rewrite_index` also rewrite
    /// `index.json` (which then lists every shard written so far).
    fn write_shard(
        &self,
        keys: &[FeatureKey],
        values: &[f32],
        shape: [usize; 3],
        rewrite_index: bool,
    ) -> Result<(), CacheError> {
        let per: usize = shape.iter().product();
        let blobs: Vec<(String, Vec<u8>)> = keys
            .iter()
            .zip(values.chunks(per))
            .map(|(k, v)| (k.tensor_name(), self.dtype.encode(v)))
            .collect();
        let mut index = self.lock();
        let mut next = std::fs::read_dir(&self.dir)
            .map_err(io_err(&self.dir))?
            .filter_map(|e| e.ok())
            .filter_map(|e| shard_number(&e.file_name().to_string_lossy()))
            .max()
            .unwrap_or(0)
            + 1;
        // Reserve the name by creating the file exclusively, so that a writer in another
        // process can never pick the same one; the complete shard then replaces the empty
        // file by an atomic rename.
        let (shard, path) = loop {
            let shard = format!("shard-{next:06}.safetensors");
            let path = self.dir.join(&shard);
            match std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&path)
            {
                Ok(_) => break (shard, path),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => next += 1,
                Err(e) => return Err(io_err(&path)(e)),
            }
        };
        let entries = match self.serialise_shard(&blobs, shape, &shard, &path) {
            Ok(entries) => entries,
            Err(e) => {
                // Give the reserved name back (the shard was not written).
                let _ = std::fs::remove_file(&path);
                return Err(e);
            }
        };
        for (name, entry) in entries {
            index.entries.insert(name, entry);
        }
        if rewrite_index {
            write_json(&self.dir.join("index.json"), &*index)?;
        }
        Ok(())
    }

    /// Serialise `blobs` atomically into the reserved shard file `path`; its index entries.
    fn serialise_shard(
        &self,
        blobs: &[(String, Vec<u8>)],
        shape: [usize; 3],
        shard: &str,
        path: &Path,
    ) -> Result<Vec<(String, IndexEntry)>, CacheError> {
        let st_err = |e: safetensors::SafeTensorError| CacheError::Safetensors {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        let views: Vec<(String, TensorView<'_>)> = blobs
            .iter()
            .map(|(name, bytes)| {
                TensorView::new(self.dtype.safetensors(), shape.to_vec(), bytes)
                    .map(|v| (name.clone(), v))
            })
            .collect::<Result<_, _>>()
            .map_err(st_err)?;
        // One metadata key only: the library writes its metadata map in the map's (random)
        // order, so a second key would make the bytes of equal shards differ from run to run.
        // (The encoder is the folder's `encoder.json`.)
        let info = HashMap::from([("format".to_string(), INDEX_FORMAT.to_string())]);
        let bytes = safetensors::tensor::serialize(views, Some(info)).map_err(st_err)?;
        let entries = entries_from_bytes(&bytes, path, shard, self.dtype)?;
        write_atomic(path, &bytes).map_err(io_err(path))?;
        Ok(entries)
    }

    /// Record dataset frame ids → image hashes in the index (merged with what is there).
    pub fn record_frames(&self, frames: &BTreeMap<String, FrameHashes>) -> Result<(), CacheError> {
        let mut index = self.lock();
        let before = index.frames.clone();
        index
            .frames
            .extend(frames.iter().map(|(k, v)| (k.clone(), v.clone())));
        if index.frames != before {
            write_json(&self.dir.join("index.json"), &*index)?;
        }
        Ok(())
    }

    /// Read one entry as f32 values with its shape `[D, h, w]` (streamed from its shard).
    pub fn read_values(&self, key: &FeatureKey) -> Result<(Vec<f32>, [usize; 3]), CacheError> {
        let entry = self
            .lock()
            .entries
            .get(&key.tensor_name())
            .cloned()
            .ok_or_else(|| CacheError::Missing {
                content_hash: key.content_hash.clone(),
                flipped: key.flipped,
            })?;
        let path = self.dir.join(&entry.shard);
        let mut file = File::open(&path).map_err(io_err(&path))?;
        file.seek(SeekFrom::Start(entry.offset))
            .map_err(io_err(&path))?;
        let mut bytes = vec![0u8; entry.nbytes as usize];
        file.read_exact(&mut bytes).map_err(io_err(&path))?;
        let values = self.dtype.decode(&bytes);
        let shape = match entry.shape.as_slice() {
            [d, h, w] if d * h * w * self.dtype.bytes_per_value() == bytes.len() => [*d, *h, *w],
            _ => {
                return Err(CacheError::Safetensors {
                    path,
                    message: format!(
                        "entry {} has shape {:?} and {} bytes",
                        entry.tensor,
                        entry.shape,
                        bytes.len()
                    ),
                });
            }
        };
        Ok((values, shape))
    }

    /// Read one entry.
    ///
    /// # Shapes
    /// - returns: `[D, h, w]` f32
    pub fn read(&self, key: &FeatureKey, device: &Device) -> Result<Tensor<3>, CacheError> {
        let (values, shape) = self.read_values(key)?;
        Ok(Tensor::from_data(TensorData::new(values, shape), device))
    }

    /// Read several entries as one batch (read in parallel).
    ///
    /// # Shapes
    /// - returns: `[N, D, h, w]` f32, in the order of `keys`
    pub fn read_batch(
        &self,
        keys: &[FeatureKey],
        device: &Device,
    ) -> Result<Tensor<4>, CacheError> {
        let parts: Vec<(Vec<f32>, [usize; 3])> = keys
            .par_iter()
            .map(|k| self.read_values(k))
            .collect::<Result<_, _>>()?;
        let shape = parts.first().map(|p| p.1).unwrap_or([0, 0, 0]);
        if let Some(bad) = parts.iter().find(|p| p.1 != shape) {
            return Err(CacheError::ShapeMismatch(shape.to_vec(), bad.1.to_vec()));
        }
        let mut values = Vec::with_capacity(parts.len() * shape.iter().product::<usize>());
        for (v, _) in parts {
            values.extend(v);
        }
        Ok(Tensor::from_data(
            TensorData::new(values, [keys.len(), shape[0], shape[1], shape[2]]),
            device,
        ))
    }
}

/// Options of [`ensure_dataset_features_with`].
#[derive(Debug, Clone)]
pub struct EnsureOptions {
    /// Cache root (default: [`default_cache_root`] of the dataset).
    pub root: Option<PathBuf>,
    /// Storage dtype.
    pub dtype: CacheDtype,
    /// Also cache the features of the horizontally flipped images.
    pub flips: bool,
    /// Images per encoder call.
    pub batch: usize,
}

impl Default for EnsureOptions {
    fn default() -> Self {
        Self {
            root: None,
            dtype: CacheDtype::F16,
            flips: true,
            batch: 16,
        }
    }
}

/// The result of [`ensure_dataset_features`]: the open cache, each frame's image hashes, and
/// how many entries were computed now vs found cached.
#[derive(Debug)]
pub struct DatasetFeatures {
    /// The cache (read features from it with [`FeatureKey`]s built from `frames`).
    pub cache: FeatureCache,
    /// Frame id → image content hashes.
    pub frames: BTreeMap<String, FrameHashes>,
    /// Entries computed by this call.
    pub computed: usize,
    /// Entries that were already cached.
    pub present: usize,
}

impl DatasetFeatures {
    /// The key of a frame's left (`right = false`) or right image, flipped or not.
    pub fn key(&self, frame_id: &str, right: bool, flipped: bool) -> Option<FeatureKey> {
        let hashes = self.frames.get(frame_id)?;
        let hash = if right {
            hashes.right.clone()?
        } else {
            hashes.left.clone()
        };
        Some(FeatureKey {
            content_hash: hash,
            flipped,
        })
    }
}

/// Make sure the features of the left and right images of `frames` (and of their mirror
/// images when `flips`) are in the dataset's default cache (f16, batches of 16).
pub fn ensure_dataset_features(
    dataset_dir: &Path,
    frames: &[Frame],
    encoder: &dyn Encoder,
    flips: bool,
    progress: &dyn Progress,
) -> Result<DatasetFeatures, CacheError> {
    let options = EnsureOptions {
        flips,
        ..EnsureOptions::default()
    };
    ensure_dataset_features_with(dataset_dir, frames, encoder, &options, progress)
}

/// A frame's id, its left image's path and content hash, and its right image's (if any).
type HashedFrame = (String, PathBuf, String, Option<(PathBuf, String)>);

/// [`ensure_dataset_features`] with explicit options.
pub fn ensure_dataset_features_with(
    dataset_dir: &Path,
    frames: &[Frame],
    encoder: &dyn Encoder,
    options: &EnsureOptions,
    progress: &dyn Progress,
) -> Result<DatasetFeatures, CacheError> {
    let root = options
        .root
        .clone()
        .unwrap_or_else(|| default_cache_root(dataset_dir));
    let cache = FeatureCache::open(&root, &encoder.id(), options.dtype)?;
    progress.start(frames.len() as u64, "hashing");
    let hashed: Vec<HashedFrame> = frames
        .par_iter()
        .map(|frame| {
            let left = Dataset::image_path(dataset_dir, &frame.left);
            let left_hash = hash_file(&left)?;
            let right = match &frame.right {
                Some(r) => {
                    let path = Dataset::image_path(dataset_dir, r);
                    let hash = hash_file(&path)?;
                    Some((path, hash))
                }
                None => None,
            };
            progress.inc(1);
            Ok((frame.id.clone(), left, left_hash, right))
        })
        .collect::<Result<_, CacheError>>()?;
    progress.finish();
    let mut items = Vec::new();
    let mut map = BTreeMap::new();
    for (id, left, left_hash, right) in hashed {
        let mut images = vec![(left, left_hash.clone())];
        if let Some(r) = &right {
            images.push(r.clone());
        }
        for (path, hash) in images {
            for flipped in [false, true] {
                if flipped && !options.flips {
                    continue;
                }
                items.push((
                    FeatureKey {
                        content_hash: hash.clone(),
                        flipped,
                    },
                    ImageSource::Path(path.clone()),
                ));
            }
        }
        map.insert(
            id,
            FrameHashes {
                left: left_hash,
                right: right.map(|r| r.1),
            },
        );
    }
    let unique: HashSet<&FeatureKey> = items.iter().map(|(k, _)| k).collect();
    let total = unique.len();
    let computed = cache.fill(encoder, &items, options.batch, progress)?;
    cache.record_frames(&map)?;
    Ok(DatasetFeatures {
        cache,
        frames: map,
        computed,
        present: total - computed,
    })
}
