//! The rosbag2 MCAP writer, read back with the `mcap` crate (profile, topics, schemas, counts,
//! messages) and by this crate's importer (a synthetic drive, pixels, stamps and roll); a writer
//! that fails or is dropped leaves no file.

mod common;

use std::collections::BTreeMap;
use std::path::Path;

use adacrop_bag::messages::{self, CameraInfo, Header, Image, Imu};
use adacrop_bag::writer::{
    self, BagWriter, IMU_TOPIC, ImuReading, LEFT_IMAGE, LEFT_INFO, RIGHT_IMAGE, RIGHT_INFO,
    WriterError,
};
use adacrop_bag::{ImportSpec, ImuMount, RigParts, SplitPlan, import};
use adacrop_data::{Dataset, NoProgress};
use approx::assert_relative_eq;
use common::{TestResult, rig_parts_json, test_rig};
use image::{Rgb, RgbImage};

fn header(stamp_ns: i64, frame: &str) -> Header {
    Header {
        stamp_ns,
        frame_id: frame.into(),
    }
}

/// Names in `dir`.
fn names(dir: &Path) -> Result<Vec<String>, std::io::Error> {
    let mut names: Vec<String> = std::fs::read_dir(dir)?
        .filter_map(Result::ok)
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    Ok(names)
}

#[test]
fn written_bag_reads_back_with_the_mcap_crate() -> TestResult {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("drive.mcap");
    let image = RgbImage::from_fn(4, 3, |x, y| Rgb([x as u8, y as u8, 200]));
    let camera = test_rig().camera;
    let mut bag = BagWriter::create(&path)?;
    assert_eq!(bag.path(), path);
    for i in 0..3i64 {
        let t = 1_000_000_000 + i * 100_000_000;
        for k in 0..4 {
            let r = ImuReading {
                stamp_ns: t + k * 25_000_000,
                roll_deg: 2.0,
                pitch_deg: -1.0,
            };
            bag.write_imu(IMU_TOPIC, &r.to_imu())?;
        }
        bag.write_camera_info(
            LEFT_INFO,
            &writer::camera_info(&camera, false, header(t, "l")),
        )?;
        bag.write_image(LEFT_IMAGE, &header(t, "l"), &image)?;
        bag.write_camera_info(
            RIGHT_INFO,
            &writer::camera_info(&camera, true, header(t, "r")),
        )?;
        bag.write_image(RIGHT_IMAGE, &header(t, "r"), &image)?;
    }
    // Not there before finish: only the temporary file.
    assert!(!path.exists());
    let summary = bag.finish()?;
    assert_eq!(summary.messages, 24);
    assert_eq!(summary.topics.get(IMU_TOPIC), Some(&12));
    assert_eq!(summary.topics.get(LEFT_IMAGE), Some(&3));
    assert_eq!(names(dir.path())?, ["drive.mcap"]);

    let bytes = std::fs::read(&path)?;
    let profile = mcap::read::LinearReader::new(&bytes)?
        .find_map(|r| match r {
            Ok(mcap::records::Record::Header(h)) => Some(h.profile),
            _ => None,
        })
        .ok_or("no header record")?;
    assert_eq!(profile, "ros2");
    let mcap_summary = mcap::Summary::read(&bytes)?.ok_or("no summary")?;
    let stats = mcap_summary.stats.as_ref().ok_or("no statistics")?;
    assert_eq!(stats.message_count, 24);
    let mut topics: BTreeMap<String, (String, u64)> = BTreeMap::new();
    for (id, channel) in &mcap_summary.channels {
        let schema = channel.schema.as_ref().ok_or("channel without schema")?;
        assert_eq!(schema.encoding, "ros2msg");
        assert_eq!(channel.message_encoding, "cdr");
        let text = std::str::from_utf8(&schema.data)?;
        let top = messages::schema_text(&schema.name).ok_or("unknown schema")?;
        assert!(text.starts_with(top), "{text}");
        assert!(text.contains("\nMSG: std_msgs/Header\n"), "{text}");
        assert!(channel.metadata.contains_key("offered_qos_profiles"));
        let count = stats.channel_message_counts.get(id).copied().unwrap_or(0);
        topics.insert(channel.topic.clone(), (schema.name.clone(), count));
    }
    let want: BTreeMap<String, (String, u64)> = [
        (IMU_TOPIC, messages::IMU, 12),
        (LEFT_IMAGE, messages::IMAGE, 3),
        (RIGHT_IMAGE, messages::IMAGE, 3),
        (LEFT_INFO, messages::CAMERA_INFO, 3),
        (RIGHT_INFO, messages::CAMERA_INFO, 3),
    ]
    .into_iter()
    .map(|(t, s, n)| (t.to_string(), (s.to_string(), n)))
    .collect();
    assert_eq!(topics, want);

    // Messages decode to what was written, logged and published at their stamps.
    let mut seen = BTreeMap::<String, u32>::new();
    for m in mcap::MessageStream::new(&bytes)? {
        let m = m?;
        let topic = m.channel.topic.as_str();
        let stamp = Header::peek(&m.data)?.stamp_ns;
        assert_eq!((m.log_time, m.publish_time), (stamp as u64, stamp as u64));
        let next = seen.entry(topic.to_string()).or_default();
        assert_eq!(m.sequence, *next, "{topic}");
        *next += 1;
        match topic {
            LEFT_IMAGE | RIGHT_IMAGE => {
                let img = Image::decode(&m.data)?;
                assert_eq!((img.width, img.height, img.step), (4, 3, 12));
                assert_eq!(img.encoding, "rgb8");
                assert_eq!(img.data, image.as_raw().as_slice());
            }
            LEFT_INFO | RIGHT_INFO => {
                let info = CameraInfo::decode(&m.data)?;
                let tx = if topic == RIGHT_INFO {
                    -camera.fx * 0.12
                } else {
                    0.0
                };
                assert_eq!(info.p[3], tx);
                assert_eq!(info.d, vec![0.0; 5]);
                assert_eq!((info.width, info.height), (camera.width, camera.height));
                let cam = adacrop_bag::stereo_camera(
                    (
                        LEFT_INFO,
                        &writer::camera_info(&camera, false, header(0, "")),
                    ),
                    (RIGHT_INFO, &info),
                );
                if topic == RIGHT_INFO {
                    assert_eq!(cam?, camera);
                }
            }
            IMU_TOPIC => {
                let imu = Imu::decode(&m.data)?;
                let att = adacrop_bag::Attitude::from_imu(&imu, &ImuMount::default())
                    .ok_or("no attitude")?;
                assert_relative_eq!(att.roll().to_degrees(), 2.0, epsilon = 1e-12);
            }
            other => return Err(format!("unexpected topic {other}").into()),
        }
    }
    Ok(())
}

#[test]
fn bad_messages_fail_typed_and_leave_no_file() -> TestResult {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("bad.mcap");
    let mut bag = BagWriter::create(&path)?;
    let imu = Imu {
        header: header(-1, "imu"),
        ..Imu::default()
    };
    assert!(matches!(
        bag.write_imu(IMU_TOPIC, &imu),
        Err(WriterError::Stamp { stamp_ns: -1, .. })
    ));
    bag.write_imu(IMU_TOPIC, &Imu::default())?;
    let image = RgbImage::new(2, 2);
    let err = bag.write_image(IMU_TOPIC, &header(0, "x"), &image);
    assert!(
        matches!(&err, Err(WriterError::TopicType { existing, .. }) if existing == messages::IMU),
        "{err:?}"
    );
    assert!(matches!(
        bag.write_message("/x", "std_msgs/msg/String", 0, &[]),
        Err(WriterError::UnknownType { .. })
    ));
    // Dropped unfinished: neither the bag nor its temporary file remains.
    assert_eq!(names(dir.path())?.len(), 1);
    drop(bag);
    assert!(names(dir.path())?.is_empty());
    let missing = dir.path().join("no/such/folder/x.mcap");
    let err = BagWriter::create(&missing).map(|_| ());
    assert!(matches!(err, Err(WriterError::Io { .. })), "{err:?}");
    Ok(())
}

#[test]
fn synthetic_drive_round_trips_through_the_importer() -> TestResult {
    let dir = tempfile::tempdir()?;
    let data = dir.path().join("drive");
    let domain_file =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../datasets/domains/early-corn.json");
    let synth = adacrop_synth::Synthesizer::new(
        adacrop_synth::Domain::from_file(&domain_file)?,
        &test_rig(),
        adacrop_synth::RenderOptions { supersample: 1 },
    )?;
    let spec = adacrop_synth::SequenceSpec {
        seed: 4,
        timing: adacrop_synth::SequenceTiming {
            seconds: 0.5,
            fps: 10.0,
            imu_hz: 100.0,
        },
        splits: adacrop_synth::SplitPlan::default(),
        poses: adacrop_synth::PoseRanges::default(),
    };
    let (dataset, trace) = adacrop_synth::generate_sequence(&synth, &spec, &data, &NoProgress)?;
    let readings: Vec<ImuReading> = trace
        .samples
        .iter()
        .map(|s| ImuReading {
            stamp_ns: s.stamp_ns,
            roll_deg: s.roll_deg,
            pitch_deg: s.pitch_deg,
        })
        .collect();
    let bag = dir.path().join("drive.mcap");
    let summary = writer::write_sequence_bag(&data, &dataset, &readings, &bag, &NoProgress)?;
    assert_eq!(summary.topics.get(LEFT_IMAGE), Some(&5));
    assert_eq!(
        summary.topics.get(IMU_TOPIC),
        Some(&(readings.len() as u64))
    );

    let parts = dir.path().join("parts.json");
    std::fs::write(&parts, rig_parts_json(false))?;
    let out = dir.path().join("imported");
    let spec = ImportSpec {
        bag: bag.clone(),
        left: LEFT_IMAGE.into(),
        right: RIGHT_IMAGE.into(),
        imu: Some(IMU_TOPIC.into()),
        left_info: None,
        right_info: None,
        rig_parts: RigParts::from_file(&parts)?,
        out: out.clone(),
        name: None,
        every: 1,
        rate_hz: None,
        start_s: None,
        end_s: None,
        max_skew_ms: 1.0,
        splits: SplitPlan::default(),
        imu_mount: ImuMount::default(),
        resize: None,
    };
    import(&spec, &NoProgress)?;
    let imported = Dataset::load(&out)?;
    assert_eq!(imported.rig, dataset.rig);
    assert_eq!(imported.frames.len(), dataset.frames.len());
    let a = dataset.load_all_frames(&data, &NoProgress)?;
    let b = imported.load_all_frames(&out, &NoProgress)?;
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.frame.stamp_ns, y.frame.stamp_ns);
        assert!(x.left == y.left && x.right == y.right, "pixels differ");
        // 10 fps and 100 Hz: every frame stamp is an IMU stamp, so roll is the sample's.
        let (rx, ry) = (x.frame.imu_roll_deg, y.frame.imu_roll_deg);
        assert_relative_eq!(
            rx.ok_or("roll")?,
            ry.ok_or("imported roll")?,
            epsilon = 1e-9
        );
    }

    // Frames without stamps (not a sequence) are refused before any file is made.
    let mut unstamped = dataset.clone();
    unstamped.frames[1].stamp_ns = None;
    let bag2 = dir.path().join("other.mcap");
    let err = writer::write_sequence_bag(&data, &unstamped, &readings, &bag2, &NoProgress);
    assert!(matches!(err, Err(WriterError::Dataset(_))), "{err:?}");
    assert!(!bag2.exists());
    Ok(())
}
