//! The ROS 2 messages the importer reads, decoded from (and encoded to) CDR:
//! `sensor_msgs/msg/Image`, `CompressedImage`, `CameraInfo` and `Imu`, with their
//! `std_msgs/msg/Header`.
//!
//! The same types come from ROS 1 bags in ROS 1 serialisation ([`Wire::Ros1`]): the fields
//! are the same and in the same order, except that ROS 1's header starts with a `uint32 seq`
//! and its stamp's seconds are unsigned.

use crate::cdr::{CdrError, CdrReader, CdrWriter};

/// How a message is serialised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Wire {
    /// CDR (ROS 2).
    #[default]
    Cdr,
    /// ROS 1 serialisation (ROS 1 bags).
    Ros1,
}

impl Wire {
    /// The wire of a bag topic's serialisation format (`cdr`, `ros1`; empty reads as CDR).
    pub fn from_serialization(format: &str) -> Option<Self> {
        match format {
            "" | "cdr" => Some(Wire::Cdr),
            "ros1" => Some(Wire::Ros1),
            _ => None,
        }
    }

    fn reader(self, data: &[u8]) -> Result<CdrReader<'_>, CdrError> {
        match self {
            Wire::Cdr => CdrReader::new(data),
            Wire::Ros1 => Ok(CdrReader::ros1(data)),
        }
    }

    fn writer(self, little_endian: bool) -> CdrWriter {
        match self {
            Wire::Cdr => CdrWriter::new(little_endian),
            Wire::Ros1 => CdrWriter::ros1(),
        }
    }
}

/// `sensor_msgs/msg/Image`.
pub const IMAGE: &str = "sensor_msgs/msg/Image";
/// `sensor_msgs/msg/CompressedImage`.
pub const COMPRESSED_IMAGE: &str = "sensor_msgs/msg/CompressedImage";
/// `sensor_msgs/msg/CameraInfo`.
pub const CAMERA_INFO: &str = "sensor_msgs/msg/CameraInfo";
/// `sensor_msgs/msg/Imu`.
pub const IMU: &str = "sensor_msgs/msg/Imu";

/// `std_msgs/msg/Header`: `builtin_interfaces/Time stamp` (int32 sec, uint32 nanosec) and
/// `string frame_id`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Header {
    /// The stamp in nanoseconds (`sec * 1e9 + nanosec`).
    pub stamp_ns: i64,
    /// The coordinate frame.
    pub frame_id: String,
}

impl Header {
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        let sec = if r.is_ros1() {
            let _seq = r.u32()?;
            i64::from(r.u32()?)
        } else {
            i64::from(r.i32()?)
        };
        let nanosec = r.u32()?;
        let frame_id = r.string()?;
        Ok(Self {
            stamp_ns: sec * 1_000_000_000 + i64::from(nanosec),
            frame_id,
        })
    }

    fn write(&self, w: &mut CdrWriter) {
        let sec = self.stamp_ns.div_euclid(1_000_000_000);
        let nanosec = self.stamp_ns.rem_euclid(1_000_000_000);
        if w.is_ros1() {
            w.u32(0);
            w.u32(u32::try_from(sec).unwrap_or(0));
        } else {
            w.i32(i32::try_from(sec).unwrap_or(i32::MAX));
        }
        w.u32(u32::try_from(nanosec).unwrap_or(0));
        w.string(&self.frame_id);
    }

    /// The header alone, from the start of any message that begins with one (Image,
    /// CompressedImage, CameraInfo, Imu): cheap, the payload is not read.
    pub fn peek(data: &[u8]) -> Result<Self, CdrError> {
        Self::peek_as(data, Wire::Cdr)
    }

    /// [`Header::peek`] of a message serialised as `wire`.
    pub fn peek_as(data: &[u8], wire: Wire) -> Result<Self, CdrError> {
        Self::read(&mut wire.reader(data)?)
    }
}

/// `sensor_msgs/msg/Image`, its pixel data borrowed from the serialised message.
#[derive(Debug, Clone, PartialEq)]
pub struct Image<'a> {
    /// Header.
    pub header: Header,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Pixel encoding (`rgb8`, `bgr8`, `mono8`, ...).
    pub encoding: String,
    /// Byte order of multi-byte channels (1 = big endian).
    pub is_bigendian: u8,
    /// Bytes per row, padding included.
    pub step: u32,
    /// `step * height` bytes of pixels.
    pub data: &'a [u8],
}

impl<'a> Image<'a> {
    /// Decode from CDR.
    pub fn decode(data: &'a [u8]) -> Result<Self, CdrError> {
        Self::decode_as(data, Wire::Cdr)
    }

    /// Decode from `wire`.
    pub fn decode_as(data: &'a [u8], wire: Wire) -> Result<Self, CdrError> {
        let mut r = wire.reader(data)?;
        Ok(Self {
            header: Header::read(&mut r)?,
            height: r.u32()?,
            width: r.u32()?,
            encoding: r.string()?,
            is_bigendian: r.u8()?,
            step: r.u32()?,
            data: r.bytes()?,
        })
    }

    /// Encode to CDR.
    pub fn encode(&self, little_endian: bool) -> Vec<u8> {
        self.encode_as(Wire::Cdr, little_endian)
    }

    /// Encode to `wire` (`little_endian` matters for CDR only).
    pub fn encode_as(&self, wire: Wire, little_endian: bool) -> Vec<u8> {
        let mut w = wire.writer(little_endian);
        self.header.write(&mut w);
        w.u32(self.height);
        w.u32(self.width);
        w.string(&self.encoding);
        w.u8(self.is_bigendian);
        w.u32(self.step);
        w.bytes(self.data);
        w.finish()
    }
}

/// `sensor_msgs/msg/CompressedImage`.
#[derive(Debug, Clone, PartialEq)]
pub struct CompressedImage<'a> {
    /// Header.
    pub header: Header,
    /// `jpeg`, `png`, or image_transport's `"bgr8; jpeg compressed bgr8"` form.
    pub format: String,
    /// The compressed file bytes.
    pub data: &'a [u8],
}

impl<'a> CompressedImage<'a> {
    /// Decode from CDR.
    pub fn decode(data: &'a [u8]) -> Result<Self, CdrError> {
        Self::decode_as(data, Wire::Cdr)
    }

    /// Decode from `wire`.
    pub fn decode_as(data: &'a [u8], wire: Wire) -> Result<Self, CdrError> {
        let mut r = wire.reader(data)?;
        Ok(Self {
            header: Header::read(&mut r)?,
            format: r.string()?,
            data: r.bytes()?,
        })
    }

    /// Encode to CDR.
    pub fn encode(&self, little_endian: bool) -> Vec<u8> {
        self.encode_as(Wire::Cdr, little_endian)
    }

    /// Encode to `wire` (`little_endian` matters for CDR only).
    pub fn encode_as(&self, wire: Wire, little_endian: bool) -> Vec<u8> {
        let mut w = wire.writer(little_endian);
        self.header.write(&mut w);
        w.string(&self.format);
        w.bytes(self.data);
        w.finish()
    }
}

/// `sensor_msgs/msg/RegionOfInterest`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RegionOfInterest {
    /// Left column.
    pub x_offset: u32,
    /// Top row.
    pub y_offset: u32,
    /// Rows (0 = full image).
    pub height: u32,
    /// Columns (0 = full image).
    pub width: u32,
    /// Whether the ROI should be rectified.
    pub do_rectify: bool,
}

/// `sensor_msgs/msg/CameraInfo`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CameraInfo {
    /// Header.
    pub header: Header,
    /// Image rows.
    pub height: u32,
    /// Image columns.
    pub width: u32,
    /// `plumb_bob`, `rational_polynomial`, `equidistant`, ...
    pub distortion_model: String,
    /// Distortion coefficients.
    pub d: Vec<f64>,
    /// Intrinsics of the raw image, row-major 3x3.
    pub k: [f64; 9],
    /// Rectification rotation, row-major 3x3.
    pub r: [f64; 9],
    /// Projection of the rectified image, row-major 3x4; `P[3] = -fx * baseline` for the right
    /// camera of a stereo pair.
    pub p: [f64; 12],
    /// Horizontal binning (0 or 1 = none).
    pub binning_x: u32,
    /// Vertical binning (0 or 1 = none).
    pub binning_y: u32,
    /// Region of interest.
    pub roi: RegionOfInterest,
}

impl CameraInfo {
    /// Decode from CDR.
    pub fn decode(data: &[u8]) -> Result<Self, CdrError> {
        Self::decode_as(data, Wire::Cdr)
    }

    /// Decode from `wire`.
    pub fn decode_as(data: &[u8], wire: Wire) -> Result<Self, CdrError> {
        let mut r = wire.reader(data)?;
        Ok(Self {
            header: Header::read(&mut r)?,
            height: r.u32()?,
            width: r.u32()?,
            distortion_model: r.string()?,
            d: r.f64_seq()?,
            k: r.f64_array()?,
            r: r.f64_array()?,
            p: r.f64_array()?,
            binning_x: r.u32()?,
            binning_y: r.u32()?,
            roi: RegionOfInterest {
                x_offset: r.u32()?,
                y_offset: r.u32()?,
                height: r.u32()?,
                width: r.u32()?,
                do_rectify: r.bool()?,
            },
        })
    }

    /// Encode to CDR.
    pub fn encode(&self, little_endian: bool) -> Vec<u8> {
        self.encode_as(Wire::Cdr, little_endian)
    }

    /// Encode to `wire` (`little_endian` matters for CDR only).
    pub fn encode_as(&self, wire: Wire, little_endian: bool) -> Vec<u8> {
        let mut w = wire.writer(little_endian);
        self.header.write(&mut w);
        w.u32(self.height);
        w.u32(self.width);
        w.string(&self.distortion_model);
        w.f64_seq(&self.d);
        w.f64_array(&self.k);
        w.f64_array(&self.r);
        w.f64_array(&self.p);
        w.u32(self.binning_x);
        w.u32(self.binning_y);
        w.u32(self.roi.x_offset);
        w.u32(self.roi.y_offset);
        w.u32(self.roi.height);
        w.u32(self.roi.width);
        w.bool(self.roi.do_rectify);
        w.finish()
    }
}

/// `sensor_msgs/msg/Imu`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Imu {
    /// Header.
    pub header: Header,
    /// Orientation quaternion `[x, y, z, w]` of the IMU frame in a fixed frame
    /// (`fixed_from_imu`).
    pub orientation: [f64; 4],
    /// Row-major 3x3; `[0] == -1` means there is no orientation estimate.
    pub orientation_covariance: [f64; 9],
    /// rad/s, IMU frame.
    pub angular_velocity: [f64; 3],
    /// Row-major 3x3.
    pub angular_velocity_covariance: [f64; 9],
    /// m/s², IMU frame (at rest: the reaction to gravity, pointing up).
    pub linear_acceleration: [f64; 3],
    /// Row-major 3x3.
    pub linear_acceleration_covariance: [f64; 9],
}

impl Imu {
    /// Decode from CDR.
    pub fn decode(data: &[u8]) -> Result<Self, CdrError> {
        Self::decode_as(data, Wire::Cdr)
    }

    /// Decode from `wire`.
    pub fn decode_as(data: &[u8], wire: Wire) -> Result<Self, CdrError> {
        let mut r = wire.reader(data)?;
        Ok(Self {
            header: Header::read(&mut r)?,
            orientation: r.f64_array()?,
            orientation_covariance: r.f64_array()?,
            angular_velocity: r.f64_array()?,
            angular_velocity_covariance: r.f64_array()?,
            linear_acceleration: r.f64_array()?,
            linear_acceleration_covariance: r.f64_array()?,
        })
    }

    /// Encode to CDR.
    pub fn encode(&self, little_endian: bool) -> Vec<u8> {
        self.encode_as(Wire::Cdr, little_endian)
    }

    /// Encode to `wire` (`little_endian` matters for CDR only).
    pub fn encode_as(&self, wire: Wire, little_endian: bool) -> Vec<u8> {
        let mut w = wire.writer(little_endian);
        self.header.write(&mut w);
        w.f64_array(&self.orientation);
        w.f64_array(&self.orientation_covariance);
        w.f64_array(&self.angular_velocity);
        w.f64_array(&self.angular_velocity_covariance);
        w.f64_array(&self.linear_acceleration);
        w.f64_array(&self.linear_acceleration_covariance);
        w.finish()
    }
}

/// The top-level message definition (ROS 2 `.msg` text) of the types above, as a `ros2msg`
/// schema starts; the importer identifies types by name and never reads it.
pub fn schema_text(type_name: &str) -> Option<&'static str> {
    match type_name {
        IMAGE => Some(concat!(
            "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n",
            "uint8 is_bigendian\nuint32 step\nuint8[] data\n"
        )),
        COMPRESSED_IMAGE => Some("std_msgs/Header header\nstring format\nuint8[] data\n"),
        CAMERA_INFO => Some(concat!(
            "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\n",
            "float64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\n",
            "uint32 binning_y\nRegionOfInterest roi\n"
        )),
        IMU => Some(concat!(
            "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\n",
            "float64[9] orientation_covariance\ngeometry_msgs/Vector3 angular_velocity\n",
            "float64[9] angular_velocity_covariance\ngeometry_msgs/Vector3 linear_acceleration\n",
            "float64[9] linear_acceleration_covariance\n"
        )),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_message_round_trips_in_both_byte_orders() -> Result<(), CdrError> {
        let header = Header {
            stamp_ns: 1_700_000_000_123_456_789,
            frame_id: "zed_left".into(),
        };
        let pixels = [1u8, 2, 3, 4, 5, 6];
        for little in [true, false] {
            let image = Image {
                header: header.clone(),
                height: 1,
                width: 2,
                encoding: "rgb8".into(),
                is_bigendian: 0,
                step: 6,
                data: &pixels,
            };
            assert_eq!(Image::decode(&image.encode(little))?, image);
            let jpeg = CompressedImage {
                header: header.clone(),
                format: "jpeg".into(),
                data: &pixels,
            };
            assert_eq!(CompressedImage::decode(&jpeg.encode(little))?, jpeg);
            let info = CameraInfo {
                header: header.clone(),
                height: 224,
                width: 320,
                distortion_model: "plumb_bob".into(),
                d: vec![0.0; 5],
                k: [177.0, 0.0, 160.0, 0.0, 177.0, 112.0, 0.0, 0.0, 1.0],
                r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                p: [
                    177.0, 0.0, 160.0, -21.24, 0.0, 177.0, 112.0, 0.0, 0.0, 0.0, 1.0, 0.0,
                ],
                binning_x: 0,
                binning_y: 0,
                roi: RegionOfInterest {
                    do_rectify: true,
                    ..RegionOfInterest::default()
                },
            };
            assert_eq!(CameraInfo::decode(&info.encode(little))?, info);
            let imu = Imu {
                header: header.clone(),
                orientation: [0.1, 0.2, 0.3, 0.9],
                orientation_covariance: [-1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                linear_acceleration: [0.0, 1.0, 9.7],
                ..Imu::default()
            };
            assert_eq!(Imu::decode(&imu.encode(little))?, imu);
            assert_eq!(Header::peek(&imu.encode(little))?, header);
        }
        Ok(())
    }

    #[test]
    fn ros1_messages_round_trip_and_read_known_bytes() -> Result<(), CdrError> {
        let header = Header {
            stamp_ns: 1_700_000_000_123_456_789,
            frame_id: "imu".into(),
        };
        let imu = Imu {
            header: header.clone(),
            orientation: [0.1, 0.2, 0.3, 0.9],
            ..Imu::default()
        };
        let data = imu.encode_as(Wire::Ros1, true);
        // seq, sec, nsec, frame_id (3 bytes, no NUL), 4 + 9 + 3 + 9 + 3 + 9 float64s.
        assert_eq!(data.len(), 12 + 4 + 3 + 37 * 8);
        assert_eq!(Imu::decode_as(&data, Wire::Ros1)?, imu);
        // A header written by hand: seq 7, 2 s 5 ns, frame "ab".
        let bytes = [7, 0, 0, 0, 2, 0, 0, 0, 5, 0, 0, 0, 2, 0, 0, 0, b'a', b'b'];
        let h = Header::peek_as(&bytes, Wire::Ros1)?;
        assert_eq!((h.stamp_ns, h.frame_id.as_str()), (2_000_000_005, "ab"));
        let pixels = [9u8, 8, 7];
        let image = Image {
            header: header.clone(),
            height: 1,
            width: 1,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 3,
            data: &pixels,
        };
        assert_eq!(
            Image::decode_as(&image.encode_as(Wire::Ros1, true), Wire::Ros1)?,
            image
        );
        let info = CameraInfo {
            header,
            d: vec![0.0; 5],
            k: [1.0; 9],
            ..CameraInfo::default()
        };
        assert_eq!(
            CameraInfo::decode_as(&info.encode_as(Wire::Ros1, true), Wire::Ros1)?,
            info
        );
        assert_eq!(Wire::from_serialization("ros1"), Some(Wire::Ros1));
        assert_eq!(Wire::from_serialization("json"), None);
        Ok(())
    }

    #[test]
    fn negative_stamps_round_trip() -> Result<(), CdrError> {
        let header = Header {
            stamp_ns: -1_500_000_000,
            frame_id: String::new(),
        };
        let imu = Imu {
            header: header.clone(),
            ..Imu::default()
        };
        assert_eq!(Header::peek(&imu.encode(true))?, header);
        Ok(())
    }
}
