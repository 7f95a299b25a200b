//! rosbag2 sqlite3 files (`.db3`): tables `topics(id, name, type, serialization_format, ...)`
//! and `messages(id, topic_id, timestamp, data)`, read row by row with `rusqlite`.

use std::ops::ControlFlow;
use std::path::Path;

use rusqlite::{Connection, OpenFlags};

use crate::bag::{BagMessage, FileIndex, ReadOutcome, TopicInfo, Truncation, Visitor, file_name};
use crate::error::BagError;

fn connect(path: &Path) -> Result<Connection, BagError> {
    Connection::open_with_flags(
        path,
        OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )
    .map_err(|source| BagError::Sqlite {
        file: file_name(path),
        source,
    })
}

fn err(path: &Path) -> impl Fn(rusqlite::Error) -> BagError + '_ {
    move |source| BagError::Sqlite {
        file: file_name(path),
        source,
    }
}

/// Topic ids, names, types and formats of the `topics` table.
fn topic_rows(conn: &Connection, path: &Path) -> Result<Vec<(i64, TopicInfo)>, BagError> {
    let mut stmt = conn
        .prepare("SELECT id, name, type, serialization_format FROM topics ORDER BY name")
        .map_err(err(path))?;
    let rows = stmt
        .query_map([], |row| {
            Ok((
                row.get::<_, i64>(0)?,
                TopicInfo {
                    name: row.get(1)?,
                    type_name: row.get(2)?,
                    serialization: row.get(3)?,
                    count: None,
                },
            ))
        })
        .map_err(err(path))?;
    rows.collect::<Result<Vec<_>, _>>().map_err(err(path))
}

/// The file's topics with their message counts, and its first receive time. A file whose
/// message table cannot be counted (damaged) lists its topics without counts.
pub(crate) fn index(path: &Path) -> Result<FileIndex, BagError> {
    let conn = connect(path)?;
    let mut topics = topic_rows(&conn, path)?;
    let counted: Result<Vec<(i64, i64)>, rusqlite::Error> = conn
        .prepare("SELECT topic_id, COUNT(*) FROM messages GROUP BY topic_id")
        .and_then(|mut stmt| {
            stmt.query_map([], |row| Ok((row.get(0)?, row.get(1)?)))?
                .collect()
        });
    let start: Option<i64> = conn
        .query_row("SELECT MIN(timestamp) FROM messages", [], |row| row.get(0))
        .ok()
        .flatten();
    let note = match counted {
        Ok(counts) => {
            for (id, t) in &mut topics {
                t.count = Some(
                    counts
                        .iter()
                        .find(|(c, _)| c == id)
                        .map_or(0, |(_, n)| u64::try_from(*n).unwrap_or(0)),
                );
            }
            None
        }
        Err(e) => Some(format!(
            "{}: messages cannot be counted ({e})",
            file_name(path)
        )),
    };
    Ok(FileIndex {
        topics: topics.into_iter().map(|(_, t)| t).collect(),
        start_ns: start.and_then(|s| u64::try_from(s).ok()),
        note,
    })
}

/// Stream the messages of `topics` (by name) in receive-time order to `visit`.
pub(crate) fn read(
    path: &Path,
    topics: &[&str],
    visit: &mut Visitor<'_>,
) -> Result<ReadOutcome, BagError> {
    let conn = connect(path)?;
    let ids: Vec<(i64, usize, Option<u64>)> = index_ids(&conn, path, topics)?;
    let mut outcome = ReadOutcome::default();
    if ids.is_empty() {
        return Ok(outcome);
    }
    let expected: Option<u64> = ids.iter().map(|(_, _, n)| *n).sum();
    let list = ids
        .iter()
        .map(|(id, _, _)| id.to_string())
        .collect::<Vec<_>>()
        .join(",");
    let sql = format!(
        "SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({list}) \
         ORDER BY timestamp, id"
    );
    let truncated = |detail: String, read: u64| Truncation {
        file: file_name(path),
        detail,
        messages_read: read,
        messages_expected: expected,
        bytes: None,
    };
    let mut stmt = match conn.prepare(&sql) {
        Ok(s) => s,
        Err(e) => {
            outcome
                .truncated
                .push(truncated(format!("messages unreadable ({e})"), 0));
            return Ok(outcome);
        }
    };
    let mut rows = match stmt.query([]) {
        Ok(r) => r,
        Err(e) => {
            outcome
                .truncated
                .push(truncated(format!("messages unreadable ({e})"), 0));
            return Ok(outcome);
        }
    };
    loop {
        let row = match rows.next() {
            Ok(Some(row)) => row,
            Ok(None) => break,
            Err(e) => {
                outcome.truncated.push(truncated(
                    format!("unreadable from here on ({e})"),
                    outcome.messages,
                ));
                break;
            }
        };
        let parsed = (|| {
            let topic_id: i64 = row.get(0)?;
            let stamp: i64 = row.get(1)?;
            let data = row.get_ref(2)?.as_blob()?;
            Ok::<_, rusqlite::Error>((topic_id, stamp, data))
        })();
        let (topic_id, stamp, data) = match parsed {
            Ok(p) => p,
            Err(e) => {
                outcome
                    .truncated
                    .push(truncated(format!("damaged row ({e})"), outcome.messages));
                break;
            }
        };
        let Some(&(_, topic, _)) = ids.iter().find(|(id, _, _)| *id == topic_id) else {
            continue;
        };
        outcome.messages += 1;
        let flow = visit(BagMessage {
            topic,
            log_time_ns: u64::try_from(stamp).unwrap_or(0),
            data,
        })?;
        if flow == ControlFlow::Break(()) {
            outcome.stopped = true;
            break;
        }
    }
    if outcome.truncated.is_empty()
        && !outcome.stopped
        && let Some(n) = expected
        && outcome.messages < n
    {
        outcome.truncated.push(truncated(
            "fewer messages readable than the table counts".to_string(),
            outcome.messages,
        ));
    }
    Ok(outcome)
}

/// `(topic_id, index in topics, count)` of each wanted topic present in the file.
fn index_ids(
    conn: &Connection,
    path: &Path,
    topics: &[&str],
) -> Result<Vec<(i64, usize, Option<u64>)>, BagError> {
    let rows = topic_rows(conn, path)?;
    let mut out = Vec::new();
    for (id, t) in rows {
        if let Some(i) = topics.iter().position(|w| *w == t.name) {
            let count: Option<u64> = conn
                .query_row(
                    "SELECT COUNT(*) FROM messages WHERE topic_id = ?1",
                    [id],
                    |row| row.get::<_, i64>(0),
                )
                .ok()
                .and_then(|n| u64::try_from(n).ok());
            out.push((id, i, count));
        }
    }
    Ok(out)
}
