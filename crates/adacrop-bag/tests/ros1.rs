//! Import of ROS 1 bags (format version 2.0): the synthetic recordings of `common`, their
//! messages re-serialised for ROS 1 and written by a small bag writer here (chunks, connection,
//! message-data, index-data and chunk-info records); a cut bag, a compressed one, and a bag
//! written by the Python package rosbags (`tests/fixtures/rosbags-ros1.bag`).

mod common;

use std::collections::BTreeMap;
use std::path::Path;

use adacrop_bag::messages::{self, CameraInfo, CompressedImage, Image, Imu, Wire};
use adacrop_bag::{Bag, BagError, Storage, import};
use adacrop_data::{Dataset, NoProgress};
use approx::assert_relative_eq;
use common::*;
use image::RgbImage;

fn frames() -> &'static [(RgbImage, RgbImage)] {
    static FRAMES: std::sync::OnceLock<Vec<(RgbImage, RgbImage)>> = std::sync::OnceLock::new();
    FRAMES.get_or_init(|| render_frames(6).unwrap_or_default())
}

/// A common message (CDR) re-serialised for ROS 1, with its ROS 1 type name.
fn to_ros1(m: &Msg) -> Result<(String, Vec<u8>), Box<dyn std::error::Error>> {
    let data = match m.type_name {
        messages::IMAGE => Image::decode(&m.data)?.encode_as(Wire::Ros1, true),
        messages::COMPRESSED_IMAGE => CompressedImage::decode(&m.data)?.encode_as(Wire::Ros1, true),
        messages::CAMERA_INFO => CameraInfo::decode(&m.data)?.encode_as(Wire::Ros1, true),
        messages::IMU => Imu::decode(&m.data)?.encode_as(Wire::Ros1, true),
        other => return Err(format!("no ROS 1 form for {other}").into()),
    };
    Ok((m.type_name.replace("/msg/", "/"), data))
}

fn field(name: &str, value: &[u8]) -> Vec<u8> {
    let mut out = u32::try_from(name.len() + 1 + value.len())
        .unwrap_or(u32::MAX)
        .to_le_bytes()
        .to_vec();
    out.extend_from_slice(name.as_bytes());
    out.push(b'=');
    out.extend_from_slice(value);
    out
}

fn record(out: &mut Vec<u8>, header: &[Vec<u8>], data: &[u8]) {
    let header: Vec<u8> = header.concat();
    out.extend_from_slice(&(header.len() as u32).to_le_bytes());
    out.extend_from_slice(&header);
    out.extend_from_slice(&(data.len() as u32).to_le_bytes());
    out.extend_from_slice(data);
}

fn time(ns: u64) -> Vec<u8> {
    let mut t = ((ns / 1_000_000_000) as u32).to_le_bytes().to_vec();
    t.extend_from_slice(&((ns % 1_000_000_000) as u32).to_le_bytes());
    t
}

fn connection(out: &mut Vec<u8>, id: u32, topic: &str, type_name: &str) {
    let data = [
        field("topic", topic.as_bytes()),
        field("type", type_name.as_bytes()),
        field("md5sum", b"*"),
        field("message_definition", b""),
    ]
    .concat();
    record(
        out,
        &[
            field("op", &[0x07]),
            field("conn", &id.to_le_bytes()),
            field("topic", topic.as_bytes()),
        ],
        &data,
    );
}

/// Write `msgs` as a ROS 1 bag of chunks of about `chunk_bytes` each, their records marked
/// with `compression` (their data is left uncompressed whatever it says).
fn write_ros1(path: &Path, msgs: &[Msg], chunk_bytes: usize, compression: &str) -> TestResult {
    let mut conns: BTreeMap<String, (u32, String)> = BTreeMap::new();
    let mut out = b"#ROSBAG V2.0\n".to_vec();
    let header_at = out.len();
    let bag_header = |out: &mut Vec<u8>, index_pos: u64, conns: u32, chunks: u32| {
        let mut rec = Vec::new();
        let header = [
            field("op", &[0x03]),
            field("index_pos", &index_pos.to_le_bytes()),
            field("conn_count", &conns.to_le_bytes()),
            field("chunk_count", &chunks.to_le_bytes()),
        ];
        let len = header.iter().map(Vec::len).sum::<usize>();
        record(&mut rec, &header, &vec![b' '; 4096 - len - 8]);
        out.splice(
            header_at..header_at + rec.len().min(out.len() - header_at),
            rec,
        );
    };
    bag_header(&mut out, 0, 0, 0);
    // Chunk infos: position, start, end, per connection counts.
    let mut infos: Vec<(u64, u64, u64, BTreeMap<u32, u32>)> = Vec::new();
    let mut pending = msgs.iter().peekable();
    while pending.peek().is_some() {
        let mut chunk = Vec::new();
        let mut in_chunk: BTreeMap<u32, Vec<(u64, u32)>> = BTreeMap::new();
        let (mut start, mut end) = (u64::MAX, 0u64);
        while chunk.len() < chunk_bytes
            && let Some(m) = pending.next()
        {
            let (type_name, data) = to_ros1(m)?;
            let next = conns.len() as u32;
            let (id, _) = conns
                .entry(m.topic.clone())
                .or_insert_with(|| (next, type_name.clone()))
                .clone();
            if !in_chunk.contains_key(&id) {
                connection(&mut chunk, id, &m.topic, &type_name);
            }
            in_chunk
                .entry(id)
                .or_default()
                .push((m.log_ns, chunk.len() as u32));
            record(
                &mut chunk,
                &[
                    field("op", &[0x02]),
                    field("conn", &id.to_le_bytes()),
                    field("time", &time(m.log_ns)),
                ],
                &data,
            );
            start = start.min(m.log_ns);
            end = end.max(m.log_ns);
        }
        let pos = out.len() as u64;
        record(
            &mut out,
            &[
                field("op", &[0x05]),
                field("compression", compression.as_bytes()),
                field("size", &(chunk.len() as u32).to_le_bytes()),
            ],
            &chunk,
        );
        for (id, entries) in &in_chunk {
            let mut data = Vec::new();
            for (t, offset) in entries {
                data.extend(time(*t));
                data.extend_from_slice(&offset.to_le_bytes());
            }
            record(
                &mut out,
                &[
                    field("op", &[0x04]),
                    field("ver", &1u32.to_le_bytes()),
                    field("conn", &id.to_le_bytes()),
                    field("count", &(entries.len() as u32).to_le_bytes()),
                ],
                &data,
            );
        }
        let counts = in_chunk
            .iter()
            .map(|(id, e)| (*id, e.len() as u32))
            .collect();
        infos.push((pos, start, end, counts));
    }
    let index_pos = out.len() as u64;
    for (topic, (id, type_name)) in &conns {
        connection(&mut out, *id, topic, type_name);
    }
    for (pos, start, end, counts) in &infos {
        let mut data = Vec::new();
        for (id, n) in counts {
            data.extend_from_slice(&id.to_le_bytes());
            data.extend_from_slice(&n.to_le_bytes());
        }
        record(
            &mut out,
            &[
                field("op", &[0x06]),
                field("ver", &1u32.to_le_bytes()),
                field("chunk_pos", &pos.to_le_bytes()),
                field("start_time", &time(*start)),
                field("end_time", &time(*end)),
                field("count", &(counts.len() as u32).to_le_bytes()),
            ],
            &data,
        );
    }
    bag_header(&mut out, index_pos, conns.len() as u32, infos.len() as u32);
    std::fs::write(path, out)?;
    Ok(())
}

/// The written dataset: rig, pixel-exact images at the right stamps, roll.
fn check_dataset(out: &Path) -> Result<Dataset, Box<dyn std::error::Error>> {
    let dataset = Dataset::load(out)?;
    assert_eq!(dataset.rig, test_rig());
    for lf in &dataset.load_all_frames(out, &NoProgress)? {
        let stamp = lf.frame.stamp_ns.ok_or("no stamp")?;
        assert_eq!((stamp - T0_NS) % FRAME_NS, 0, "stamp {stamp}");
        let i = ((stamp - T0_NS) / FRAME_NS) as usize;
        let (l, r) = &frames()[i];
        let right = lf.right.as_ref().ok_or("no right image")?;
        assert!(lf.left == *l && *right == *r, "frame {i} differs");
    }
    for f in &dataset.frames {
        let t = f.stamp_ns.unwrap_or(0) - T0_NS;
        let roll = f.imu_roll_deg.unwrap_or(f64::NAN);
        assert_relative_eq!(roll, roll_deg_at(t), epsilon = 1e-6);
    }
    Ok(dataset)
}

#[test]
fn ros1_bag_imports_rgb8_and_png_pixel_exact_with_rig_roll_and_stamps() -> TestResult {
    for encoding in [Encoding::Raw("rgb8", 0), Encoding::Png] {
        let dir = tempfile::tempdir()?;
        let rec = Recording {
            encoding,
            ..Recording::default()
        };
        let bag = dir.path().join("rec.bag");
        let msgs = rec.messages(frames());
        write_ros1(&bag, &msgs, 20_000, "none")?;
        let opened = Bag::open(&bag)?;
        assert_eq!(opened.storage(), Storage::Ros1);
        assert!(opened.notes().is_empty(), "{:?}", opened.notes());
        let left = opened.topic(LEFT).ok_or("no left topic")?;
        let image_type = if encoding == Encoding::Png {
            messages::COMPRESSED_IMAGE
        } else {
            messages::IMAGE
        };
        assert_eq!(
            (left.type_name.as_str(), left.serialization.as_str()),
            (image_type, "ros1")
        );
        assert_eq!(left.count, Some(6));
        let info = opened.topic(LEFT_INFO).ok_or("no camera_info")?;
        assert_eq!(
            (info.type_name.as_str(), info.count),
            (messages::CAMERA_INFO, Some(1))
        );
        assert_eq!(opened.start_ns(), msgs.iter().map(|m| m.log_ns).min());

        let spec = spec(dir.path(), bag)?;
        let s = import(&spec, &NoProgress)?;
        assert_eq!(s.storage, Storage::Ros1);
        assert_eq!((s.written, s.images), (6, (6, 6)));
        assert!(s.truncated.is_empty(), "{}", s.report());
        assert_eq!(s.roll_known, 6);
        let dataset = check_dataset(&spec.out)?;
        let stamps: Vec<i64> = dataset.frames.iter().filter_map(|f| f.stamp_ns).collect();
        let expected: Vec<i64> = (0..6).map(|i| T0_NS + i * FRAME_NS).collect();
        assert_eq!(stamps, expected);
    }
    Ok(())
}

#[test]
fn a_cut_ros1_bag_imports_what_is_readable_and_reports_truncation() -> TestResult {
    let dir = tempfile::tempdir()?;
    let bag = dir.path().join("rec.bag");
    write_ros1(
        &bag,
        &Recording::default().messages(frames()),
        20_000,
        "none",
    )?;
    let bytes = std::fs::read(&bag)?;
    std::fs::write(&bag, &bytes[..bytes.len() * 3 / 5])?;
    let opened = Bag::open(&bag)?;
    assert!(
        opened
            .notes()
            .iter()
            .any(|n| n.contains("has no readable index")),
        "{:?}",
        opened.notes()
    );
    let spec = spec(dir.path(), bag)?;
    let s = import(&spec, &NoProgress)?;
    assert!(s.written >= 1 && s.written < 6, "{}", s.written);
    assert_eq!(s.truncated.len(), 1);
    let report = s.report();
    assert!(
        report.contains("truncated: rec.bag: unreadable from here on") && report.contains("bytes"),
        "{report}"
    );
    check_dataset(&spec.out)?;
    Ok(())
}

/// Set the first inner record's header length of the `n`-th chunk (0-based) of a ROS 1 bag to
/// an impossible value: the chunk is damaged, the index section at the end stays whole.
fn damage_chunk(bytes: &mut [u8], n: usize) -> TestResult {
    let u32_at = |b: &[u8], at: usize| -> Result<usize, Box<dyn std::error::Error>> {
        let four: [u8; 4] = b.get(at..at + 4).ok_or("short")?.try_into()?;
        Ok(u32::from_le_bytes(four) as usize)
    };
    let mut pos = b"#ROSBAG V2.0\n".len();
    let mut seen = 0;
    while pos < bytes.len() {
        let header_len = u32_at(bytes, pos)?;
        let header = bytes.get(pos + 4..pos + 4 + header_len).ok_or("short")?;
        let is_chunk = header.windows(4).any(|w| w == b"op=\x05");
        let data_at = pos + 4 + header_len;
        let data_len = u32_at(bytes, data_at)?;
        if is_chunk {
            if seen == n {
                bytes[data_at + 4..data_at + 8].copy_from_slice(&u32::MAX.to_le_bytes());
                return Ok(());
            }
            seen += 1;
        }
        pos = data_at + 4 + data_len;
    }
    Err(format!("no chunk {n}").into())
}

#[test]
fn a_ros1_bag_damaged_in_the_middle_says_how_many_messages_its_index_promised() -> TestResult {
    let dir = tempfile::tempdir()?;
    let bag = dir.path().join("rec.bag");
    let recording = Recording::default().messages(frames());
    write_ros1(&bag, &recording, 20_000, "none")?;
    let mut bytes = std::fs::read(&bag)?;
    damage_chunk(&mut bytes, 1)?;
    std::fs::write(&bag, &bytes)?;
    let spec = spec(dir.path(), bag)?;
    let s = import(&spec, &NoProgress)?;
    assert_eq!(s.truncated.len(), 1, "{}", s.report());
    let t = &s.truncated[0];
    // The index promises every message of the chosen topics, more than the damaged read got,
    // and no more than the recording holds.
    let chosen = t.messages_expected.ok_or("no expected count")?;
    assert!(t.messages_read < chosen, "{t}");
    assert!(chosen <= recording.len() as u64, "{t}");
    assert!(
        s.report().contains(&format!(" of {chosen}")),
        "{}",
        s.report()
    );
    Ok(())
}

#[test]
fn compressed_chunks_are_a_clear_error() -> TestResult {
    for compression in ["bz2", "lz4"] {
        let dir = tempfile::tempdir()?;
        let bag = dir.path().join("rec.bag");
        write_ros1(
            &bag,
            &Recording::default().messages(frames()),
            20_000,
            compression,
        )?;
        let msg = import(&spec(dir.path(), bag)?, &NoProgress)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            msg.contains(&format!("{compression}-compressed chunks"))
                && msg.contains("rosbag decompress rec.bag"),
            "{msg}"
        );
        assert!(!dir.path().join("out").exists());
    }
    Ok(())
}

#[test]
fn other_versions_and_empty_bags_are_errors() -> TestResult {
    let dir = tempfile::tempdir()?;
    let old = dir.path().join("old.bag");
    std::fs::write(&old, "#ROSBAG V1.2\n")?;
    let msg = Bag::open(&old)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(
        msg.contains("old.bag: ROS 1 bag: version 1.2; only version 2.0 bags are read"),
        "{msg}"
    );
    let empty = dir.path().join("empty.bag");
    std::fs::write(&empty, "#ROSBAG V2.0\n")?;
    let msg = Bag::open(&empty)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(
        msg.contains("empty.bag: ROS 1 bag: no bag header record"),
        "{msg}"
    );
    assert!(matches!(Bag::open(&empty), Err(BagError::Ros1 { .. })));
    Ok(())
}

/// `tests/fixtures/rosbags-ros1.bag`, written by rosbags (see `make_rosbags_ros1.py` there).
#[test]
fn a_bag_written_by_rosbags_reads_and_imports() -> TestResult {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/rosbags-ros1.bag");
    let opened = Bag::open(&fixture)?;
    assert_eq!(opened.storage(), Storage::Ros1);
    assert!(opened.notes().is_empty(), "{:?}", opened.notes());
    let types: Vec<(&str, &str, Option<u64>)> = opened
        .topics()
        .iter()
        .map(|t| (t.name.as_str(), t.type_name.as_str(), t.count))
        .collect();
    assert_eq!(
        types,
        vec![
            ("/cam/left/camera_info", messages::CAMERA_INFO, Some(1)),
            ("/cam/left/image_rect", messages::IMAGE, Some(3)),
            ("/cam/right/camera_info", messages::CAMERA_INFO, Some(1)),
            ("/cam/right/image_rect", messages::IMAGE, Some(3)),
            ("/imu", messages::IMU, Some(14)),
        ]
    );
    let t0: i64 = 1_700_000_000_000_000_000;
    assert_eq!(
        opened.start_ns(),
        Some((t0 - 20_000_000 + 1_000_002) as u64)
    );

    let dir = tempfile::tempdir()?;
    let mut spec = spec(dir.path(), fixture)?;
    spec.left = "/cam/left/image_rect".into();
    spec.right = "/cam/right/image_rect".into();
    spec.imu = Some("/imu".into());
    let s = import(&spec, &NoProgress)?;
    assert_eq!((s.written, s.messages), (3, 20));
    assert!(s.truncated.is_empty(), "{}", s.report());
    let dataset = Dataset::load(&spec.out)?;
    let c = &dataset.rig.camera;
    assert_eq!((c.width, c.height), (32, 24));
    assert_eq!((c.fx, c.fy, c.cx, c.cy), (32.0, 32.0, 15.5, 11.5));
    assert_relative_eq!(c.baseline_m.unwrap_or(0.0), 0.125, epsilon = 1e-12);
    let stamps: Vec<i64> = dataset.frames.iter().filter_map(|f| f.stamp_ns).collect();
    assert_eq!(stamps, vec![t0, t0 + 100_000_000, t0 + 200_000_000]);
    for f in &dataset.frames {
        assert_relative_eq!(f.imu_roll_deg.unwrap_or(f64::NAN), 10.0, epsilon = 1e-9);
    }
    for lf in &dataset.load_all_frames(&spec.out, &NoProgress)? {
        let right = lf.right.as_ref().ok_or("no right image")?;
        for (img, blue) in [(&lf.left, 40u8), (right, 200)] {
            assert_eq!(img.dimensions(), (32, 24));
            for (x, y, p) in img.enumerate_pixels() {
                assert_eq!(p.0, [8 * x as u8, 10 * y as u8, blue], "pixel ({x}, {y})");
            }
        }
    }
    Ok(())
}
