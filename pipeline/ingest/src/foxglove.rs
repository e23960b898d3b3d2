//! Foxglove schemas (`foxglove.CompressedImage`, `foxglove.RawImage`,
//! `foxglove.PoseInFrame`) in protobuf and JSON, read by an ingest and written by `export
//! mcap`. The protobuf types are declared here with prost (field numbers from
//! foxglove/schemas), and their `FileDescriptorSet`s, which MCAP stores as the schema, are
//! built in code so no `.proto` file or protoc is needed at run time.

use prost::Message;
use prost_types::field_descriptor_proto::{Label, Type};
use prost_types::{DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet};

use crate::IngestError;

#[derive(Clone, PartialEq, Message)]
pub struct Timestamp {
    #[prost(int64, tag = "1")]
    pub seconds: i64,
    #[prost(int32, tag = "2")]
    pub nanos: i32,
}

impl Timestamp {
    pub fn from_ns(ns: i64) -> Self {
        Self { seconds: ns.div_euclid(1_000_000_000), nanos: ns.rem_euclid(1_000_000_000) as i32 }
    }
    /// Nanoseconds, saturating: a corrupt timestamp must not overflow (found by the
    /// `foxglove_messages` fuzz target).
    pub fn ns(&self) -> i64 {
        self.seconds.saturating_mul(1_000_000_000).saturating_add(i64::from(self.nanos))
    }
}

#[derive(Clone, PartialEq, Message)]
pub struct CompressedImage {
    #[prost(message, optional, tag = "1")]
    pub timestamp: Option<Timestamp>,
    #[prost(string, tag = "4")]
    pub frame_id: String,
    #[prost(bytes = "vec", tag = "2")]
    pub data: Vec<u8>,
    #[prost(string, tag = "3")]
    pub format: String,
}

#[derive(Clone, PartialEq, Message)]
pub struct RawImage {
    #[prost(message, optional, tag = "1")]
    pub timestamp: Option<Timestamp>,
    #[prost(string, tag = "7")]
    pub frame_id: String,
    #[prost(fixed32, tag = "2")]
    pub width: u32,
    #[prost(fixed32, tag = "3")]
    pub height: u32,
    #[prost(string, tag = "4")]
    pub encoding: String,
    #[prost(fixed32, tag = "5")]
    pub step: u32,
    #[prost(bytes = "vec", tag = "6")]
    pub data: Vec<u8>,
}

#[derive(Clone, PartialEq, Message)]
pub struct Vector3 {
    #[prost(double, tag = "1")]
    pub x: f64,
    #[prost(double, tag = "2")]
    pub y: f64,
    #[prost(double, tag = "3")]
    pub z: f64,
}

#[derive(Clone, PartialEq, Message)]
pub struct Quaternion {
    #[prost(double, tag = "1")]
    pub x: f64,
    #[prost(double, tag = "2")]
    pub y: f64,
    #[prost(double, tag = "3")]
    pub z: f64,
    #[prost(double, tag = "4")]
    pub w: f64,
}

#[derive(Clone, PartialEq, Message)]
pub struct Pose {
    #[prost(message, optional, tag = "1")]
    pub position: Option<Vector3>,
    #[prost(message, optional, tag = "2")]
    pub orientation: Option<Quaternion>,
}

#[derive(Clone, PartialEq, Message)]
pub struct PoseInFrame {
    #[prost(message, optional, tag = "1")]
    pub timestamp: Option<Timestamp>,
    #[prost(string, tag = "2")]
    pub frame_id: String,
    #[prost(message, optional, tag = "3")]
    pub pose: Option<Pose>,
}

fn field(name: &str, number: i32, ty: Type, type_name: Option<&str>) -> FieldDescriptorProto {
    FieldDescriptorProto {
        name: Some(name.into()),
        number: Some(number),
        label: Some(Label::Optional as i32),
        r#type: Some(ty as i32),
        type_name: type_name.map(str::to_string),
        json_name: Some(name.into()),
        ..Default::default()
    }
}

fn message(name: &str, fields: Vec<FieldDescriptorProto>) -> DescriptorProto {
    DescriptorProto { name: Some(name.into()), field: fields, ..Default::default() }
}

fn file(
    name: &str,
    package: &str,
    deps: &[&str],
    messages: Vec<DescriptorProto>,
) -> FileDescriptorProto {
    FileDescriptorProto {
        name: Some(name.into()),
        package: Some(package.into()),
        dependency: deps.iter().map(|d| d.to_string()).collect(),
        message_type: messages,
        syntax: Some("proto3".into()),
        ..Default::default()
    }
}

fn timestamp_file() -> FileDescriptorProto {
    file(
        "google/protobuf/timestamp.proto",
        "google.protobuf",
        &[],
        vec![message(
            "Timestamp",
            vec![field("seconds", 1, Type::Int64, None), field("nanos", 2, Type::Int32, None)],
        )],
    )
}

/// The serialized `FileDescriptorSet` of a Foxglove schema this crate writes.
pub fn descriptor_set(schema: &str) -> Option<Vec<u8>> {
    let ts = Some(".google.protobuf.Timestamp");
    let files = match schema {
        "foxglove.CompressedImage" => vec![
            timestamp_file(),
            file(
                "foxglove/CompressedImage.proto",
                "foxglove",
                &["google/protobuf/timestamp.proto"],
                vec![message(
                    "CompressedImage",
                    vec![
                        field("timestamp", 1, Type::Message, ts),
                        field("frame_id", 4, Type::String, None),
                        field("data", 2, Type::Bytes, None),
                        field("format", 3, Type::String, None),
                    ],
                )],
            ),
        ],
        "foxglove.RawImage" => vec![
            timestamp_file(),
            file(
                "foxglove/RawImage.proto",
                "foxglove",
                &["google/protobuf/timestamp.proto"],
                vec![message(
                    "RawImage",
                    vec![
                        field("timestamp", 1, Type::Message, ts),
                        field("frame_id", 7, Type::String, None),
                        field("width", 2, Type::Fixed32, None),
                        field("height", 3, Type::Fixed32, None),
                        field("encoding", 4, Type::String, None),
                        field("step", 5, Type::Fixed32, None),
                        field("data", 6, Type::Bytes, None),
                    ],
                )],
            ),
        ],
        "foxglove.PoseInFrame" => {
            let xyz = |names: &[&str]| {
                names
                    .iter()
                    .enumerate()
                    .map(|(i, n)| field(n, i as i32 + 1, Type::Double, None))
                    .collect::<Vec<_>>()
            };
            vec![
                timestamp_file(),
                file(
                    "foxglove/Vector3.proto",
                    "foxglove",
                    &[],
                    vec![message("Vector3", xyz(&["x", "y", "z"]))],
                ),
                file(
                    "foxglove/Quaternion.proto",
                    "foxglove",
                    &[],
                    vec![message("Quaternion", xyz(&["x", "y", "z", "w"]))],
                ),
                file(
                    "foxglove/Pose.proto",
                    "foxglove",
                    &["foxglove/Quaternion.proto", "foxglove/Vector3.proto"],
                    vec![message(
                        "Pose",
                        vec![
                            field("position", 1, Type::Message, Some(".foxglove.Vector3")),
                            field("orientation", 2, Type::Message, Some(".foxglove.Quaternion")),
                        ],
                    )],
                ),
                file(
                    "foxglove/PoseInFrame.proto",
                    "foxglove",
                    &["foxglove/Pose.proto", "google/protobuf/timestamp.proto"],
                    vec![message(
                        "PoseInFrame",
                        vec![
                            field("timestamp", 1, Type::Message, ts),
                            field("frame_id", 2, Type::String, None),
                            field("pose", 3, Type::Message, Some(".foxglove.Pose")),
                        ],
                    )],
                ),
            ]
        }
        _ => return None,
    };
    Some(FileDescriptorSet { file: files }.encode_to_vec())
}

/// A frame image read from a Foxglove message: (stamp ns, format, bytes) for compressed,
/// or a raw one.
pub enum FoxgloveImage {
    Compressed {
        stamp_ns: Option<i64>,
        format: String,
        data: Vec<u8>,
    },
    Raw {
        stamp_ns: Option<i64>,
        width: u32,
        height: u32,
        encoding: String,
        step: u32,
        data: Vec<u8>,
    },
}

fn json_err(e: impl std::fmt::Display) -> IngestError {
    IngestError::Decode(format!("JSON message: {e}"))
}

fn json_stamp(v: &serde_json::Value) -> Option<i64> {
    let t = v.get("timestamp")?;
    let sec = t.get("sec").or_else(|| t.get("seconds"))?.as_i64()?;
    let nsec = t.get("nsec").or_else(|| t.get("nanos")).and_then(|n| n.as_i64()).unwrap_or(0);
    Some(sec.saturating_mul(1_000_000_000).saturating_add(nsec))
}

fn json_bytes(v: &serde_json::Value, key: &str) -> Result<Vec<u8>, IngestError> {
    use base64::Engine;
    let s = v
        .get(key)
        .and_then(|d| d.as_str())
        .ok_or_else(|| json_err(format!("no `{key}` string")))?;
    base64::engine::general_purpose::STANDARD.decode(s).map_err(json_err)
}

/// Decodes a Foxglove image message in `encoding` (`protobuf` or `json`).
pub fn decode_image(
    schema: &str,
    encoding: &str,
    data: &[u8],
) -> Result<FoxgloveImage, IngestError> {
    let compressed = schema == "foxglove.CompressedImage";
    match encoding {
        "protobuf" if compressed => {
            let m =
                CompressedImage::decode(data).map_err(|e| IngestError::Decode(e.to_string()))?;
            Ok(FoxgloveImage::Compressed {
                stamp_ns: m.timestamp.map(|t| t.ns()),
                format: m.format,
                data: m.data,
            })
        }
        "protobuf" => {
            let m = RawImage::decode(data).map_err(|e| IngestError::Decode(e.to_string()))?;
            Ok(FoxgloveImage::Raw {
                stamp_ns: m.timestamp.map(|t| t.ns()),
                width: m.width,
                height: m.height,
                encoding: m.encoding,
                step: m.step,
                data: m.data,
            })
        }
        "json" => {
            let v: serde_json::Value = serde_json::from_slice(data).map_err(json_err)?;
            let u = |k: &str| v.get(k).and_then(|x| x.as_u64()).unwrap_or(0) as u32;
            let s = |k: &str| v.get(k).and_then(|x| x.as_str()).unwrap_or("").to_string();
            if compressed {
                Ok(FoxgloveImage::Compressed {
                    stamp_ns: json_stamp(&v),
                    format: s("format"),
                    data: json_bytes(&v, "data")?,
                })
            } else {
                Ok(FoxgloveImage::Raw {
                    stamp_ns: json_stamp(&v),
                    width: u("width"),
                    height: u("height"),
                    encoding: s("encoding"),
                    step: u("step"),
                    data: json_bytes(&v, "data")?,
                })
            }
        }
        other => Err(IngestError::Decode(format!("message encoding `{other}` for {schema}"))),
    }
}

/// Decodes a `foxglove.PoseInFrame` as (stamp ns, x, y, yaw).
pub fn decode_pose(
    encoding: &str,
    data: &[u8],
) -> Result<(Option<i64>, crate::ros::Pose2), IngestError> {
    let (stamp, p, q) = match encoding {
        "protobuf" => {
            let m = PoseInFrame::decode(data).map_err(|e| IngestError::Decode(e.to_string()))?;
            let pose = m.pose.unwrap_or_default();
            let p = pose.position.unwrap_or_default();
            let q = pose.orientation.unwrap_or(Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 });
            (m.timestamp.map(|t| t.ns()), [p.x, p.y], [q.x, q.y, q.z, q.w])
        }
        "json" => {
            let v: serde_json::Value = serde_json::from_slice(data).map_err(json_err)?;
            let pose = v.get("pose").ok_or_else(|| json_err("no `pose`"))?;
            let g = |o: &str, k: &str, d: f64| {
                pose.get(o).and_then(|x| x.get(k)).and_then(|x| x.as_f64()).unwrap_or(d)
            };
            (
                json_stamp(&v),
                [g("position", "x", 0.0), g("position", "y", 0.0)],
                [
                    g("orientation", "x", 0.0),
                    g("orientation", "y", 0.0),
                    g("orientation", "z", 0.0),
                    g("orientation", "w", 1.0),
                ],
            )
        }
        other => {
            return Err(IngestError::Decode(format!(
                "message encoding `{other}` for foxglove.PoseInFrame"
            )));
        }
    };
    Ok((
        stamp,
        crate::ros::Pose2 { x: p[0], y: p[1], yaw: crate::ros::yaw_of(q[0], q[1], q[2], q[3]) },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn descriptors_decode_as_file_descriptor_sets() {
        for s in ["foxglove.CompressedImage", "foxglove.RawImage", "foxglove.PoseInFrame"] {
            let b = descriptor_set(s).unwrap();
            let set = FileDescriptorSet::decode(b.as_slice()).unwrap();
            let last = set.file.last().unwrap();
            assert_eq!(format!("foxglove.{}", last.message_type[0].name()), s);
        }
        assert!(descriptor_set("foxglove.Nope").is_none());
    }

    #[test]
    fn protobuf_and_json_images_and_poses() {
        let m = CompressedImage {
            timestamp: Some(Timestamp::from_ns(5_000_000_123)),
            frame_id: "cam".into(),
            data: vec![1, 2],
            format: "jpeg".into(),
        };
        match decode_image("foxglove.CompressedImage", "protobuf", &m.encode_to_vec()).unwrap() {
            FoxgloveImage::Compressed { stamp_ns, format, data } => {
                assert_eq!(
                    (stamp_ns, format.as_str(), data),
                    (Some(5_000_000_123), "jpeg", vec![1, 2])
                );
            }
            FoxgloveImage::Raw { .. } => panic!("compressed expected"),
        }
        let j = br#"{"timestamp":{"sec":2,"nsec":5},"frame_id":"c","format":"png","data":"AQI="}"#;
        assert!(matches!(
            decode_image("foxglove.CompressedImage", "json", j).unwrap(),
            FoxgloveImage::Compressed { stamp_ns: Some(2_000_000_005), .. }
        ));
        let j = br#"{"timestamp":{"sec":1,"nsec":0},"frame_id":"map","pose":{"position":{"x":1,"y":2,"z":0},"orientation":{"x":0,"y":0,"z":0.7071068,"w":0.7071068}}}"#;
        let (t, p) = decode_pose("json", j).unwrap();
        assert_eq!(t, Some(1_000_000_000));
        assert!((p.yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-6 && p.x == 1.0);
        assert!(decode_pose("cbor", j).is_err());
        // Out-of-range stamps saturate instead of overflowing (a fuzz finding).
        assert_eq!(Timestamp { seconds: i64::MAX, nanos: 5 }.ns(), i64::MAX);
        let j = br#"{"timestamp":{"sec":9223372036854775807,"nsec":9},"pose":{}}"#;
        assert_eq!(decode_pose("json", j).unwrap().0, Some(i64::MAX));
        assert!(decode_image("foxglove.RawImage", "json", b"{").is_err());
    }
}
