//! `alldaynav export mcap --run R`: a run's frames and poses as an MCAP file, in Foxglove
//! protobuf schemas (opens in Foxglove) or as ROS 2 CDR (what rosbag2 writes; the project's
//! own writer for `data_samples/mcap/`). ROS 2 exports carry rosbag2's per-channel
//! `offered_qos_profiles`, and to a folder they are a rosbag2 bag with its `metadata.yaml`.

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
        let q = alldaynav_lake::sql_string(run_id);
        let by_run = Scan::default().filter(format!("run_id = {q}"));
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
        let bag =
            self.flavour == ExportFlavour::Ros2 && out.extension().is_none_or(|e| e != "mcap");
        if bag {
            refuse_non_empty(out)?;
            std::fs::create_dir_all(out)
                .map_err(|e| IngestError::Io { path: out.display().to_string(), source: e })?;
        }
        let bag_name = out.file_name().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
        let mut files = Vec::new();
        for (k, part) in chunks.into_iter().enumerate() {
            let path = if bag {
                out.join(format!("{bag_name}_{k}.mcap"))
            } else if split {
                let stem =
                    out.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
                out.with_file_name(format!("{stem}-{k:03}.mcap"))
            } else {
                out.to_path_buf()
            };
            let counts = self.write_file(&run, part, commands, &path)?;
            summary.frames += counts.frames;
            summary.poses += counts.poses;
            summary.commands += counts.commands;
            summary.files.push(path.display().to_string());
            files.push((path, counts));
        }
        if bag {
            let yaml = rosbag2_metadata(&files, commands.is_some());
            let path = out.join("metadata.yaml");
            std::fs::write(&path, yaml)
                .map_err(|e| IngestError::Io { path: path.display().to_string(), source: e })?;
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
    ) -> Result<FileCounts, IngestError> {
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
        // rosbag2 keeps each topic's QoS in its channel's metadata; `ros2 bag play` offers
        // the same QoS again from it.
        let channel_metadata: BTreeMap<String, String> = match self.flavour {
            ExportFlavour::Ros2 => {
                [("offered_qos_profiles".to_string(), OFFERED_QOS_PROFILES.to_string())].into()
            }
            ExportFlavour::Foxglove => BTreeMap::new(),
        };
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
            w.add_channel(s, topic, encoding, &channel_metadata).map_err(|e| mcap_err(path, e))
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
        let stamp = |o: Option<&ObservationRow>| o.map_or(0, |o| (o.t.0.max(0) as u64) * 1000);
        Ok(FileCounts {
            frames: obs.len(),
            poses,
            scans: if scan_ch.is_some() { obs.len() } else { 0 },
            commands: n_commands,
            start_ns: stamp(obs.first()),
            end_ns: stamp(obs.last()),
        })
    }
}

/// What one written file holds, for rosbag2's `metadata.yaml`.
#[derive(Debug, Clone, Copy)]
struct FileCounts {
    frames: usize,
    poses: usize,
    scans: usize,
    commands: usize,
    start_ns: u64,
    end_ns: u64,
}

impl FileCounts {
    fn messages(&self) -> usize {
        self.frames + self.poses + self.scans + self.commands
    }
}

/// The QoS rosbag2 records for a topic published reliably, volatile, keep-last (what a
/// sensor driver and `ros2 bag record` use), as rosbag2 writes it: a YAML list in a string.
/// Durations at rmw's "infinite" (i64::MAX nanoseconds).
const OFFERED_QOS_PROFILES: &str = "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 2\n  deadline:\n    sec: 9223372036\n    nsec: 854775807\n  lifespan:\n    sec: 9223372036\n    nsec: 854775807\n  liveliness: 1\n  liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807\n  avoid_ros_namespace_conventions: false";

/// A bag folder must be new or empty: an export never mixes with another recording.
fn refuse_non_empty(dir: &Path) -> Result<(), IngestError> {
    let holds = std::fs::read_dir(dir).map(|mut d| d.next().is_some()).unwrap_or(false);
    if holds {
        return Err(IngestError::Input(format!(
            "`{}` already holds files; export a rosbag2 folder to a new or empty one",
            dir.display()
        )));
    }
    Ok(())
}

/// rosbag2's `metadata.yaml` (version 5, storage `mcap`) for the files of one bag folder:
/// what `ros2 bag info` prints and `ros2 bag play` and the `rosbags` reader open.
fn rosbag2_metadata(files: &[(std::path::PathBuf, FileCounts)], commands: bool) -> String {
    let start = files.iter().map(|f| f.1.start_ns).min().unwrap_or(0);
    let end = files.iter().map(|f| f.1.end_ns).max().unwrap_or(0);
    let total: usize = files.iter().map(|f| f.1.messages()).sum();
    let sum = |k: fn(&FileCounts) -> usize| files.iter().map(|f| k(&f.1)).sum::<usize>();
    let mut topics = vec![
        ("/camera/image/compressed", "sensor_msgs/msg/CompressedImage", sum(|c| c.frames)),
        ("/odom", "nav_msgs/msg/Odometry", sum(|c| c.poses)),
        ("/scan", "sensor_msgs/msg/LaserScan", sum(|c| c.scans)),
    ];
    if commands {
        topics.push(("/cmd_vel", "geometry_msgs/msg/Twist", sum(|c| c.commands)));
    }
    let qos = serde_json::to_string(OFFERED_QOS_PROFILES).unwrap_or_default();
    let mut y =
        String::from("rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n");
    y += &format!("  duration:\n    nanoseconds: {}\n", end - start);
    y += &format!("  starting_time:\n    nanoseconds_since_epoch: {start}\n");
    y += &format!("  message_count: {total}\n  topics_with_message_count:\n");
    for (name, ty, n) in topics {
        y += &format!(
            "    - topic_metadata:\n        name: {name}\n        type: {ty}\n        serialization_format: cdr\n        offered_qos_profiles: {qos}\n      message_count: {n}\n"
        );
    }
    y += "  compression_format: \"\"\n  compression_mode: \"\"\n  relative_file_paths:\n";
    let name = |p: &std::path::PathBuf| {
        p.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default()
    };
    for (p, _) in files {
        y += &format!("    - {}\n", name(p));
    }
    y += "  files:\n";
    for (p, c) in files {
        y += &format!(
            "    - path: {}\n      starting_time:\n        nanoseconds_since_epoch: {}\n      duration:\n        nanoseconds: {}\n      message_count: {}\n",
            name(p),
            c.start_ns,
            c.end_ns - c.start_ns,
            c.messages()
        );
    }
    y
}
