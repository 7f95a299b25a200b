//! rosbag2 MCAP files, written: profile `ros2`, schemas `ros2msg` (the full message definition
//! of each type, its dependencies included, as `ros2 bag record -s mcap` stores them), messages
//! CDR (little endian), zstd chunks of 768 KiB. Each message is logged and published at its
//! header stamp.
//!
//! [`BagWriter`] writes `sensor_msgs/msg/Image` (rgb8), `CameraInfo` and `Imu` messages to any
//! topics; [`write_sequence_bag`] writes a synthetic drive (`adacrop synth --sequence`) with the
//! topics [`LEFT_IMAGE`], [`RIGHT_IMAGE`], [`LEFT_INFO`], [`RIGHT_INFO`] and [`IMU_TOPIC`].
//!
//! The file is written to `.<name>.tmp-<pid>-<n>` in the output's folder and renamed at
//! [`BagWriter::finish`]; a writer dropped unfinished removes its temporary file, so a failed
//! run never leaves a partial bag under the output's name.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use adacrop_data::{Dataset, Progress};
use adacrop_geometry::StereoCamera;
use image::RgbImage;
use nalgebra::{UnitQuaternion, Vector3};
use thiserror::Error;

use crate::messages::{self, CameraInfo, Header, Image, Imu};

/// Left image topic of [`write_sequence_bag`].
pub const LEFT_IMAGE: &str = "/stereo/left/image_raw";
/// Right image topic of [`write_sequence_bag`].
pub const RIGHT_IMAGE: &str = "/stereo/right/image_raw";
/// Left camera_info topic of [`write_sequence_bag`].
pub const LEFT_INFO: &str = "/stereo/left/camera_info";
/// Right camera_info topic of [`write_sequence_bag`].
pub const RIGHT_INFO: &str = "/stereo/right/camera_info";
/// IMU topic of [`write_sequence_bag`].
pub const IMU_TOPIC: &str = "/imu/data";
/// `frame_id` of the left camera's messages.
pub const LEFT_FRAME: &str = "left_camera_optical_frame";
/// `frame_id` of the right camera's messages.
pub const RIGHT_FRAME: &str = "right_camera_optical_frame";
/// `frame_id` of the IMU messages (mounted as the robot's base frame: identity rotation).
pub const IMU_FRAME: &str = "imu_link";
/// Standard gravity, m/s², the magnitude of the IMU's `linear_acceleration`.
pub const GRAVITY_M_S2: f64 = 9.80665;

/// MCAP chunk size: rosbag2's default, 768 KiB.
const CHUNK_SIZE: u64 = 768 * 1024;
/// Latest stamp a `builtin_interfaces/Time` (`int32 sec`) holds, nanoseconds.
const MAX_STAMP_NS: i64 = i32::MAX as i64 * 1_000_000_000 + 999_999_999;
/// The QoS `ros2 bag record` stores for a reliable, volatile sensor topic (Humble's YAML).
const OFFERED_QOS: &str = "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 2\n  \
deadline:\n    sec: 9223372036\n    nsec: 854775807\n  lifespan:\n    sec: 9223372036\n    \
nsec: 854775807\n  liveliness: 1\n  liveliness_lease_duration:\n    sec: 9223372036\n    \
nsec: 854775807\n  avoid_ros_namespace_conventions: false\n";

/// Why a bag could not be written.
#[derive(Debug, Error)]
pub enum WriterError {
    /// The output (or its temporary file) could not be created, written or renamed.
    #[error("{path}: cannot write")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The MCAP encoder failed.
    #[error("MCAP: cannot encode: {source}")]
    Mcap {
        /// The cause.
        #[from]
        source: mcap::McapError,
    },
    /// A stamp a message cannot carry (`builtin_interfaces/Time` and MCAP log times start at 0).
    #[error("{topic}: stamp {stamp_ns} ns is outside 0 ..= {MAX_STAMP_NS} ns")]
    Stamp {
        /// The topic.
        topic: String,
        /// The stamp.
        stamp_ns: i64,
    },
    /// A topic written with two message types.
    #[error("{topic}: already written as {existing}, cannot write a {requested}")]
    TopicType {
        /// The topic.
        topic: String,
        /// Its type so far.
        existing: String,
        /// The type asked for.
        requested: String,
    },
    /// A message type this writer has no schema for.
    #[error("{topic}: no schema for message type {type_name}")]
    UnknownType {
        /// The topic.
        topic: String,
        /// The type asked for.
        type_name: String,
    },
    /// A dataset image could not be read.
    #[error("{path}: cannot read the image: {message}")]
    Image {
        /// The image file.
        path: PathBuf,
        /// The decoder's message.
        message: String,
    },
    /// The dataset or the IMU samples cannot be written as a stereo drive.
    #[error("{0}")]
    Dataset(String),
}

/// What a finished bag holds.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct BagSummary {
    /// The file written.
    pub path: PathBuf,
    /// Messages per topic.
    pub topics: BTreeMap<String, u64>,
    /// Messages in all.
    pub messages: u64,
}

/// One channel: its id, type and next sequence number.
#[derive(Debug)]
struct Channel {
    id: u16,
    type_name: &'static str,
    sequence: u32,
}

/// A rosbag2 MCAP file being written (see the module documentation).
pub struct BagWriter {
    path: PathBuf,
    tmp: PathBuf,
    writer: Option<mcap::Writer<BufWriter<File>>>,
    channels: BTreeMap<String, Channel>,
    messages: u64,
}

impl std::fmt::Debug for BagWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BagWriter")
            .field("path", &self.path)
            .field("tmp", &self.tmp)
            .field("channels", &self.channels)
            .field("messages", &self.messages)
            .finish_non_exhaustive()
    }
}

/// The full `ros2msg` definition of `type_name`: its top-level text
/// ([`messages::schema_text`]), then each type it uses, after a line of 80 `=` and a
/// `MSG: package/Type` line, as rosbag2 writes them.
pub fn full_schema_text(type_name: &str) -> Option<String> {
    const HEADER: (&str, &str) = (
        "std_msgs/Header",
        "builtin_interfaces/Time stamp\nstring frame_id\n",
    );
    const TIME: (&str, &str) = ("builtin_interfaces/Time", "int32 sec\nuint32 nanosec\n");
    const ROI: (&str, &str) = (
        "sensor_msgs/RegionOfInterest",
        "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n",
    );
    const QUATERNION: (&str, &str) = (
        "geometry_msgs/Quaternion",
        "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    );
    const VECTOR3: (&str, &str) = ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n");
    let top = messages::schema_text(type_name)?;
    let deps: &[(&str, &str)] = match type_name {
        messages::IMAGE | messages::COMPRESSED_IMAGE => &[HEADER, TIME],
        messages::CAMERA_INFO => &[HEADER, TIME, ROI],
        messages::IMU => &[HEADER, TIME, QUATERNION, VECTOR3],
        _ => &[],
    };
    let mut text = top.to_string();
    for (name, body) in deps {
        text.push_str(&"=".repeat(80));
        text.push_str("\nMSG: ");
        text.push_str(name);
        text.push('\n');
        text.push_str(body);
    }
    Some(text)
}

impl BagWriter {
    /// Start a bag that [`BagWriter::finish`] will leave at `path` (replacing a file there).
    ///
    /// Errors: [`WriterError::Io`] when the temporary file cannot be created (e.g. the folder
    /// does not exist), [`WriterError::Mcap`] when the MCAP header cannot be written.
    pub fn create(path: &Path) -> Result<Self, WriterError> {
        let tmp = adacrop_data::temporary_path(path).map_err(|source| WriterError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let file = File::create(&tmp).map_err(|source| WriterError::Io {
            path: tmp.clone(),
            source,
        })?;
        // From here on, dropping `bag` removes the temporary file.
        let mut bag = Self {
            path: path.to_path_buf(),
            tmp,
            writer: None,
            channels: BTreeMap::new(),
            messages: 0,
        };
        bag.writer = Some(
            mcap::WriteOptions::new()
                .profile("ros2")
                .library(concat!("adacrop ", env!("CARGO_PKG_VERSION")))
                .compression(Some(mcap::Compression::Zstd))
                .chunk_size(Some(CHUNK_SIZE))
                .create(BufWriter::new(file))?,
        );
        Ok(bag)
    }

    /// The output path (where [`BagWriter::finish`] puts the file).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Write `image` as an rgb8 `sensor_msgs/msg/Image` on `topic` with `header`.
    ///
    /// Errors: as [`BagWriter::write_message`].
    pub fn write_image(
        &mut self,
        topic: &str,
        header: &Header,
        image: &RgbImage,
    ) -> Result<(), WriterError> {
        let (width, height) = image.dimensions();
        let msg = Image {
            header: header.clone(),
            height,
            width,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: width.saturating_mul(3),
            data: image.as_raw(),
        };
        self.write_message(topic, messages::IMAGE, header.stamp_ns, &msg.encode(true))
    }

    /// Write a `sensor_msgs/msg/CameraInfo` on `topic`, at its header's stamp.
    ///
    /// Errors: as [`BagWriter::write_message`].
    pub fn write_camera_info(&mut self, topic: &str, info: &CameraInfo) -> Result<(), WriterError> {
        self.write_message(
            topic,
            messages::CAMERA_INFO,
            info.header.stamp_ns,
            &info.encode(true),
        )
    }

    /// Write a `sensor_msgs/msg/Imu` on `topic`, at its header's stamp.
    ///
    /// Errors: as [`BagWriter::write_message`].
    pub fn write_imu(&mut self, topic: &str, imu: &Imu) -> Result<(), WriterError> {
        self.write_message(topic, messages::IMU, imu.header.stamp_ns, &imu.encode(true))
    }

    /// Write one CDR message of `type_name` (one of [`messages::IMAGE`],
    /// [`messages::COMPRESSED_IMAGE`], [`messages::CAMERA_INFO`], [`messages::IMU`]) on
    /// `topic`, logged and published at `stamp_ns`. The first message of a topic adds its
    /// schema and channel.
    ///
    /// Errors: [`WriterError::Stamp`] for a stamp outside `0 ..= 2^31 s`,
    /// [`WriterError::TopicType`] when the topic already carries another type,
    /// [`WriterError::UnknownType`] for a type that is none of the four, [`WriterError::Mcap`]
    /// when the encoder fails.
    pub fn write_message(
        &mut self,
        topic: &str,
        type_name: &'static str,
        stamp_ns: i64,
        data: &[u8],
    ) -> Result<(), WriterError> {
        if !(0..=MAX_STAMP_NS).contains(&stamp_ns) {
            return Err(WriterError::Stamp {
                topic: topic.to_string(),
                stamp_ns,
            });
        }
        let Some(writer) = self.writer.as_mut() else {
            return Err(WriterError::Dataset("the bag is already finished".into()));
        };
        let channel = match self.channels.get_mut(topic) {
            Some(c) if c.type_name == type_name => c,
            Some(c) => {
                return Err(WriterError::TopicType {
                    topic: topic.to_string(),
                    existing: c.type_name.to_string(),
                    requested: type_name.to_string(),
                });
            }
            None => {
                let text = full_schema_text(type_name).ok_or_else(|| WriterError::UnknownType {
                    topic: topic.to_string(),
                    type_name: type_name.to_string(),
                })?;
                let schema = writer.add_schema(type_name, "ros2msg", text.as_bytes())?;
                let metadata =
                    BTreeMap::from([("offered_qos_profiles".to_string(), OFFERED_QOS.to_string())]);
                let id = writer.add_channel(schema, topic, "cdr", &metadata)?;
                self.channels.entry(topic.to_string()).or_insert(Channel {
                    id,
                    type_name,
                    sequence: 0,
                })
            }
        };
        let time = stamp_ns as u64;
        writer.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: channel.id,
                sequence: channel.sequence,
                log_time: time,
                publish_time: time,
            },
            data,
        )?;
        channel.sequence = channel.sequence.wrapping_add(1);
        self.messages += 1;
        Ok(())
    }

    /// Close the MCAP file (summary, footer), flush it to disk and rename it to its path.
    ///
    /// Errors: [`WriterError::Mcap`] or [`WriterError::Io`]; the temporary file is removed.
    pub fn finish(mut self) -> Result<BagSummary, WriterError> {
        let Some(mut writer) = self.writer.take() else {
            return Err(WriterError::Dataset("the bag is already finished".into()));
        };
        writer.finish()?;
        let tmp = self.tmp.clone();
        let io = |source| WriterError::Io {
            path: tmp.clone(),
            source,
        };
        let file = writer
            .into_inner()
            .into_inner()
            .map_err(|e| io(e.into_error()))?;
        file.sync_all().map_err(io)?;
        drop(file);
        std::fs::rename(&self.tmp, &self.path).map_err(|source| WriterError::Io {
            path: self.path.clone(),
            source,
        })?;
        let topics = self
            .channels
            .iter()
            .map(|(topic, c)| (topic.clone(), u64::from(c.sequence)))
            .collect();
        // Renamed: nothing left for `drop` to remove.
        self.tmp = PathBuf::new();
        Ok(BagSummary {
            path: self.path.clone(),
            topics,
            messages: self.messages,
        })
    }
}

impl Drop for BagWriter {
    fn drop(&mut self) {
        // Unfinished (or failed): close the encoder, then remove the temporary file.
        drop(self.writer.take());
        if !self.tmp.as_os_str().is_empty() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// One IMU reading of a synthetic drive (as `adacrop-synth`'s `imu.jsonl` holds them).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuReading {
    /// Time, nanoseconds (the frames' clock).
    pub stamp_ns: i64,
    /// Roll, degrees, + = right side down.
    pub roll_deg: f64,
    /// Pitch, degrees, + = nose up.
    pub pitch_deg: f64,
}

impl ImuReading {
    /// REP-103 `fixed_from_robot` (x forward, y left, z up) with this roll and pitch and no
    /// yaw: `Ry(-pitch) * Rx(roll)`, whose ZYX roll ([`crate::roll::roll_of`]) is `roll_deg`.
    pub fn fixed_from_robot(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_euler_angles(
            self.roll_deg.to_radians(),
            -self.pitch_deg.to_radians(),
            0.0,
        )
    }

    /// The `sensor_msgs/msg/Imu` of this reading: the orientation [`ImuReading::fixed_from_robot`]
    /// (covariances unknown: zeros), no angular velocity (`angular_velocity_covariance[0] =
    /// -1`), and `linear_acceleration` the accelerometer's reading at rest, the reaction to
    /// gravity in body axes: `fixed_from_robot^-1 * (0, 0, g)`.
    pub fn to_imu(&self) -> Imu {
        let q = self.fixed_from_robot();
        let a = q.inverse() * Vector3::new(0.0, 0.0, GRAVITY_M_S2);
        let c = q.coords;
        let mut no_estimate = [0.0; 9];
        no_estimate[0] = -1.0;
        Imu {
            header: Header {
                stamp_ns: self.stamp_ns,
                frame_id: IMU_FRAME.into(),
            },
            orientation: [c.x, c.y, c.z, c.w],
            orientation_covariance: [0.0; 9],
            angular_velocity: [0.0; 3],
            angular_velocity_covariance: no_estimate,
            linear_acceleration: [a.x, a.y, a.z],
            linear_acceleration_covariance: [0.0; 9],
        }
    }
}

/// The camera_info of the left (`right = false`) or right camera of a rectified stereo rig:
/// `plumb_bob` with zero distortion, `K` the intrinsics, `R` the identity, `P = [K | t]` with
/// `t = (-fx * baseline, 0, 0)` for the right camera and 0 for the left.
pub fn camera_info(camera: &StereoCamera, right: bool, header: Header) -> CameraInfo {
    let c = camera;
    let tx = if right {
        -c.fx * c.baseline_m.unwrap_or(0.0)
    } else {
        0.0
    };
    CameraInfo {
        header,
        height: c.height,
        width: c.width,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: [c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [
            c.fx, 0.0, c.cx, tx, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
        ..CameraInfo::default()
    }
}

fn read_rgb(path: &Path) -> Result<RgbImage, WriterError> {
    image::open(path)
        .map(|i| i.to_rgb8())
        .map_err(|e| WriterError::Image {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
}

/// Write the stereo drive `dataset` (its folder `dir`, frames with `stamp_ns`) and its IMU
/// readings `imu` to the rosbag2 MCAP file `out`: per frame, at its stamp, the left and right
/// images (rgb8, read one frame at a time from the dataset's PNGs) on [`LEFT_IMAGE`] and
/// [`RIGHT_IMAGE`] and the rig's camera_info ([`camera_info`]) on [`LEFT_INFO`] and
/// [`RIGHT_INFO`]; per reading, a `sensor_msgs/msg/Imu` ([`ImuReading::to_imu`]) on
/// [`IMU_TOPIC`]. Messages are in stamp order, IMU readings before the frame of the same stamp.
///
/// Errors: [`WriterError::Dataset`] when the rig is not stereo, a frame has no right image or
/// no stamp, stamps decrease, or a reading is not finite; [`WriterError::Image`] when an image
/// cannot be read or its size is not the camera's; the writer's errors otherwise. No file is left
/// at `out` on error.
pub fn write_sequence_bag(
    dir: &Path,
    dataset: &Dataset,
    imu: &[ImuReading],
    out: &Path,
    progress: &dyn Progress,
) -> Result<BagSummary, WriterError> {
    let camera = &dataset.rig.camera;
    if !camera.is_stereo() {
        return Err(WriterError::Dataset(
            "the rig has no baseline: a bag needs a stereo camera".into(),
        ));
    }
    let mut stamps = Vec::with_capacity(dataset.frames.len());
    for f in &dataset.frames {
        let stamp = f.stamp_ns.ok_or_else(|| {
            WriterError::Dataset(format!("frame {} has no stamp_ns (not a sequence)", f.id))
        })?;
        if f.right.is_none() {
            return Err(WriterError::Dataset(format!(
                "frame {} has no right image",
                f.id
            )));
        }
        if stamps.last().is_some_and(|&last| stamp < last) {
            return Err(WriterError::Dataset(format!(
                "frame {}: stamp {stamp} ns is before the previous frame's",
                f.id
            )));
        }
        stamps.push(stamp);
    }
    if let Some(r) = imu
        .iter()
        .find(|r| !(r.roll_deg.is_finite() && r.pitch_deg.is_finite()))
    {
        return Err(WriterError::Dataset(format!(
            "IMU reading at {} ns is not finite",
            r.stamp_ns
        )));
    }
    if imu.windows(2).any(|w| w[1].stamp_ns < w[0].stamp_ns) {
        return Err(WriterError::Dataset(
            "IMU readings are not in stamp order".into(),
        ));
    }
    let mut bag = BagWriter::create(out)?;
    let mut next_imu = imu.iter().peekable();
    progress.start(dataset.frames.len() as u64, "writing the bag");
    for (frame, &stamp) in dataset.frames.iter().zip(&stamps) {
        while let Some(r) = next_imu.next_if(|r| r.stamp_ns <= stamp) {
            bag.write_imu(IMU_TOPIC, &r.to_imu())?;
        }
        let sides = [
            (false, Some(&frame.left), LEFT_IMAGE, LEFT_INFO, LEFT_FRAME),
            (
                true,
                frame.right.as_ref(),
                RIGHT_IMAGE,
                RIGHT_INFO,
                RIGHT_FRAME,
            ),
        ];
        for (right, rel, image_topic, info_topic, frame_id) in sides {
            let Some(rel) = rel else { continue };
            let path = dir.join(rel);
            let image = read_rgb(&path)?;
            if image.dimensions() != (camera.width, camera.height) {
                return Err(WriterError::Image {
                    message: format!(
                        "{}x{}, but the rig's camera is {}x{}",
                        image.width(),
                        image.height(),
                        camera.width,
                        camera.height
                    ),
                    path,
                });
            }
            let header = Header {
                stamp_ns: stamp,
                frame_id: frame_id.into(),
            };
            bag.write_camera_info(info_topic, &camera_info(camera, right, header.clone()))?;
            bag.write_image(image_topic, &header, &image)?;
        }
        progress.inc(1);
    }
    for r in next_imu {
        bag.write_imu(IMU_TOPIC, &r.to_imu())?;
    }
    progress.finish();
    bag.finish()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::roll::{Attitude, ImuMount, roll_of};
    use approx::assert_relative_eq;

    #[test]
    fn imu_reading_roll_and_gravity_agree_with_the_importer() {
        for (roll, pitch) in [(0.0, 0.0), (5.0, -2.0), (-7.25, 3.5), (30.0, 20.0)] {
            let r = ImuReading {
                stamp_ns: 0,
                roll_deg: roll,
                pitch_deg: pitch,
            };
            let imu = r.to_imu();
            assert_relative_eq!(
                roll_of(&r.fixed_from_robot()).to_degrees(),
                roll,
                epsilon = 1e-12
            );
            let mount = ImuMount::default();
            let from_q = Attitude::from_imu(&imu, &mount).map(|a| a.roll().to_degrees());
            assert_relative_eq!(from_q.unwrap_or(f64::NAN), roll, epsilon = 1e-12);
            // Gravity alone gives the same roll; nose up tilts the reaction to gravity (up)
            // towards the forward axis, +x.
            let mut gravity_only = imu.clone();
            gravity_only.orientation_covariance[0] = -1.0;
            let from_g = Attitude::from_imu(&gravity_only, &mount).map(|a| a.roll().to_degrees());
            assert_relative_eq!(from_g.unwrap_or(f64::NAN), roll, epsilon = 1e-12);
            let a = Vector3::from(imu.linear_acceleration);
            assert_relative_eq!(a.norm(), GRAVITY_M_S2, epsilon = 1e-12);
            assert_eq!(a.x > 0.0, pitch > 0.0, "{a:?}");
        }
    }

    #[test]
    fn full_schemas_list_their_dependencies() {
        let imu = full_schema_text(messages::IMU).unwrap_or_default();
        assert!(imu.starts_with("std_msgs/Header header\n"));
        for dep in [
            "MSG: std_msgs/Header\n",
            "MSG: builtin_interfaces/Time\n",
            "MSG: geometry_msgs/Quaternion\n",
            "MSG: geometry_msgs/Vector3\n",
        ] {
            assert!(imu.contains(dep), "{dep}");
        }
        let info = full_schema_text(messages::CAMERA_INFO).unwrap_or_default();
        assert!(info.contains("MSG: sensor_msgs/RegionOfInterest\n"));
        assert!(full_schema_text("std_msgs/msg/String").is_none());
    }
}
