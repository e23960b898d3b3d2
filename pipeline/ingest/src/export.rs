//! `alldaynav export mcap --run R`: a run's frames and poses as an MCAP file, in Foxglove
//! protobuf schemas (opens in Foxglove) or as ROS 2 CDR (what rosbag2 writes; the project's
//! own writer for `data_samples/mcap/`).

use std::collections::BTreeMap;
use std::path::Path;

use alldaynav_lake::{Lake, Scan};
use alldaynav_schemas::{ObservationRow, RunRow, TransitionRow};
use mcap::records::MessageHeader;
use prost::Message;

use crate::IngestError;
use crate::ros::{self, Header, Pose2};

/// Which schemas the file uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum ExportFlavour {
    /// `foxglove.CompressedImage` on /camera, `foxglove.PoseInFrame` on /pose (protobuf).
    Foxglove,
    /// `sensor_msgs/msg/CompressedImage` on /camera/image/compressed, `nav_msgs/msg/Odometry`
    /// on /odom, a `sensor_msgs/msg/LaserScan` on /scan marking the collisions, and, for a
    /// run with transitions, `geometry_msgs/msg/Twist` on /cmd_vel: at each frame the
    /// velocity that carries out its action's first waypoint over one control period (zero
    /// where the frame has no transition) (CDR).
    Ros2,
}

/// How the file is laid out (the ingest tests write every variant).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    Zstd,
    Lz4,
    /// Chunks without compression.
    Uncompressed,
    /// Records straight in the data section.
    Unchunked,
    /// No summary section (a reader must scan the whole file).
    Summaryless,
}

pub struct McapExportJob<'a> {
    pub lake: &'a Lake,
    pub flavour: ExportFlavour,
    pub layout: Layout,
    /// Split into files of at most this many frames (`NAME-000.mcap`, ...), like a split
    /// rosbag2 recording; `None`: one file.
    pub split_every: Option<usize>,
}

/// What an export wrote.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ExportSummary {
    pub files: Vec<String>,
    pub frames: usize,
    pub poses: usize,
    /// Velocity commands written (ROS 2, runs with transitions).
    pub commands: usize,
}

/// The control period the commands are written for (the default `--command-period` of an
/// ingest, the simulator's 5 Hz).
const COMMAND_PERIOD_S: f64 = 0.2;

fn mcap_err(file: &Path, e: mcap::McapError) -> IngestError {
    IngestError::Mcap { file: file.display().to_string(), reason: e.to_string() }
}

impl McapExportJob<'_> {
    pub async fn run(&self, run_id: &str, out: &Path) -> Result<ExportSummary, IngestError> {
        let q = run_id.replace('\'', "''");
        let by_run = Scan::default().filter(format!("run_id = '{q}'"));
        let runs: Vec<RunRow> = self.lake.read(None, &by_run).await?;
        let run = runs.into_iter().next().ok_or_else(|| {
            IngestError::Input(format!(
                "no run `{run_id}` in the lake (see `alldaynav query run_summary`)"
            ))
        })?;
        let mut obs: Vec<ObservationRow> = self.lake.read(None, &by_run).await?;
        if obs.is_empty() {
            return Err(IngestError::Input(format!(
                "run `{run_id}` has no observations to export"
            )));
        }
        obs.sort_by(|a, b| a.t.0.cmp(&b.t.0).then(a.obs_id.cmp(&b.obs_id)));
        let transitions: Vec<TransitionRow> = match self.flavour {
            ExportFlavour::Ros2 => self.lake.read(None, &by_run).await?,
            // Foxglove has no velocity command schema.
            ExportFlavour::Foxglove => Vec::new(),
        };
        let first_waypoint: BTreeMap<String, [f32; 3]> = transitions
            .iter()
            .map(|t| (t.obs_id.clone(), [t.action.0[0], t.action.0[1], t.action.0[2]]))
            .collect();
        let commands = (!first_waypoint.is_empty()).then_some(&first_waypoint);
        let chunks: Vec<&[ObservationRow]> = match self.split_every {
            Some(n) if n > 0 => obs.chunks(n).collect(),
            _ => vec![obs.as_slice()],
        };
        if let Some(dir) = out.parent() {
            std::fs::create_dir_all(dir)
                .map_err(|e| IngestError::Io { path: dir.display().to_string(), source: e })?;
        }
        let mut summary = ExportSummary { files: Vec::new(), frames: 0, poses: 0, commands: 0 };
        let split = chunks.len() > 1;
        for (k, part) in chunks.into_iter().enumerate() {
            let path = if split {
                let stem =
                    out.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
                out.with_file_name(format!("{stem}-{k:03}.mcap"))
            } else {
                out.to_path_buf()
            };
            let (f, p, c) = self.write_file(&run, part, commands, &path)?;
            summary.frames += f;
            summary.poses += p;
            summary.commands += c;
            summary.files.push(path.display().to_string());
        }
        Ok(summary)
    }

    fn write_file(
        &self,
        run: &RunRow,
        obs: &[ObservationRow],
        commands: Option<&BTreeMap<String, [f32; 3]>>,
        path: &Path,
    ) -> Result<(usize, usize, usize), IngestError> {
        let file = std::fs::File::create(path)
            .map_err(|e| IngestError::Io { path: path.display().to_string(), source: e })?;
        let mut opts = mcap::WriteOptions::new()
            .profile(match self.flavour {
                ExportFlavour::Ros2 => "ros2",
                ExportFlavour::Foxglove => "",
            })
            .library(concat!("alldaynav-ingest ", env!("CARGO_PKG_VERSION")));
        opts = match self.layout {
            Layout::Zstd => opts.compression(Some(mcap::Compression::Zstd)),
            Layout::Lz4 => opts.compression(Some(mcap::Compression::Lz4)),
            Layout::Uncompressed => opts.compression(None),
            Layout::Unchunked => opts.use_chunks(false),
            Layout::Summaryless => opts
                .compression(Some(mcap::Compression::Zstd))
                .emit_summary_records(false)
                .emit_summary_offsets(false)
                .emit_message_indexes(false)
                .emit_chunk_indexes(false)
                .emit_metadata_indexes(false)
                .emit_attachment_indexes(false),
        };
        let mut w = opts.create(std::io::BufWriter::new(file)).map_err(|e| mcap_err(path, e))?;
        let none = BTreeMap::new();
        let mut channel = |ty: &str, topic: &str| -> Result<u16, IngestError> {
            let (schema_encoding, schema, encoding) = match self.flavour {
                ExportFlavour::Foxglove => (
                    "protobuf",
                    crate::foxglove::descriptor_set(ty).unwrap_or_default(),
                    "protobuf",
                ),
                ExportFlavour::Ros2 => {
                    ("ros2msg", ros::schema_text(ty).unwrap_or_default().into_bytes(), "cdr")
                }
            };
            let s = w.add_schema(ty, schema_encoding, &schema).map_err(|e| mcap_err(path, e))?;
            w.add_channel(s, topic, encoding, &none).map_err(|e| mcap_err(path, e))
        };
        let (img_ch, pose_ch, scan_ch) = match self.flavour {
            ExportFlavour::Foxglove => (
                channel("foxglove.CompressedImage", "/camera")?,
                channel("foxglove.PoseInFrame", "/pose")?,
                None,
            ),
            ExportFlavour::Ros2 => (
                channel("sensor_msgs/msg/CompressedImage", "/camera/image/compressed")?,
                channel("nav_msgs/msg/Odometry", "/odom")?,
                Some(channel("sensor_msgs/msg/LaserScan", "/scan")?),
            ),
        };
        let cmd_ch = match commands {
            Some(_) => Some(channel("geometry_msgs/msg/Twist", "/cmd_vel")?),
            None => None,
        };
        let mut n_commands = 0;
        let mut seq = 0u32;
        let mut put = |w: &mut mcap::Writer<_>,
                       channel_id: u16,
                       t_ns: u64,
                       data: &[u8]|
         -> Result<(), IngestError> {
            seq += 1;
            w.write_to_known_channel(
                &MessageHeader { channel_id, sequence: seq, log_time: t_ns, publish_time: t_ns },
                data,
            )
            .map_err(|e| mcap_err(path, e))
        };
        let mut poses = 0;
        for o in obs {
            let t_ns = (o.t.0.max(0) as u64).saturating_mul(1000);
            let stamp = Header { stamp_ns: t_ns as i64, frame_id: "camera".into() };
            let format = if o.image_format == "png" { "png" } else { "jpeg" };
            let img = match self.flavour {
                ExportFlavour::Foxglove => crate::foxglove::CompressedImage {
                    timestamp: Some(crate::foxglove::Timestamp::from_ns(t_ns as i64)),
                    frame_id: "camera".into(),
                    data: o.image.clone(),
                    format: format.into(),
                }
                .encode_to_vec(),
                ExportFlavour::Ros2 => ros::CompressedImage {
                    header: stamp.clone(),
                    format: format.into(),
                    data: o.image.clone(),
                }
                .encode(),
            };
            put(&mut w, img_ch, t_ns, &img)?;
            if let (Some(x), Some(y), Some(yaw)) = (o.pose_x, o.pose_y, o.pose_yaw) {
                let pose = Pose2 { x: x as f64, y: y as f64, yaw: yaw as f64 };
                let msg = match self.flavour {
                    ExportFlavour::Foxglove => {
                        let (s, c) = (pose.yaw / 2.0).sin_cos();
                        crate::foxglove::PoseInFrame {
                            timestamp: Some(crate::foxglove::Timestamp::from_ns(t_ns as i64)),
                            frame_id: "map".into(),
                            pose: Some(crate::foxglove::Pose {
                                position: Some(crate::foxglove::Vector3 {
                                    x: pose.x,
                                    y: pose.y,
                                    z: 0.0,
                                }),
                                orientation: Some(crate::foxglove::Quaternion {
                                    x: 0.0,
                                    y: 0.0,
                                    z: s,
                                    w: c,
                                }),
                            }),
                        }
                        .encode_to_vec()
                    }
                    ExportFlavour::Ros2 => ros::Odometry {
                        header: Header { frame_id: "odom".into(), ..stamp.clone() },
                        pose,
                    }
                    .encode(),
                };
                put(&mut w, pose_ch, t_ns, &msg)?;
                poses += 1;
            }
            if let Some(scan) = scan_ch {
                // A scan whose nearest return says whether the frame collided.
                let nearest = if o.collision { 0.1 } else { 2.0 };
                let msg = ros::LaserScan {
                    header: Header { frame_id: "laser".into(), ..stamp },
                    range_min: 0.05,
                    range_max: 10.0,
                    ranges: vec![nearest, 3.0, 3.0, 3.0],
                }
                .encode();
                put(&mut w, scan, t_ns, &msg)?;
            }
            if let (Some(ch), Some(cmds)) = (cmd_ch, commands) {
                let twist =
                    cmds.get(&o.obs_id).map_or(ros::Twist { vx: 0.0, vy: 0.0, wz: 0.0 }, |w| {
                        crate::commands::twist_for(*w, COMMAND_PERIOD_S)
                    });
                put(&mut w, ch, t_ns, &twist.encode())?;
                n_commands += 1;
            }
        }
        let mut md = BTreeMap::new();
        md.insert("run".to_string(), run.run_id.clone());
        md.insert("source".to_string(), run.source.clone());
        if let Some(scene) = &run.scene {
            md.insert("scene".to_string(), scene.clone());
        }
        w.write_metadata(&mcap::records::Metadata { name: "alldaynav".into(), metadata: md })
            .map_err(|e| mcap_err(path, e))?;
        w.finish().map_err(|e| mcap_err(path, e))?;
        Ok((obs.len(), poses, n_commands))
    }
}
