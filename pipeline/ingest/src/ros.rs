//! The ROS 2 messages an ingest reads (CDR), and writes for `export mcap --ros2`, with the
//! `ros2msg` schema texts rosbag2 stores next to them.

use crate::IngestError;
use crate::cdr::{CdrReader, CdrWriter};

/// `std_msgs/msg/Header`: the stamp in nanoseconds and the frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Header {
    pub stamp_ns: i64,
    pub frame_id: String,
}

fn header(r: &mut CdrReader<'_>) -> Result<Header, IngestError> {
    let sec = r.i32()?;
    let nanosec = r.u32()?;
    let frame_id = r.string()?;
    Ok(Header { stamp_ns: sec as i64 * 1_000_000_000 + nanosec as i64, frame_id })
}

fn write_header(w: &mut CdrWriter, h: &Header) {
    w.i32(h.stamp_ns.div_euclid(1_000_000_000) as i32)
        .u32(h.stamp_ns.rem_euclid(1_000_000_000) as u32)
        .string(&h.frame_id);
}

/// A planar pose from a 3-D one: x, y and the yaw of the quaternion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose2 {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

/// Reads `geometry_msgs/Pose` (point, quaternion) as a planar pose.
fn pose(r: &mut CdrReader<'_>) -> Result<Pose2, IngestError> {
    let p = r.f64_array(3)?;
    let q = r.f64_array(4)?;
    Ok(Pose2 { x: p[0], y: p[1], yaw: yaw_of(q[0], q[1], q[2], q[3]) })
}

/// Yaw (rotation about z) of the quaternion (x, y, z, w).
pub fn yaw_of(x: f64, y: f64, z: f64, w: f64) -> f64 {
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

fn write_pose(w: &mut CdrWriter, p: &Pose2) {
    let (s, c) = (p.yaw / 2.0).sin_cos();
    w.f64(p.x).f64(p.y).f64(0.0).f64(0.0).f64(0.0).f64(s).f64(c);
}

/// `sensor_msgs/msg/CompressedImage`.
#[derive(Debug, Clone, PartialEq)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    pub data: Vec<u8>,
}

/// `sensor_msgs/msg/Image`.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    pub data: Vec<u8>,
}

/// `nav_msgs/msg/Odometry` (the pose part; the twist is read past).
#[derive(Debug, Clone, PartialEq)]
pub struct Odometry {
    pub header: Header,
    pub pose: Pose2,
}

/// `geometry_msgs/msg/PoseStamped`.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose2,
}

/// `geometry_msgs/msg/Twist`: forward, sideways and turn rates (m/s, rad/s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Twist {
    pub vx: f64,
    pub vy: f64,
    pub wz: f64,
}

/// `sensor_msgs/msg/LaserScan` (what a collision check needs).
#[derive(Debug, Clone, PartialEq)]
pub struct LaserScan {
    pub header: Header,
    pub range_min: f32,
    pub range_max: f32,
    pub ranges: Vec<f32>,
}

impl CompressedImage {
    pub fn decode(data: &[u8]) -> Result<Self, IngestError> {
        let mut r = CdrReader::new(data)?;
        Ok(Self { header: header(&mut r)?, format: r.string()?, data: r.bytes()? })
    }
    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        write_header(&mut w, &self.header);
        w.string(&self.format).bytes(&self.data);
        w.finish()
    }
}

impl Image {
    pub fn decode(data: &[u8]) -> Result<Self, IngestError> {
        let mut r = CdrReader::new(data)?;
        Ok(Self {
            header: header(&mut r)?,
            height: r.u32()?,
            width: r.u32()?,
            encoding: r.string()?,
            is_bigendian: r.u8()?,
            step: r.u32()?,
            data: r.bytes()?,
        })
    }
    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        write_header(&mut w, &self.header);
        w.u32(self.height)
            .u32(self.width)
            .string(&self.encoding)
            .u8(self.is_bigendian)
            .u32(self.step)
            .bytes(&self.data);
        w.finish()
    }
}

impl Odometry {
    pub fn decode(data: &[u8]) -> Result<Self, IngestError> {
        let mut r = CdrReader::new(data)?;
        let header = header(&mut r)?;
        let _child_frame_id = r.string()?;
        let pose = pose(&mut r)?;
        r.f64_array(36)?; // pose covariance
        r.f64_array(6)?; // twist
        r.f64_array(36)?; // twist covariance
        Ok(Self { header, pose })
    }
    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        write_header(&mut w, &self.header);
        w.string("base_link");
        write_pose(&mut w, &self.pose);
        for _ in 0..(36 + 6 + 36) {
            w.f64(0.0);
        }
        w.finish()
    }
}

impl PoseStamped {
    pub fn decode(data: &[u8]) -> Result<Self, IngestError> {
        let mut r = CdrReader::new(data)?;
        Ok(Self { header: header(&mut r)?, pose: pose(&mut r)? })
    }
    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        write_header(&mut w, &self.header);
        write_pose(&mut w, &self.pose);
        w.finish()
    }
}

impl Twist {
    pub fn decode(data: &[u8]) -> Result<Self, IngestError> {
        let mut r = CdrReader::new(data)?;
        let lin = r.f64_array(3)?;
        let ang = r.f64_array(3)?;
        Ok(Self { vx: lin[0], vy: lin[1], wz: ang[2] })
    }
    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        w.f64(self.vx).f64(self.vy).f64(0.0).f64(0.0).f64(0.0).f64(self.wz);
        w.finish()
    }
}

impl LaserScan {
    pub fn decode(data: &[u8]) -> Result<Self, IngestError> {
        let mut r = CdrReader::new(data)?;
        let header = header(&mut r)?;
        let _angles = (r.f32()?, r.f32()?, r.f32()?, r.f32()?, r.f32()?);
        let range_min = r.f32()?;
        let range_max = r.f32()?;
        let ranges = r.f32_seq()?;
        let _intensities = r.f32_seq()?;
        Ok(Self { header, range_min, range_max, ranges })
    }
    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        write_header(&mut w, &self.header);
        let n = self.ranges.len().max(1) as f32;
        w.f32(-std::f32::consts::PI)
            .f32(std::f32::consts::PI)
            .f32(std::f32::consts::TAU / n)
            .f32(0.0)
            .f32(0.1)
            .f32(self.range_min)
            .f32(self.range_max)
            .f32_seq(&self.ranges)
            .f32_seq(&[]);
        w.finish()
    }

    /// The nearest valid return (within [range_min, range_max]), if any.
    pub fn nearest(&self) -> Option<f32> {
        self.ranges
            .iter()
            .copied()
            .filter(|r| r.is_finite() && *r >= self.range_min && *r <= self.range_max)
            .reduce(f32::min)
    }
}

const SEP: &str =
    "================================================================================\n";
const HEADER_MSG: &str = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n";
const TIME_MSG: &str = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";
const POSE_MSGS: &str = "MSG: geometry_msgs/Pose\nPoint position\nQuaternion orientation\n================================================================================\nMSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n================================================================================\nMSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n";

/// The `ros2msg` schema text of a message type (with its dependencies, as rosbag2 writes
/// them), for the types `export mcap --ros2` writes.
pub fn schema_text(name: &str) -> Option<String> {
    let with_header =
        |body: &str, extra: &str| format!("{body}{SEP}{HEADER_MSG}{SEP}{TIME_MSG}{extra}");
    Some(match name {
        "sensor_msgs/msg/CompressedImage" => {
            with_header("std_msgs/Header header\nstring format\nuint8[] data\n", "")
        }
        "sensor_msgs/msg/Image" => with_header(
            "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n",
            "",
        ),
        "nav_msgs/msg/Odometry" => with_header(
            "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n",
            &format!(
                "{SEP}MSG: geometry_msgs/PoseWithCovariance\nPose pose\nfloat64[36] covariance\n{SEP}{POSE_MSGS}{SEP}MSG: geometry_msgs/TwistWithCovariance\nTwist twist\nfloat64[36] covariance\n{SEP}MSG: geometry_msgs/Twist\nVector3 linear\nVector3 angular\n{SEP}MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"
            ),
        ),
        "geometry_msgs/msg/PoseStamped" => {
            with_header("std_msgs/Header header\nPose pose\n", &format!("{SEP}{POSE_MSGS}"))
        }
        "geometry_msgs/msg/Twist" => format!(
            "Vector3 linear\nVector3 angular\n{SEP}MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"
        ),
        "sensor_msgs/msg/LaserScan" => with_header(
            "std_msgs/Header header\nfloat32 angle_min\nfloat32 angle_max\nfloat32 angle_increment\nfloat32 time_increment\nfloat32 scan_time\nfloat32 range_min\nfloat32 range_max\nfloat32[] ranges\nfloat32[] intensities\n",
            "",
        ),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_round_trip() {
        let h = Header { stamp_ns: 1_700_000_000_123_456_789, frame_id: "cam".into() };
        let c = CompressedImage { header: h.clone(), format: "jpeg".into(), data: vec![1, 2, 3] };
        assert_eq!(CompressedImage::decode(&c.encode()).unwrap(), c);
        let i = Image {
            header: h.clone(),
            height: 2,
            width: 3,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 9,
            data: vec![0; 18],
        };
        assert_eq!(Image::decode(&i.encode()).unwrap(), i);
        let o = Odometry { header: h.clone(), pose: Pose2 { x: 1.0, y: -2.0, yaw: 0.5 } };
        let d = Odometry::decode(&o.encode()).unwrap();
        assert!((d.pose.yaw - 0.5).abs() < 1e-9 && d.pose.x == 1.0 && d.header == h);
        let p = PoseStamped { header: h.clone(), pose: Pose2 { x: 0.0, y: 3.0, yaw: -3.0 } };
        assert!((PoseStamped::decode(&p.encode()).unwrap().pose.yaw + 3.0).abs() < 1e-9);
        let t = Twist { vx: 0.3, vy: 0.0, wz: -0.2 };
        assert_eq!(Twist::decode(&t.encode()).unwrap(), t);
        let s = LaserScan {
            header: h,
            range_min: 0.1,
            range_max: 10.0,
            ranges: vec![f32::INFINITY, 0.05, 2.0, 0.4],
        };
        let d = LaserScan::decode(&s.encode()).unwrap();
        assert_eq!(d.nearest(), Some(0.4));
    }

    #[test]
    fn truncated_messages_are_errors() {
        let c = CompressedImage {
            header: Header::default(),
            format: "jpeg".into(),
            data: vec![7; 100],
        };
        let b = c.encode();
        for cut in [3, 10, 20, b.len() - 1] {
            assert!(CompressedImage::decode(&b[..cut]).is_err(), "cut at {cut}");
        }
    }
}
