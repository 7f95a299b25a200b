//! ROS 1 bags (`.bag`, format version 2.0), read record by record.
//!
//! A bag is the line `#ROSBAG V2.0\n` and then records, each a `u32` header length, a header
//! of fields (`u32` length, `name=value`), a `u32` data length and the data. The header's `op`
//! field says what the record is: the bag header (`0x03`: where the index starts), chunks
//! (`0x05`: connection and message-data records, possibly compressed), the index-data records
//! after each chunk (`0x04`), and, at the index position, the connection records (`0x07`: topic
//! and message type) and one chunk-info record per chunk (`0x06`: message counts per
//! connection). Message-data records (`0x02`) carry their connection and receive time.
//!
//! The topic list and counts come from the index section; a bag without one (an unfinished
//! recording) is scanned. Messages are streamed one chunk at a time, in file order. Only
//! uncompressed chunks are read: `bz2` and `lz4` chunks are a [`BagError::Ros1Compressed`].

use std::collections::{BTreeMap, HashMap};
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::ops::ControlFlow;
use std::path::Path;

use crate::bag::{BagMessage, FileIndex, ReadOutcome, TopicInfo, Truncation, Visitor, file_name};
use crate::error::BagError;

const MAGIC: &[u8] = b"#ROSBAG V2.0\n";
const OP_MESSAGE: u8 = 0x02;
const OP_BAG_HEADER: u8 = 0x03;
const OP_CHUNK: u8 = 0x05;
const OP_CHUNK_INFO: u8 = 0x06;
const OP_CONNECTION: u8 = 0x07;

/// The largest record header read (connection headers hold the message definition).
const MAX_HEADER: u64 = 64 << 20;

/// The fields of a record header (or of a connection record's data).
#[derive(Debug, Default)]
struct Fields(Vec<(String, Vec<u8>)>);

impl Fields {
    fn parse(buf: &[u8]) -> Result<Self, String> {
        let mut out = Vec::new();
        let mut i = 0usize;
        while i < buf.len() {
            let len = le_u32(buf, i).ok_or("a header field's length is cut")? as usize;
            i += 4;
            let field = i
                .checked_add(len)
                .and_then(|end| buf.get(i..end))
                .ok_or_else(|| format!("a header field of {len} bytes runs past its header"))?;
            let eq = field
                .iter()
                .position(|&b| b == b'=')
                .ok_or("a header field has no `=`")?;
            out.push((
                String::from_utf8_lossy(&field[..eq]).into_owned(),
                field[eq + 1..].to_vec(),
            ));
            i += len;
        }
        Ok(Self(out))
    }

    fn get(&self, name: &str) -> Option<&[u8]> {
        self.0
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_slice())
    }

    fn op(&self) -> Option<u8> {
        match self.get("op") {
            Some(&[op]) => Some(op),
            _ => None,
        }
    }

    fn u32(&self, name: &str) -> Option<u32> {
        self.get(name)
            .filter(|v| v.len() == 4)
            .and_then(|v| le_u32(v, 0))
    }

    fn u64(&self, name: &str) -> Option<u64> {
        let v = self.get(name).filter(|v| v.len() == 8)?;
        let mut b = [0u8; 8];
        b.copy_from_slice(v);
        Some(u64::from_le_bytes(b))
    }

    /// A ROS 1 time (`u32` seconds, `u32` nanoseconds) in nanoseconds.
    fn time(&self, name: &str) -> Option<u64> {
        let v = self.get(name).filter(|v| v.len() == 8)?;
        time_ns(v, 0)
    }

    fn text(&self, name: &str) -> Option<String> {
        self.get(name)
            .map(|v| String::from_utf8_lossy(v).into_owned())
    }
}

fn le_u32(buf: &[u8], at: usize) -> Option<u32> {
    let b = buf.get(at..at.checked_add(4)?)?;
    Some(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
}

fn time_ns(buf: &[u8], at: usize) -> Option<u64> {
    let sec = le_u32(buf, at)?;
    let nsec = le_u32(buf, at.checked_add(4)?)?;
    Some(u64::from(sec) * 1_000_000_000 + u64::from(nsec))
}

/// ROS 1's `package/Type` as ROS 2 names it, `package/msg/Type`.
fn ros2_type_name(ros1: &str) -> String {
    match ros1.split_once('/') {
        Some((package, name)) if !package.is_empty() && !name.is_empty() && !name.contains('/') => {
            format!("{package}/msg/{name}")
        }
        _ => ros1.to_string(),
    }
}

/// One top-level record; `data` is read for the records used and left empty for the others.
#[derive(Debug)]
struct Record {
    op: u8,
    fields: Fields,
    data: Vec<u8>,
    /// The file ended inside the data: `data` holds what there was.
    cut: bool,
}

/// The bag header record's fields.
#[derive(Debug, Clone, Copy)]
struct BagHeader {
    index_pos: u64,
    conn_count: u32,
    chunk_count: u32,
}

/// Reads the records of a bag file in order.
struct Records {
    file: BufReader<std::fs::File>,
    pos: u64,
    size: u64,
}

impl Records {
    /// Open a bag, check its version line and read its bag header record.
    fn open(path: &Path) -> Result<(Self, BagHeader), BagError> {
        let io = |source| BagError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = std::fs::File::open(path).map_err(io)?;
        let size = file.metadata().map_err(io)?.len();
        let mut records = Self {
            file: BufReader::with_capacity(1 << 20, file),
            pos: 0,
            size,
        };
        let bad = |message: String| BagError::Ros1 {
            file: file_name(path),
            message,
        };
        let mut magic = [0u8; MAGIC.len()];
        if records.exact(&mut magic).is_err() || magic != MAGIC {
            return Err(bad("no `#ROSBAG V2.0` line at the start".into()));
        }
        let header = match records.next() {
            Some(Ok(r)) if r.op == OP_BAG_HEADER => r,
            Some(Ok(r)) => {
                return Err(bad(format!(
                    "the first record is op {:#04x}, not the bag header (0x03)",
                    r.op
                )));
            }
            Some(Err(detail)) => return Err(bad(format!("bag header unreadable: {detail}"))),
            None => {
                return Err(bad(
                    "no bag header record (the file ends after its first line)".into(),
                ));
            }
        };
        let header = BagHeader {
            index_pos: header.fields.u64("index_pos").unwrap_or(0),
            conn_count: header.fields.u32("conn_count").unwrap_or(0),
            chunk_count: header.fields.u32("chunk_count").unwrap_or(0),
        };
        Ok((records, header))
    }

    fn exact(&mut self, buf: &mut [u8]) -> Result<(), String> {
        let at = self.pos;
        self.file.read_exact(buf).map_err(|e| {
            if e.kind() == std::io::ErrorKind::UnexpectedEof {
                format!("the file ends inside the record at byte {at}")
            } else {
                format!("read error at byte {at}: {e}")
            }
        })?;
        self.pos += buf.len() as u64;
        Ok(())
    }

    fn u32(&mut self) -> Result<u32, String> {
        let mut b = [0u8; 4];
        self.exact(&mut b)?;
        Ok(u32::from_le_bytes(b))
    }

    fn seek(&mut self, pos: u64) -> Result<(), String> {
        self.file
            .seek(SeekFrom::Start(pos))
            .map_err(|e| format!("cannot seek to byte {pos}: {e}"))?;
        self.pos = pos;
        Ok(())
    }

    /// The next record, `None` at the end of the file, or what is wrong with it.
    fn next(&mut self) -> Option<Result<Record, String>> {
        if self.pos >= self.size {
            return None;
        }
        Some(self.record())
    }

    fn record(&mut self) -> Result<Record, String> {
        let at = self.pos;
        let header_len = u64::from(self.u32()?);
        if header_len > MAX_HEADER || header_len > self.size.saturating_sub(self.pos) {
            return Err(format!(
                "the record at byte {at} has a {header_len}-byte header, past the end of the file"
            ));
        }
        let mut header = vec![0u8; header_len as usize];
        self.exact(&mut header)?;
        let fields = Fields::parse(&header).map_err(|e| format!("the record at byte {at}: {e}"))?;
        let op = fields
            .op()
            .ok_or_else(|| format!("the record at byte {at} has no `op` field"))?;
        let data_len = u64::from(self.u32()?);
        let left = self.size.saturating_sub(self.pos);
        let cut = data_len > left;
        let data = if matches!(op, OP_MESSAGE | OP_CHUNK | OP_CHUNK_INFO | OP_CONNECTION) {
            let mut data = vec![0u8; data_len.min(left) as usize];
            self.exact(&mut data)?;
            data
        } else {
            let skip = data_len.min(left);
            let skip = i64::try_from(skip).map_err(|_| "record too large".to_string())?;
            self.file
                .seek_relative(skip)
                .map_err(|e| format!("cannot skip the record at byte {at}: {e}"))?;
            self.pos += skip as u64;
            Vec::new()
        };
        Ok(Record {
            op,
            fields,
            data,
            cut,
        })
    }
}

/// The records inside an uncompressed chunk's data, in order.
struct Inner<'a> {
    data: &'a [u8],
    at: usize,
}

impl<'a> Iterator for Inner<'a> {
    type Item = Result<(Fields, &'a [u8]), String>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.at >= self.data.len() {
            return None;
        }
        let start = self.at;
        let cut = || format!("a record {start} bytes into a chunk is cut");
        let item = (|| {
            let header_len = le_u32(self.data, start).ok_or_else(cut)? as usize;
            let h0 = start + 4;
            let h1 = h0.checked_add(header_len).ok_or_else(cut)?;
            let header = self.data.get(h0..h1).ok_or_else(cut)?;
            let fields = Fields::parse(header)?;
            let data_len = le_u32(self.data, h1).ok_or_else(cut)? as usize;
            let d0 = h1 + 4;
            let d1 = d0.checked_add(data_len).ok_or_else(cut)?;
            let data = self.data.get(d0..d1).ok_or_else(cut)?;
            self.at = d1;
            Ok((fields, data))
        })();
        if item.is_err() {
            self.at = self.data.len();
        }
        Some(item)
    }
}

/// A chunk's records, or the typed error for a compression that is not read.
fn chunk_records<'a>(path: &Path, record: &'a Record) -> Result<Inner<'a>, BagError> {
    match record.fields.text("compression").as_deref() {
        Some("none") | None => Ok(Inner {
            data: &record.data,
            at: 0,
        }),
        Some(compression) => Err(BagError::Ros1Compressed {
            file: file_name(path),
            compression: compression.to_string(),
        }),
    }
}

/// A connection record's id, topic and (ROS 2 style) type.
fn connection(fields: &Fields, data: &[u8]) -> Option<(u32, String, String)> {
    let id = fields.u32("conn")?;
    let info = Fields::parse(data).unwrap_or_default();
    let topic = fields.text("topic").or_else(|| info.text("topic"))?;
    let type_name = info
        .text("type")
        .map(|t| ros2_type_name(&t))
        .unwrap_or_default();
    Some((id, topic, type_name))
}

/// A message-data record's connection and receive time.
fn message(fields: &Fields) -> Option<(u32, u64)> {
    Some((fields.u32("conn")?, fields.time("time")?))
}

/// Topics of the connections, with their counts.
fn topics_of(
    connections: &BTreeMap<u32, (String, String)>,
    counts: Option<&HashMap<u32, u64>>,
) -> Vec<TopicInfo> {
    let mut topics: BTreeMap<String, TopicInfo> = BTreeMap::new();
    for (id, (topic, type_name)) in connections {
        let count = counts.map(|c| c.get(id).copied().unwrap_or(0));
        match topics.get_mut(topic) {
            Some(t) => t.count = t.count.zip(count).map(|(a, b)| a + b),
            None => {
                topics.insert(
                    topic.clone(),
                    TopicInfo {
                        name: topic.clone(),
                        type_name: type_name.clone(),
                        serialization: "ros1".into(),
                        count,
                    },
                );
            }
        }
    }
    topics.into_values().collect()
}

/// The index section (connections and chunk infos at `index_pos`), when it is whole.
fn index_section(records: &mut Records, header: BagHeader) -> Option<FileIndex> {
    if header.index_pos < MAGIC.len() as u64 || header.index_pos >= records.size {
        return None;
    }
    records.seek(header.index_pos).ok()?;
    let mut connections = BTreeMap::new();
    let mut counts: HashMap<u32, u64> = HashMap::new();
    let mut start: Option<u64> = None;
    let mut chunks = 0u32;
    while let Some(record) = records.next() {
        let record = record.ok()?;
        if record.cut {
            return None;
        }
        match record.op {
            OP_CONNECTION => {
                let (id, topic, type_name) = connection(&record.fields, &record.data)?;
                connections.insert(id, (topic, type_name));
            }
            OP_CHUNK_INFO => {
                chunks += 1;
                if let Some(t) = record.fields.time("start_time") {
                    start = Some(start.map_or(t, |s| s.min(t)));
                }
                for pair in record.data.chunks_exact(8) {
                    let (conn, n) = (le_u32(pair, 0)?, le_u32(pair, 4)?);
                    *counts.entry(conn).or_insert(0) += u64::from(n);
                }
            }
            _ => return None,
        }
    }
    if connections.len() != header.conn_count as usize || chunks != header.chunk_count {
        return None;
    }
    Some(FileIndex {
        topics: topics_of(&connections, Some(&counts)),
        start_ns: start,
        note: None,
    })
}

/// The file's topics, counts and start time: from the index section, or by scanning the
/// records when it is missing or damaged.
pub(crate) fn index(path: &Path) -> Result<FileIndex, BagError> {
    let (mut records, header) = Records::open(path)?;
    if let Some(index) = index_section(&mut records, header) {
        return Ok(index);
    }
    let (mut records, _) = Records::open(path)?;
    let mut connections = BTreeMap::new();
    let mut counts: HashMap<u32, u64> = HashMap::new();
    let mut start: Option<u64> = None;
    let mut on = |fields: &Fields, data: &[u8]| match fields.op() {
        Some(OP_CONNECTION) => {
            if let Some((id, topic, type_name)) = connection(fields, data) {
                connections.entry(id).or_insert((topic, type_name));
            }
        }
        Some(OP_MESSAGE) => {
            if let Some((conn, t)) = message(fields) {
                *counts.entry(conn).or_insert(0) += 1;
                start = Some(start.map_or(t, |s| s.min(t)));
            }
        }
        _ => {}
    };
    while let Some(Ok(record)) = records.next() {
        match record.op {
            OP_CHUNK => {
                for inner in chunk_records(path, &record)? {
                    let Ok((fields, data)) = inner else { break };
                    on(&fields, data);
                }
            }
            OP_CONNECTION | OP_MESSAGE if !record.cut => on(&record.fields, &record.data),
            _ => {}
        }
        if record.cut {
            break;
        }
    }
    Ok(FileIndex {
        topics: topics_of(&connections, Some(&counts)),
        start_ns: start,
        note: Some(format!(
            "{} has no readable index (an unfinished or cut recording): scanned it for its topics",
            file_name(path)
        )),
    })
}

/// The state of one read.
struct Reading<'t, 'v, 'w> {
    topics: &'t [&'t str],
    visit: &'v mut Visitor<'w>,
    /// Connection id: index of its topic in `topics`, if chosen.
    connections: HashMap<u32, Option<usize>>,
    outcome: ReadOutcome,
}

impl Reading<'_, '_, '_> {
    /// Handle a connection or message-data record.
    fn record(&mut self, fields: &Fields, data: &[u8]) -> Result<ControlFlow<()>, BagError> {
        match fields.op() {
            Some(OP_CONNECTION) => {
                if let Some((id, topic, _)) = connection(fields, data) {
                    let chosen = self.topics.iter().position(|t| *t == topic);
                    self.connections.insert(id, chosen);
                }
            }
            Some(OP_MESSAGE) => {
                let Some((conn, time)) = message(fields) else {
                    return Ok(ControlFlow::Continue(()));
                };
                let Some(Some(topic)) = self.connections.get(&conn).copied() else {
                    return Ok(ControlFlow::Continue(()));
                };
                self.outcome.messages += 1;
                return (self.visit)(BagMessage {
                    topic,
                    log_time_ns: time,
                    data,
                });
            }
            _ => {}
        }
        Ok(ControlFlow::Continue(()))
    }
}

/// Stream the messages of `topics` (by name) to `visit`, in file order.
pub(crate) fn read(
    path: &Path,
    topics: &[&str],
    visit: &mut Visitor<'_>,
) -> Result<ReadOutcome, BagError> {
    let (mut records, header) = Records::open(path)?;
    // What the index section promises for the chosen topics, when it is whole (a bag damaged
    // in the middle still has it; a cut one has lost it with its end).
    let first = records.pos;
    let expected = index_section(&mut records, header).and_then(|index| {
        let counts: Vec<u64> = index
            .topics
            .iter()
            .filter(|t| topics.contains(&t.name.as_str()))
            .filter_map(|t| t.count)
            .collect();
        (!counts.is_empty()).then(|| counts.iter().sum())
    });
    records.seek(first).map_err(|message| BagError::Ros1 {
        file: file_name(path),
        message,
    })?;
    let mut reading = Reading {
        topics,
        visit,
        connections: HashMap::new(),
        outcome: ReadOutcome::default(),
    };
    let mut damage: Option<String> = None;
    'records: while let Some(record) = records.next() {
        let record = match record {
            Ok(r) => r,
            Err(detail) => {
                damage = Some(detail);
                break;
            }
        };
        let flow = match record.op {
            OP_CHUNK => {
                let mut flow = ControlFlow::Continue(());
                for inner in chunk_records(path, &record)? {
                    match inner {
                        Ok((fields, data)) => {
                            flow = reading.record(&fields, data)?;
                            if flow.is_break() {
                                break;
                            }
                        }
                        Err(detail) => {
                            damage = Some(detail);
                            break 'records;
                        }
                    }
                }
                flow
            }
            OP_CONNECTION | OP_MESSAGE if !record.cut => {
                reading.record(&record.fields, &record.data)?
            }
            _ => ControlFlow::Continue(()),
        };
        if flow.is_break() {
            reading.outcome.stopped = true;
            break;
        }
        if record.cut {
            damage = Some(format!(
                "the file ends inside a record (op {:#04x}) at byte {}",
                record.op, records.pos
            ));
            break;
        }
    }
    let mut outcome = reading.outcome;
    if let Some(detail) = damage {
        outcome.truncated.push(Truncation {
            file: file_name(path),
            detail: format!("unreadable from here on ({detail})"),
            messages_read: outcome.messages,
            messages_expected: expected,
            bytes: Some((records.pos.min(records.size), records.size)),
        });
    }
    Ok(outcome)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn field(name: &str, value: &[u8]) -> Vec<u8> {
        let mut out = ((name.len() + 1 + value.len()) as u32)
            .to_le_bytes()
            .to_vec();
        out.extend_from_slice(name.as_bytes());
        out.push(b'=');
        out.extend_from_slice(value);
        out
    }

    #[test]
    fn header_fields_parse_and_bad_ones_are_errors() -> Result<(), String> {
        let mut buf = field("op", &[OP_MESSAGE]);
        buf.extend(field("conn", &3u32.to_le_bytes()));
        let mut time = 2u32.to_le_bytes().to_vec();
        time.extend_from_slice(&5u32.to_le_bytes());
        buf.extend(field("time", &time));
        buf.extend(field("topic", b"/a=b"));
        let f = Fields::parse(&buf)?;
        assert_eq!(f.op(), Some(OP_MESSAGE));
        assert_eq!(f.u32("conn"), Some(3));
        assert_eq!(f.time("time"), Some(2_000_000_005));
        assert_eq!(f.text("topic").as_deref(), Some("/a=b"));
        assert_eq!(f.u64("conn"), None);
        assert!(Fields::parse(&[9, 0, 0, 0, b'a']).is_err());
        assert!(Fields::parse(&[1, 0, 0, 0, b'a']).is_err());
        assert!(Fields::parse(&[1, 0]).is_err());
        Ok(())
    }

    #[test]
    fn ros1_type_names_read_as_ros2() {
        assert_eq!(ros2_type_name("sensor_msgs/Image"), "sensor_msgs/msg/Image");
        assert_eq!(ros2_type_name("sensor_msgs/msg/Imu"), "sensor_msgs/msg/Imu");
        assert_eq!(ros2_type_name("weird"), "weird");
    }

    #[test]
    fn chunk_records_stop_at_a_cut_record() {
        let mut data = Vec::new();
        let header = field("op", &[OP_MESSAGE]);
        data.extend_from_slice(&(header.len() as u32).to_le_bytes());
        data.extend_from_slice(&header);
        data.extend_from_slice(&2u32.to_le_bytes());
        data.extend_from_slice(&[1, 2]);
        data.extend_from_slice(&(header.len() as u32).to_le_bytes());
        data.extend_from_slice(&header[..3]);
        let items: Vec<_> = Inner { data: &data, at: 0 }.collect();
        assert_eq!(items.len(), 2);
        assert!(matches!(&items[0], Ok((_, d)) if *d == [1, 2]));
        assert!(items[1].is_err());
    }
}
