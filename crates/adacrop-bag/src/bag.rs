//! Opening a rosbag2 bag — a folder (`metadata.yaml` and its files), a single `.mcap` file or a
//! single `.db3` file — or a ROS 1 `.bag` file, listing its topics and streaming the messages of chosen topics.
//!
//! Messages are handed to a visitor one at a time, in the order the storage keeps them (receive
//! time); nothing but the current message (MCAP, ROS 1: its chunk) is held in memory. A file that ends
//! early or is corrupt part-way yields the messages before the damage and a [`Truncation`].

use std::collections::BTreeMap;
use std::fmt;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use crate::error::BagError;
use crate::{mcap, ros1, sqlite};

/// The storage format of one bag file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Storage {
    /// MCAP (rosbag2's default since Iron).
    Mcap,
    /// sqlite3 (`.db3`, rosbag2's default before Iron).
    Sqlite3,
    /// A ROS 1 bag (`.bag`, format version 2.0).
    Ros1,
}

impl Storage {
    /// The rosbag2 storage identifier (`ros1` for a ROS 1 bag).
    pub fn as_str(&self) -> &'static str {
        match self {
            Storage::Mcap => "mcap",
            Storage::Sqlite3 => "sqlite3",
            Storage::Ros1 => "ros1",
        }
    }
}

/// One topic of a bag.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicInfo {
    /// The topic name.
    pub name: String,
    /// The message type, e.g. `sensor_msgs/msg/Image` (ROS 1's `sensor_msgs/Image` is given
    /// in this form too).
    pub type_name: String,
    /// The serialisation format (`cdr` for ROS 2, `ros1` for a ROS 1 bag).
    pub serialization: String,
    /// Messages on the topic, when the bag's index says (MCAP summary, sqlite3 count).
    pub count: Option<u64>,
}

impl fmt::Display for TopicInfo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.count {
            Some(n) => write!(f, "{} ({}, {n} messages)", self.name, self.type_name),
            None => write!(f, "{} ({})", self.name, self.type_name),
        }
    }
}

/// One message handed to a visitor.
#[derive(Debug, Clone, Copy)]
pub struct BagMessage<'a> {
    /// Index of its topic in the list given to [`Bag::read`].
    pub topic: usize,
    /// Receive time, nanoseconds.
    pub log_time_ns: u64,
    /// The serialised message (CDR, or ROS 1 serialisation from a ROS 1 bag).
    pub data: &'a [u8],
}

/// Where a damaged or unfinished file stopped being readable.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Truncation {
    /// The file's name.
    pub file: String,
    /// What went wrong there.
    pub detail: String,
    /// Messages of the chosen topics read from that file before the damage.
    pub messages_read: u64,
    /// Messages of the chosen topics the file's index promised, when it has one.
    pub messages_expected: Option<u64>,
    /// Bytes read before the damage and the file's size (MCAP).
    pub bytes: Option<(u64, u64)>,
}

impl fmt::Display for Truncation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}: {}; read {} messages",
            self.file, self.detail, self.messages_read
        )?;
        if let Some(n) = self.messages_expected {
            write!(f, " of {n}")?;
        }
        if let Some((read, total)) = self.bytes {
            let share = if total > 0 {
                100.0 * read as f64 / total as f64
            } else {
                0.0
            };
            write!(f, " ({read} of {total} bytes, {share:.1} %, were readable)")?;
        }
        Ok(())
    }
}

/// What a read produced.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ReadOutcome {
    /// Messages handed to the visitor.
    pub messages: u64,
    /// Files that stopped early.
    pub truncated: Vec<Truncation>,
    /// Whether the visitor stopped the read.
    pub stopped: bool,
}

/// A visitor of messages: `Break` stops the read.
pub type Visitor<'v> = dyn FnMut(BagMessage<'_>) -> Result<ControlFlow<()>, BagError> + 'v;

/// An opened bag: its files, topics and start time.
#[derive(Debug, Clone)]
pub struct Bag {
    files: Vec<(PathBuf, Storage)>,
    topics: Vec<TopicInfo>,
    start_ns: Option<u64>,
    notes: Vec<String>,
}

impl Bag {
    /// Open a bag folder, `.mcap`, `.db3` or ROS 1 `.bag` file and read its topic list (from the index; an
    /// MCAP file without a summary is scanned once).
    pub fn open(path: &Path) -> Result<Self, BagError> {
        let files = bag_files(path)?;
        let mut topics: BTreeMap<String, TopicInfo> = BTreeMap::new();
        let mut start_ns: Option<u64> = None;
        let mut notes = Vec::new();
        for (file, storage) in &files {
            let index = match storage {
                Storage::Mcap => mcap::index(file)?,
                Storage::Sqlite3 => sqlite::index(file)?,
                Storage::Ros1 => ros1::index(file)?,
            };
            if let Some(note) = index.note {
                notes.push(note);
            }
            start_ns = match (start_ns, index.start_ns) {
                (Some(a), Some(b)) => Some(a.min(b)),
                (a, b) => a.or(b),
            };
            for t in index.topics {
                match topics.get_mut(&t.name) {
                    Some(known) => {
                        known.count = known.count.zip(t.count).map(|(a, b)| a + b);
                    }
                    None => {
                        topics.insert(t.name.clone(), t);
                    }
                }
            }
        }
        Ok(Self {
            files,
            topics: topics.into_values().collect(),
            start_ns,
            notes,
        })
    }

    /// The bag's topics, by name.
    pub fn topics(&self) -> &[TopicInfo] {
        &self.topics
    }

    /// One topic, if the bag has it.
    pub fn topic(&self, name: &str) -> Option<&TopicInfo> {
        self.topics.iter().find(|t| t.name == name)
    }

    /// The storage of the bag's files (the first file's, for a folder).
    pub fn storage(&self) -> Storage {
        self.files.first().map_or(Storage::Mcap, |(_, s)| *s)
    }

    /// The bag's files, in reading order.
    pub fn files(&self) -> impl Iterator<Item = &Path> {
        self.files.iter().map(|(p, _)| p.as_path())
    }

    /// The earliest receive time in the bag (what `ros2 bag info` calls its start), when the
    /// index gives it.
    pub fn start_ns(&self) -> Option<u64> {
        self.start_ns
    }

    /// Remarks made while opening (e.g. an MCAP file without summary that was scanned).
    pub fn notes(&self) -> &[String] {
        &self.notes
    }

    /// Stream the messages of `topics` to `visit`, file by file in storage order.
    pub fn read(&self, topics: &[&str], visit: &mut Visitor<'_>) -> Result<ReadOutcome, BagError> {
        let mut outcome = ReadOutcome::default();
        for (file, storage) in &self.files {
            let part = match storage {
                Storage::Mcap => mcap::read(file, topics, visit)?,
                Storage::Sqlite3 => sqlite::read(file, topics, visit)?,
                Storage::Ros1 => ros1::read(file, topics, visit)?,
            };
            outcome.messages += part.messages;
            outcome.truncated.extend(part.truncated);
            if part.stopped {
                outcome.stopped = true;
                break;
            }
        }
        Ok(outcome)
    }
}

/// What one file's index says.
#[derive(Debug, Clone, Default)]
pub(crate) struct FileIndex {
    pub topics: Vec<TopicInfo>,
    pub start_ns: Option<u64>,
    pub note: Option<String>,
}

/// A file's name for messages.
pub(crate) fn file_name(path: &Path) -> String {
    path.file_name().map_or_else(
        || path.display().to_string(),
        |n| n.to_string_lossy().into(),
    )
}

const MCAP_MAGIC: &[u8] = b"\x89MCAP0\r\n";
const SQLITE_MAGIC: &[u8] = b"SQLite format 3\0";
const ROS1_MAGIC: &[u8] = b"#ROSBAG V2.0\n";

/// The files of a bag and their storage.
fn bag_files(path: &Path) -> Result<Vec<(PathBuf, Storage)>, BagError> {
    let meta = std::fs::metadata(path).map_err(|source| BagError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    if meta.is_dir() {
        return folder_files(path);
    }
    Ok(vec![(path.to_path_buf(), file_storage(path)?)])
}

/// The storage of one file, from its first bytes.
fn file_storage(path: &Path) -> Result<Storage, BagError> {
    use std::io::Read;
    let mut head = [0u8; 16];
    let mut file = std::fs::File::open(path).map_err(|source| BagError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut n = 0;
    while n < head.len() {
        match file.read(&mut head[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(source) => {
                return Err(BagError::Io {
                    path: path.to_path_buf(),
                    source,
                });
            }
        }
    }
    let head = &head[..n];
    if head.starts_with(MCAP_MAGIC) {
        Ok(Storage::Mcap)
    } else if head.starts_with(SQLITE_MAGIC) {
        Ok(Storage::Sqlite3)
    } else if head.starts_with(ROS1_MAGIC) {
        Ok(Storage::Ros1)
    } else if head.starts_with(b"#ROSBAG V") || path.extension().is_some_and(|e| e == "bag") {
        let version = head
            .strip_prefix(b"#ROSBAG V")
            .map(|v| String::from_utf8_lossy(v.split(|&b| b == b'\n').next().unwrap_or(v)))
            .map_or_else(
                || "no `#ROSBAG V2.0` line".to_string(),
                |v| format!("version {v}"),
            );
        Err(BagError::Ros1 {
            file: file_name(path),
            message: format!("{version}; only version 2.0 bags are read"),
        })
    } else {
        Err(BagError::NotABag {
            reason: format!(
                "{} is neither MCAP, sqlite3 nor a ROS 1 bag ({} bytes, starting {:02x?})",
                file_name(path),
                n,
                head
            ),
        })
    }
}

/// The files of a rosbag2 folder: those `metadata.yaml` lists, else every `.mcap` / `.db3`
/// file in it, by name.
fn folder_files(dir: &Path) -> Result<Vec<(PathBuf, Storage)>, BagError> {
    let meta = dir.join("metadata.yaml");
    let listed = match std::fs::read_to_string(&meta) {
        Ok(text) => relative_file_paths(&text),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
        Err(source) => return Err(BagError::Io { path: meta, source }),
    };
    let names: Vec<PathBuf> = if listed.is_empty() {
        let entries = std::fs::read_dir(dir).map_err(|source| BagError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let mut names: Vec<PathBuf> = entries
            .filter_map(Result::ok)
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|e| e == "mcap" || e == "db3"))
            .collect();
        names.sort_by_key(|p| split_order(p));
        names
    } else {
        listed.iter().map(|rel| dir.join(rel)).collect()
    };
    if names.is_empty() {
        return Err(BagError::NotABag {
            reason: format!(
                "folder {} has no metadata.yaml file list and no .mcap or .db3 file",
                dir.display()
            ),
        });
    }
    names
        .into_iter()
        .map(|p| {
            if !p.exists() {
                return Err(BagError::Metadata {
                    message: format!("lists {}, which is not in the folder", file_name(&p)),
                });
            }
            let storage = file_storage(&p)?;
            Ok((p, storage))
        })
        .collect()
}

/// Sort key of a split bag's file: rosbag2 names them `<name>_<n>.<ext>`.
fn split_order(path: &Path) -> (String, u64, String) {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    match stem.rsplit_once('_') {
        Some((base, n)) if n.parse::<u64>().is_ok() => {
            (base.to_string(), n.parse().unwrap_or(0), stem.clone())
        }
        _ => (stem.clone(), 0, stem),
    }
}

/// The `relative_file_paths` list of a rosbag2 `metadata.yaml` (a block sequence of plain or
/// quoted scalars); the rest of the file is not needed.
fn relative_file_paths(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut in_list: Option<usize> = None;
    for line in text.lines() {
        let indent = line.len() - line.trim_start().len();
        let trimmed = line.trim();
        if let Some(key_indent) = in_list {
            if let Some(item) = trimmed.strip_prefix("- ")
                && indent >= key_indent
            {
                out.push(item.trim().trim_matches(['"', '\'']).to_string());
                continue;
            }
            if trimmed.is_empty() {
                continue;
            }
            in_list = None;
        }
        if let Some(rest) = trimmed.strip_prefix("relative_file_paths:") {
            let rest = rest.trim();
            if let Some(inline) = rest.strip_prefix('[').and_then(|r| r.strip_suffix(']')) {
                out.extend(
                    inline
                        .split(',')
                        .map(|s| s.trim().trim_matches(['"', '\'']).to_string())
                        .filter(|s| !s.is_empty()),
                );
            } else {
                in_list = Some(indent);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metadata_file_lists_block_and_flow() {
        let text = "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n  \
                    relative_file_paths:\n    - run_0.mcap\n    - \"run_1.mcap\"\n  duration:\n    \
                    nanoseconds: 5\n";
        assert_eq!(relative_file_paths(text), vec!["run_0.mcap", "run_1.mcap"]);
        let flow = "  relative_file_paths: [a_0.db3, 'a_1.db3']\n";
        assert_eq!(relative_file_paths(flow), vec!["a_0.db3", "a_1.db3"]);
        assert!(relative_file_paths("version: 5\n").is_empty());
    }

    #[test]
    fn split_files_sort_numerically() {
        let mut names: Vec<PathBuf> = ["r_10.mcap", "r_2.mcap", "r_0.mcap"]
            .iter()
            .map(PathBuf::from)
            .collect();
        names.sort_by_key(|p| split_order(p));
        assert_eq!(names[0], PathBuf::from("r_0.mcap"));
        assert_eq!(names[2], PathBuf::from("r_10.mcap"));
    }
}
