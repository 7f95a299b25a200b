//! Test recordings: small synthetic stereo frames (rendered by adacrop-synth with a known rig and
//! pose) and an IMU, serialised as ROS 2 messages and written as rosbag2 MCAP and sqlite3 bags.
//! Shared by the crate's tests and the CLI's (included there by `#[path]`).

#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use adacrop_bag::messages::{self, CameraInfo, CompressedImage, Header, Image, Imu};
use adacrop_bag::{BagError, ImportSpec, ImuMount, RigParts, SplitPlan};
use adacrop_geometry::{Field, Mount, Pose, Rig, StereoCamera};
use image::RgbImage;
use nalgebra::{UnitQuaternion, Vector3};

pub type TestResult = Result<(), Box<dyn std::error::Error>>;

/// First stamp of a recording: 1.7e9 s.
pub const T0_NS: i64 = 1_700_000_000_000_000_000;
/// Image period: 100 ms.
pub const FRAME_NS: i64 = 100_000_000;
/// IMU period: 10 ms.
pub const IMU_NS: i64 = 10_000_000;

/// The rig of the test recordings: 64x48 (fx = 64, a power of two, so that the baseline
/// survives `P[3] = -fx * B` exactly).
pub fn test_rig() -> Rig {
    Rig {
        camera: StereoCamera {
            width: 64,
            height: 48,
            fx: 64.0,
            fy: 64.0,
            cx: 31.5,
            cy: 23.5,
            baseline_m: Some(0.12),
        },
        mount: Mount {
            height_m: 0.35,
            tilt_down_deg: 5.0,
            lateral_offset_m: None,
        },
        field: Field {
            row_spacing_m: 0.76,
            robot_width_m: 0.32,
        },
    }
}

/// The rig parts file for [`test_rig`], with or without the camera.
pub fn rig_parts_json(with_camera: bool) -> String {
    let rig = test_rig();
    let mut v = serde_json::to_value(rig).unwrap_or_default();
    if !with_camera && let Some(o) = v.as_object_mut() {
        o.remove("camera");
    }
    v.to_string()
}

/// The true roll at time `t` (ns after [`T0_NS`]): 1 deg + 20 deg/s, heading 7 deg, pitch 2 deg.
pub fn roll_deg_at(t_ns: i64) -> f64 {
    1.0 + 20.0 * t_ns as f64 / 1e9
}

/// The geometry pose at `t`.
pub fn pose_at(t_ns: i64) -> Pose {
    Pose::from_degrees(0.05, 7.0, 2.0, roll_deg_at(t_ns))
}

/// REP-103 `fixed_from_robot` of a geometry pose (x forward, y left, z up).
pub fn fixed_from_robot(pose: &Pose) -> UnitQuaternion<f64> {
    let z = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -pose.heading);
    let y = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -pose.pitch);
    let x = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), pose.roll);
    z * y * x
}

/// Rendered stereo frames of the early-corn domain at the poses of [`pose_at`].
pub fn render_frames(n: usize) -> Result<Vec<(RgbImage, RgbImage)>, Box<dyn std::error::Error>> {
    let domain_file =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../datasets/domains/early-corn.json");
    let domain = adacrop_synth::Domain::from_file(&domain_file)?;
    let synth = adacrop_synth::Synthesizer::new(
        domain,
        &test_rig(),
        adacrop_synth::RenderOptions { supersample: 1 },
    )?;
    (0..n)
        .map(|i| {
            let images = synth.render_pose(&pose_at(i as i64 * FRAME_NS), i as u64);
            let right = images.right.ok_or("no right image")?;
            Ok((images.left, right))
        })
        .collect()
}

/// How image messages are written.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Encoding {
    /// Raw with an encoding name and a row padding in bytes.
    Raw(&'static str, u32),
    /// CompressedImage JPEG.
    Jpeg,
    /// CompressedImage PNG.
    Png,
}

/// How the IMU is written.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ImuMode {
    /// Orientation quaternions.
    Orientation,
    /// `orientation_covariance[0] = -1`, gravity in `linear_acceleration`.
    Gravity,
}

/// One message to write.
#[derive(Debug, Clone)]
pub struct Msg {
    pub topic: String,
    pub type_name: &'static str,
    pub log_ns: u64,
    pub data: Vec<u8>,
}

/// A recording to build.
#[derive(Debug, Clone)]
pub struct Recording {
    pub encoding: Encoding,
    pub little_endian: bool,
    pub imu: Option<ImuMode>,
    /// `robot_from_imu` roll, pitch, yaw in degrees.
    pub imu_mount_rpy: [f64; 3],
    pub camera_info: bool,
    /// Distortion coefficients written in camera_info.
    pub distortion: Vec<f64>,
    /// Per frame, the right stamp's offset from the left, ns.
    pub right_offset_ns: Vec<i64>,
    /// Frames whose right image is not written.
    pub drop_right: Vec<usize>,
    /// Width and height written in camera_info (default: the rig's).
    pub info_size: Option<(u32, u32)>,
    /// IMU samples are left out between these times (ns after T0).
    pub imu_gap: Option<(i64, i64)>,
}

impl Default for Recording {
    fn default() -> Self {
        Self {
            encoding: Encoding::Raw("rgb8", 0),
            little_endian: true,
            imu: Some(ImuMode::Orientation),
            imu_mount_rpy: [0.0; 3],
            camera_info: true,
            distortion: vec![0.0; 5],
            right_offset_ns: Vec::new(),
            drop_right: Vec::new(),
            info_size: None,
            imu_gap: None,
        }
    }
}

pub const LEFT: &str = "/stereo/left/image_rect";
pub const RIGHT: &str = "/stereo/right/image_rect";
pub const LEFT_INFO: &str = "/stereo/left/camera_info";
pub const RIGHT_INFO: &str = "/stereo/right/camera_info";
pub const IMU_TOPIC: &str = "/imu/data";

fn header(stamp_ns: i64, frame: &str) -> Header {
    Header {
        stamp_ns,
        frame_id: frame.into(),
    }
}

/// An image message of `img` in `encoding`.
pub fn image_message(
    img: &RgbImage,
    stamp_ns: i64,
    encoding: Encoding,
    little: bool,
) -> (Vec<u8>, &'static str) {
    let h = header(stamp_ns, "camera");
    match encoding {
        Encoding::Raw(name, pad) => {
            let (w, ht) = img.dimensions();
            let bpp: u32 = match name {
                "rgb8" | "bgr8" => 3,
                "rgba8" | "bgra8" => 4,
                "mono8" => 1,
                _ => 3,
            };
            let step = w * bpp + pad;
            let mut data = vec![0xABu8; (step * ht) as usize];
            for (x, y, p) in img.enumerate_pixels() {
                let [r, g, b] = p.0;
                let px: Vec<u8> = match name {
                    "bgr8" => vec![b, g, r],
                    "rgba8" => vec![r, g, b, 255],
                    "bgra8" => vec![b, g, r, 255],
                    "mono8" => vec![r],
                    _ => vec![r, g, b],
                };
                let at = (y * step + x * bpp) as usize;
                data[at..at + px.len()].copy_from_slice(&px);
            }
            let msg = Image {
                header: h,
                height: ht,
                width: w,
                encoding: name.into(),
                is_bigendian: u8::from(!little),
                step,
                data: &data,
            };
            (msg.encode(little), messages::IMAGE)
        }
        Encoding::Jpeg | Encoding::Png => {
            let mut bytes = Vec::new();
            let format = if encoding == Encoding::Jpeg {
                image::ImageFormat::Jpeg
            } else {
                image::ImageFormat::Png
            };
            if format == image::ImageFormat::Jpeg {
                let mut enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 95);
                let _ = enc.encode_image(img);
            } else {
                let _ = img.write_to(&mut std::io::Cursor::new(&mut bytes), format);
            }
            let msg = CompressedImage {
                header: h,
                format: if encoding == Encoding::Jpeg {
                    "rgb8; jpeg compressed bgr8".into()
                } else {
                    "png".into()
                },
                data: &bytes,
            };
            (msg.encode(little), messages::COMPRESSED_IMAGE)
        }
    }
}

/// The camera_info of the rig's left or right camera.
pub fn camera_info(
    rig: &Rig,
    right: bool,
    d: &[f64],
    size: Option<(u32, u32)>,
    stamp_ns: i64,
) -> CameraInfo {
    let c = &rig.camera;
    let tx = if right {
        -c.fx * c.baseline_m.unwrap_or(0.0)
    } else {
        0.0
    };
    let (w, h) = size.unwrap_or((c.width, c.height));
    CameraInfo {
        header: header(stamp_ns, if right { "right" } else { "left" }),
        width: w,
        height: h,
        distortion_model: "plumb_bob".into(),
        d: d.to_vec(),
        k: [c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [
            c.fx, 0.0, c.cx, tx, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
        ..CameraInfo::default()
    }
}

/// An IMU message at `t` (ns after T0).
pub fn imu_message(t_ns: i64, mode: ImuMode, mount_rpy: [f64; 3], little: bool) -> Vec<u8> {
    let [r, p, y] = mount_rpy.map(f64::to_radians);
    let robot_from_imu = UnitQuaternion::from_euler_angles(r, p, y);
    let fixed_from_imu = fixed_from_robot(&pose_at(t_ns)) * robot_from_imu;
    let mut imu = Imu {
        header: header(T0_NS + t_ns, "imu"),
        ..Imu::default()
    };
    match mode {
        ImuMode::Orientation => {
            let q = fixed_from_imu.coords;
            imu.orientation = [q.x, q.y, q.z, q.w];
            imu.linear_acceleration = [0.0, 0.0, 0.0];
        }
        ImuMode::Gravity => {
            imu.orientation_covariance[0] = -1.0;
            let a = fixed_from_imu.inverse() * Vector3::new(0.0, 0.0, 9.81);
            imu.linear_acceleration = [a.x, a.y, a.z];
        }
    }
    imu.encode(little)
}

impl Recording {
    /// The messages of the recording of `frames`, in receive order (each received 1 ms after
    /// its stamp, camera_info once at the start).
    pub fn messages(&self, frames: &[(RgbImage, RgbImage)]) -> Vec<Msg> {
        let rig = test_rig();
        let mut out = Vec::new();
        let log = |stamp: i64| (stamp + 1_000_000) as u64;
        if self.camera_info {
            for (topic, right) in [(LEFT_INFO, false), (RIGHT_INFO, true)] {
                let info = camera_info(&rig, right, &self.distortion, self.info_size, T0_NS);
                out.push(Msg {
                    topic: topic.into(),
                    type_name: messages::CAMERA_INFO,
                    log_ns: log(T0_NS) - 500_000,
                    data: info.encode(self.little_endian),
                });
            }
        }
        for (i, (l, r)) in frames.iter().enumerate() {
            let t = T0_NS + i as i64 * FRAME_NS;
            let (data, type_name) = image_message(l, t, self.encoding, self.little_endian);
            out.push(Msg {
                topic: LEFT.into(),
                type_name,
                log_ns: log(t),
                data,
            });
            if !self.drop_right.contains(&i) {
                let tr = t + self.right_offset_ns.get(i).copied().unwrap_or(0);
                let (data, type_name) = image_message(r, tr, self.encoding, self.little_endian);
                out.push(Msg {
                    topic: RIGHT.into(),
                    type_name,
                    log_ns: log(tr) + 1,
                    data,
                });
            }
        }
        if let Some(mode) = self.imu {
            let end = frames.len() as i64 * FRAME_NS;
            let mut t = -2 * IMU_NS;
            while t <= end {
                let skip = self.imu_gap.is_some_and(|(a, b)| t > a && t < b);
                if !skip {
                    out.push(Msg {
                        topic: IMU_TOPIC.into(),
                        type_name: messages::IMU,
                        log_ns: log(T0_NS + t) + 2,
                        data: imu_message(t, mode, self.imu_mount_rpy, self.little_endian),
                    });
                }
                t += IMU_NS;
            }
        }
        out.sort_by_key(|m| m.log_ns);
        out
    }
}

/// Write `msgs` as a rosbag2 MCAP file (profile ros2, schemas ros2msg, messages cdr).
pub fn write_mcap(path: &Path, msgs: &[Msg]) -> TestResult {
    let file = std::io::BufWriter::new(std::fs::File::create(path)?);
    let mut writer = mcap::WriteOptions::new()
        .profile("ros2")
        .chunk_size(Some(64 * 1024))
        .create(file)?;
    let mut channels: BTreeMap<String, u16> = BTreeMap::new();
    for (seq, m) in msgs.iter().enumerate() {
        let id = match channels.get(&m.topic) {
            Some(id) => *id,
            None => {
                let text = messages::schema_text(m.type_name).unwrap_or("");
                let schema = writer.add_schema(m.type_name, "ros2msg", text.as_bytes())?;
                let id = writer.add_channel(schema, &m.topic, "cdr", &BTreeMap::new())?;
                channels.insert(m.topic.clone(), id);
                id
            }
        };
        writer.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: id,
                sequence: seq as u32,
                log_time: m.log_ns,
                publish_time: m.log_ns,
            },
            &m.data,
        )?;
    }
    writer.finish()?;
    Ok(())
}

/// Write `msgs` as a rosbag2 sqlite3 file (the Humble schema).
pub fn write_db3(path: &Path, msgs: &[Msg]) -> TestResult {
    let conn = rusqlite::Connection::open(path)?;
    conn.execute_batch(
        "CREATE TABLE schema(schema_version INTEGER PRIMARY KEY, ros_distro TEXT NOT NULL);
         INSERT INTO schema VALUES (3, 'humble');
         CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,
             serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL);
         CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL,
             timestamp INTEGER NOT NULL, data BLOB NOT NULL);
         CREATE INDEX timestamp_idx ON messages (timestamp ASC);",
    )?;
    let mut ids: BTreeMap<String, i64> = BTreeMap::new();
    let tx = conn.unchecked_transaction()?;
    for m in msgs {
        let id = match ids.get(&m.topic) {
            Some(id) => *id,
            None => {
                let id = ids.len() as i64 + 1;
                tx.execute(
                    "INSERT INTO topics VALUES (?1, ?2, ?3, 'cdr', '')",
                    rusqlite::params![id, m.topic, m.type_name],
                )?;
                ids.insert(m.topic.clone(), id);
                id
            }
        };
        tx.execute(
            "INSERT INTO messages (topic_id, timestamp, data) VALUES (?1, ?2, ?3)",
            rusqlite::params![id, m.log_ns as i64, m.data],
        )?;
    }
    tx.commit()?;
    Ok(())
}

/// The import of `bag` into `dir/out` with the test topics and rig parts (written to
/// `dir/parts.json`), every frame, no splits.
pub fn spec(dir: &Path, bag: PathBuf) -> Result<ImportSpec, BagError> {
    let parts = dir.join("parts.json");
    std::fs::write(&parts, rig_parts_json(false)).map_err(|source| BagError::Write {
        path: parts.clone(),
        source,
    })?;
    Ok(ImportSpec {
        bag,
        left: LEFT.into(),
        right: RIGHT.into(),
        imu: Some(IMU_TOPIC.into()),
        left_info: None,
        right_info: None,
        rig_parts: RigParts::from_file(&parts)?,
        out: dir.join("out"),
        name: None,
        every: 1,
        rate_hz: None,
        start_s: None,
        end_s: None,
        max_skew_ms: 5.0,
        splits: SplitPlan::default(),
        imu_mount: ImuMount::default(),
        resize: None,
    })
}
