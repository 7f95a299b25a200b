//! rosbag2 MCAP files (profile `ros2`: schemas `ros2msg`, messages `cdr`), read with the `mcap`
//! crate: the topic list from the summary section, messages streamed chunk by chunk.

use std::cell::Cell;
use std::collections::{BTreeMap, HashMap};
use std::io::{BufReader, Read, Seek};
use std::ops::ControlFlow;
use std::path::Path;
use std::rc::Rc;

use ::mcap::sans_io::summary_reader::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};

use crate::bag::{BagMessage, FileIndex, ReadOutcome, TopicInfo, Truncation, Visitor, file_name};
use crate::error::BagError;

fn open(path: &Path) -> Result<(std::fs::File, u64), BagError> {
    let io = |source| BagError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = std::fs::File::open(path).map_err(io)?;
    let size = file.metadata().map_err(io)?.len();
    Ok((file, size))
}

/// The summary section, or `None` when the file has none (an unfinished or cut recording).
fn summary(path: &Path) -> Result<Option<::mcap::Summary>, BagError> {
    let (mut file, size) = open(path)?;
    let mut reader =
        SummaryReader::new_with_options(SummaryReaderOptions::default().with_file_size(size));
    while let Some(event) = reader.next_event() {
        let Ok(event) = event else {
            return Ok(None);
        };
        let step = match event {
            SummaryReadEvent::ReadRequest(n) => {
                file.read(reader.insert(n)).map(|k| reader.notify_read(k))
            }
            SummaryReadEvent::SeekRequest(to) => file.seek(to).map(|p| reader.notify_seeked(p)),
        };
        if step.is_err() {
            return Ok(None);
        }
    }
    Ok(reader.finish())
}

/// The file's topics, counts and start time: from the summary, or by scanning the messages
/// when there is none.
pub(crate) fn index(path: &Path) -> Result<FileIndex, BagError> {
    if let Some(summary) = summary(path)? {
        let mut topics: BTreeMap<String, TopicInfo> = BTreeMap::new();
        let counts = summary.stats.as_ref().map(|s| &s.channel_message_counts);
        for (id, channel) in &summary.channels {
            let count = counts.map(|c| c.get(id).copied().unwrap_or(0));
            add_topic(&mut topics, channel, count);
        }
        return Ok(FileIndex {
            topics: topics.into_values().collect(),
            start_ns: summary
                .stats
                .as_ref()
                .filter(|s| s.message_count > 0)
                .map(|s| s.message_start_time),
            note: None,
        });
    }
    // No summary: scan the messages once for channels, counts and the start time.
    let (file, _) = open(path)?;
    let mut topics: BTreeMap<String, TopicInfo> = BTreeMap::new();
    let mut start: Option<u64> = None;
    let mut damaged = false;
    for message in ::mcap::io::MessageReader::new(BufReader::new(file)) {
        let Ok(message) = message else {
            damaged = true;
            break;
        };
        start = Some(start.map_or(message.log_time, |s: u64| s.min(message.log_time)));
        add_topic(&mut topics, &message.channel, Some(1));
    }
    if !damaged && topics.is_empty() {
        // Neither a summary nor a readable record: report the reader's own error.
        let (file, _) = open(path)?;
        if let Some(Err(source)) = ::mcap::io::MessageReader::new(BufReader::new(file)).next() {
            return Err(BagError::Mcap {
                file: file_name(path),
                source,
            });
        }
    }
    Ok(FileIndex {
        topics: topics.into_values().collect(),
        start_ns: start,
        note: Some(format!(
            "{} has no summary section (an unfinished or cut recording): scanned it for its topics",
            file_name(path)
        )),
    })
}

fn add_topic(
    topics: &mut BTreeMap<String, TopicInfo>,
    channel: &::mcap::Channel<'_>,
    count: Option<u64>,
) {
    match topics.get_mut(&channel.topic) {
        Some(t) => t.count = t.count.zip(count).map(|(a, b)| a + b),
        None => {
            topics.insert(
                channel.topic.clone(),
                TopicInfo {
                    name: channel.topic.clone(),
                    type_name: channel
                        .schema
                        .as_ref()
                        .map_or_else(String::new, |s| s.name.clone()),
                    serialization: channel.message_encoding.clone(),
                    count,
                },
            );
        }
    }
}

/// Counts the bytes read through it.
struct Counting<R> {
    inner: R,
    count: Rc<Cell<u64>>,
}

impl<R: Read> Read for Counting<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.count.set(self.count.get() + n as u64);
        Ok(n)
    }
}

/// Stream the messages of `topics` (by name) to `visit`.
pub(crate) fn read(
    path: &Path,
    topics: &[&str],
    visit: &mut Visitor<'_>,
) -> Result<ReadOutcome, BagError> {
    let (file, size) = open(path)?;
    let count = Rc::new(Cell::new(0u64));
    let source = Counting {
        inner: BufReader::with_capacity(1 << 20, file),
        count: Rc::clone(&count),
    };
    let mut wanted: HashMap<u16, Option<usize>> = HashMap::new();
    let mut outcome = ReadOutcome::default();
    for message in ::mcap::io::MessageReader::new(source) {
        let message = match message {
            Ok(m) => m,
            Err(e) => {
                outcome.truncated.push(Truncation {
                    file: file_name(path),
                    detail: format!("unreadable from here on ({e})"),
                    messages_read: outcome.messages,
                    messages_expected: None,
                    bytes: Some((count.get().min(size), size)),
                });
                break;
            }
        };
        let channel = &message.channel;
        let topic = *wanted
            .entry(channel.id)
            .or_insert_with(|| topics.iter().position(|t| *t == channel.topic));
        let Some(topic) = topic else { continue };
        outcome.messages += 1;
        let flow = visit(BagMessage {
            topic,
            log_time_ns: message.log_time,
            data: &message.data,
        })?;
        if flow == ControlFlow::Break(()) {
            outcome.stopped = true;
            break;
        }
    }
    Ok(outcome)
}
