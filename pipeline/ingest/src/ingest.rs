//! The ingest job: a recording's frames become `observations` rows of a new run, each with
//! the pose interpolated from the pose topic at its timestamp and a collision flag from the
//! nearest laser return.

use std::collections::BTreeMap;
use std::path::PathBuf;

use alldaynav_lake::{Lake, Scan, WriteContext};
use alldaynav_schemas::{ObservationRow, RunRow, TimestampMicros};
use serde::{Deserialize, Serialize};

use crate::IngestError;
use crate::frames::{encode_raw, pose_at, probe};
use crate::read::{Recording, TopicKind, read_all};
use crate::ros::{self, Pose2};

/// Every ingest knob.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IngestConfig {
    /// Run id; default: the first file's stem.
    pub run: Option<String>,
    /// Camera topic; default: the only image topic.
    pub image_topic: Option<String>,
    /// Pose topic; default: the only odometry / pose topic (none: poses stay null).
    pub pose_topic: Option<String>,
    /// A frame collides when the nearest laser return is closer than this (metres).
    pub collision_range_m: f32,
    /// Poses are interpolated between samples at most this far apart, and a frame further
    /// than this from every sample gets none (seconds).
    pub max_pose_gap_s: f64,
    /// Keep the messages before a fault in a damaged file instead of failing.
    pub allow_truncated: bool,
}

impl Default for IngestConfig {
    fn default() -> Self {
        Self {
            run: None,
            image_topic: None,
            pose_topic: None,
            collision_range_m: 0.25,
            max_pose_gap_s: 0.5,
            allow_truncated: false,
        }
    }
}

/// Per-topic outcome.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct TopicCounts {
    pub used: usize,
    pub skipped: usize,
    /// Why messages were skipped, with counts (sorted).
    pub reasons: BTreeMap<String, usize>,
}

/// What an ingest wrote.
#[derive(Debug, Clone, Default, Serialize)]
pub struct IngestSummary {
    pub run_id: String,
    pub files: Vec<String>,
    pub frames: usize,
    pub image_topic: String,
    pub pose_topic: Option<String>,
    pub scan_topic: Option<String>,
    pub poses_exact: usize,
    pub poses_interpolated: usize,
    pub poses_missing: usize,
    pub collisions: usize,
    pub topics: BTreeMap<String, TopicCounts>,
    pub warnings: Vec<String>,
    /// Simulator scene named by the recording's `alldaynav` metadata (our own logs).
    pub scene: Option<String>,
}

/// `alldaynav ingest FILE_OR_FOLDER...`.
pub struct IngestJob<'a> {
    pub lake: &'a Lake,
    pub cfg: IngestConfig,
}

struct Frame {
    t_ns: i64,
    image: Vec<u8>,
    format: String,
    width: u32,
    height: u32,
}

impl Frame {
    /// A JPEG or PNG kept as recorded, once it is known to decode.
    fn compressed(t_ns: i64, image: Vec<u8>) -> Result<Self, String> {
        let (format, width, height) = probe(&image)?;
        Ok(Self { t_ns, image, format, width, height })
    }

    /// A raw image, encoded once as PNG.
    fn raw(
        t_ns: i64,
        width: u32,
        height: u32,
        encoding: &str,
        step: u32,
        data: &[u8],
    ) -> Result<Self, String> {
        let image = encode_raw(width, height, encoding, step, data)?;
        Ok(Self { t_ns, image, format: "png".into(), width, height })
    }
}

fn pick(
    rec: &Recording,
    named: Option<&str>,
    what: &str,
    flag: &str,
    want: impl Fn(TopicKind) -> bool,
) -> Result<Option<String>, IngestError> {
    if let Some(t) = named {
        let info = rec.topics.get(t).ok_or_else(|| {
            IngestError::Topics(format!(
                "no topic `{t}` in the recording; topics: {}",
                rec.topic_list()
            ))
        })?;
        if !want(info.kind) {
            return Err(IngestError::Topics(format!(
                "topic `{t}` has schema `{}` ({}), which is not a supported {what} type",
                info.schema, info.message_encoding
            )));
        }
        return Ok(Some(t.to_string()));
    }
    let found: Vec<&String> =
        rec.topics.values().filter(|i| want(i.kind)).map(|i| &i.topic).collect();
    match found.as_slice() {
        [] => Ok(None),
        [one] => Ok(Some((*one).clone())),
        many => Err(IngestError::Topics(format!(
            "several {what} topics ({}); choose one with {flag}",
            many.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ")
        ))),
    }
}

fn stamp_or(stamp_ns: Option<i64>, log_ns: u64) -> i64 {
    match stamp_ns {
        Some(s) if s > 0 => s,
        _ => log_ns as i64,
    }
}

impl IngestJob<'_> {
    pub async fn run(&self, paths: &[PathBuf]) -> Result<IngestSummary, IngestError> {
        let rec = read_all(paths, self.cfg.allow_truncated)?;
        let (summary, rows, _) = self.prepare(&rec)?;
        self.refuse_existing(&summary.run_id).await?;
        self.commit(&summary, &rows, true).await?;
        tracing::info!(run = %summary.run_id, frames = summary.frames, "ingested");
        Ok(summary)
    }

    async fn refuse_existing(&self, run_id: &str) -> Result<(), IngestError> {
        let quoted = run_id.replace('\'', "''");
        let existing: Vec<RunRow> =
            self.lake.read(None, &Scan::default().filter(format!("run_id = '{quoted}'"))).await?;
        if !existing.is_empty() {
            return Err(IngestError::Input(format!(
                "run `{run_id}` is already in the lake; ingest under another name with --run"
            )));
        }
        Ok(())
    }

    /// `--follow`: ingests a recording that is still being written. Every `poll` the file is
    /// read again; frames up to the last pose sample (so their poses are final) are
    /// committed, one commit per poll (the `runs` row comes with the first; a recording
    /// without a pose topic commits when it ends). Ends when the file is complete (it ends
    /// with the MCAP magic) or has not grown for `idle`. Each poll reads and decodes the whole
    /// file again, which suits recordings of minutes; an hour-long log wants an incremental
    /// reader that keeps its place (not built yet).
    pub async fn follow(
        &self,
        path: &std::path::Path,
        poll: std::time::Duration,
        idle: std::time::Duration,
    ) -> Result<IngestSummary, IngestError> {
        let mut committed = 0usize;
        let mut last_len = None;
        let mut last_change = std::time::Instant::now();
        let mut checked = false;
        loop {
            let bytes = std::fs::read(path)
                .map_err(|e| IngestError::Io { path: path.display().to_string(), source: e })?;
            let complete = bytes.ends_with(mcap::MAGIC);
            if last_len != Some(bytes.len()) {
                last_len = Some(bytes.len());
                last_change = std::time::Instant::now();
            }
            let timed_out = last_change.elapsed() >= idle;
            // A recorder that has just created the file may not have written the magic yet.
            if bytes.len() < mcap::MAGIC.len() && !timed_out {
                tokio::time::sleep(poll).await;
                continue;
            }
            let mut rec = Recording::default();
            // A file being written ends in a partial record: read what is whole.
            crate::read::read_bytes(&bytes, &path.display().to_string(), true, &mut rec)?;
            rec.files.push(path.to_path_buf());
            rec.messages.sort_by_key(|m| m.log_time_ns);
            let last_poll = complete || timed_out;
            match self.prepare(&rec) {
                Ok((mut summary, rows, last_pose)) => {
                    if !checked {
                        self.refuse_existing(&summary.run_id).await?;
                        checked = true;
                    }
                    let ready = rows
                        .iter()
                        .take_while(|r| last_poll || last_pose.is_some_and(|p| r.t.0 * 1000 <= p))
                        .count();
                    if ready > committed {
                        let batch = &rows[committed..ready];
                        summary.frames = ready;
                        self.commit(&summary, batch, committed == 0).await?;
                        tracing::info!(run = %summary.run_id, frames = ready, "followed");
                        committed = ready;
                    }
                    if last_poll {
                        if !complete {
                            summary.warnings.push(format!(
                                "{} stopped growing for {} s before it was complete",
                                path.display(),
                                idle.as_secs()
                            ));
                        }
                        summary.frames = committed;
                        return Ok(summary);
                    }
                }
                Err(e) if last_poll => return Err(e),
                // Not yet a camera topic or a decodable frame: the recording has just begun.
                Err(_) => {}
            }
            tokio::time::sleep(poll).await;
        }
    }

    fn prepare(
        &self,
        rec: &Recording,
    ) -> Result<(IngestSummary, Vec<ObservationRow>, Option<i64>), IngestError> {
        let first = rec.files.first().cloned().unwrap_or_default();
        let run_id = match &self.cfg.run {
            Some(r) => r.clone(),
            None => first
                .file_stem()
                .map(|s| s.to_string_lossy().to_string())
                .unwrap_or_else(|| "ingest".into()),
        };
        let files: Vec<String> = rec.files.iter().map(|f| f.display().to_string()).collect();
        let image_topic = pick(rec, self.cfg.image_topic.as_deref(), "camera image", "--image-topic", TopicKind::is_image)?
            .ok_or_else(|| {
                IngestError::Topics(format!(
                    "no camera image topic in {} (looked for sensor_msgs/msg/CompressedImage, sensor_msgs/msg/Image, foxglove.CompressedImage, foxglove.RawImage); topics found: {}",
                    files.join(", "),
                    rec.topic_list()
                ))
            })?;
        let pose_topic =
            pick(rec, self.cfg.pose_topic.as_deref(), "pose", "--pose-topic", TopicKind::is_pose)?;
        let scan_topic =
            pick(rec, None, "laser scan", "(one laser topic)", |k| k == TopicKind::RosLaserScan)?;
        let mut summary = IngestSummary {
            run_id: run_id.clone(),
            files: files.clone(),
            image_topic: image_topic.clone(),
            pose_topic: pose_topic.clone(),
            scan_topic: scan_topic.clone(),
            warnings: rec.warnings.clone(),
            scene: rec.metadata.get("alldaynav").and_then(|m| m.get("scene")).cloned(),
            ..Default::default()
        };
        if pose_topic.is_none() {
            let w = format!(
                "no pose topic (nav_msgs/msg/Odometry, geometry_msgs/msg/PoseStamped, foxglove.PoseInFrame) in the recording; poses stay null. Topics: {}",
                rec.topic_list()
            );
            tracing::warn!("{w}");
            summary.warnings.push(w);
        }
        let mut frames: Vec<Frame> = Vec::new();
        let mut poses: Vec<(i64, Pose2)> = Vec::new();
        let mut scans: Vec<(i64, Option<f32>)> = Vec::new();
        let kinds: BTreeMap<&str, (TopicKind, &str, &str)> = rec
            .topics
            .values()
            .map(|i| (i.topic.as_str(), (i.kind, i.schema.as_str(), i.message_encoding.as_str())))
            .collect();
        for m in &rec.messages {
            let Some(&(kind, schema, encoding)) = kinds.get(m.topic.as_str()) else { continue };
            let used = Some(&m.topic) == Some(&image_topic)
                || pose_topic.as_ref() == Some(&m.topic)
                || scan_topic.as_ref() == Some(&m.topic);
            if !used {
                continue;
            }
            let counts = summary.topics.entry(m.topic.clone()).or_default();
            let outcome: Result<(), String> = (|| {
                match kind {
                    TopicKind::RosCompressedImage => {
                        let c = ros::CompressedImage::decode(&m.data).map_err(|e| e.to_string())?;
                        let t = stamp_or(Some(c.header.stamp_ns), m.log_time_ns);
                        frames.push(Frame::compressed(t, c.data)?);
                    }
                    TopicKind::RosImage => {
                        let i = ros::Image::decode(&m.data).map_err(|e| e.to_string())?;
                        let t = stamp_or(Some(i.header.stamp_ns), m.log_time_ns);
                        frames.push(Frame::raw(
                            t,
                            i.width,
                            i.height,
                            &i.encoding,
                            i.step,
                            &i.data,
                        )?);
                    }
                    TopicKind::FoxgloveCompressedImage | TopicKind::FoxgloveRawImage => {
                        use crate::foxglove::FoxgloveImage;
                        let image = crate::foxglove::decode_image(schema, encoding, &m.data)
                            .map_err(|e| e.to_string())?;
                        frames.push(match image {
                            FoxgloveImage::Compressed { stamp_ns, data, .. } => {
                                Frame::compressed(stamp_or(stamp_ns, m.log_time_ns), data)?
                            }
                            FoxgloveImage::Raw {
                                stamp_ns,
                                width,
                                height,
                                encoding,
                                step,
                                data,
                            } => {
                                let t = stamp_or(stamp_ns, m.log_time_ns);
                                Frame::raw(t, width, height, &encoding, step, &data)?
                            }
                        });
                    }
                    TopicKind::RosOdometry => {
                        let o = ros::Odometry::decode(&m.data).map_err(|e| e.to_string())?;
                        poses.push((stamp_or(Some(o.header.stamp_ns), m.log_time_ns), o.pose));
                    }
                    TopicKind::RosPoseStamped => {
                        let p = ros::PoseStamped::decode(&m.data).map_err(|e| e.to_string())?;
                        poses.push((stamp_or(Some(p.header.stamp_ns), m.log_time_ns), p.pose));
                    }
                    TopicKind::FoxglovePoseInFrame => {
                        let (stamp, p) = crate::foxglove::decode_pose(encoding, &m.data)
                            .map_err(|e| e.to_string())?;
                        poses.push((stamp_or(stamp, m.log_time_ns), p));
                    }
                    TopicKind::RosLaserScan => {
                        let s = ros::LaserScan::decode(&m.data).map_err(|e| e.to_string())?;
                        scans.push((stamp_or(Some(s.header.stamp_ns), m.log_time_ns), s.nearest()));
                    }
                    TopicKind::RosTwist | TopicKind::Other => {}
                }
                Ok(())
            })();
            match outcome {
                Ok(()) => counts.used += 1,
                Err(reason) => {
                    counts.skipped += 1;
                    // One reason per kind of fault, not per byte offset.
                    let key = reason.split(": at byte").next().unwrap_or(&reason).to_string();
                    *counts.reasons.entry(key).or_default() += 1;
                }
            }
        }
        for (topic, c) in &summary.topics {
            if c.skipped > 0 {
                let w = format!(
                    "{topic}: {} of {} messages skipped ({:?})",
                    c.skipped,
                    c.skipped + c.used,
                    c.reasons
                );
                tracing::warn!("{w}");
                summary.warnings.push(w);
            }
        }
        if frames.is_empty() {
            return Err(IngestError::Topics(format!(
                "image topic `{image_topic}` has no frame that decodes ({:?}); nothing was written",
                summary.topics.get(&image_topic).map(|c| &c.reasons)
            )));
        }
        frames.sort_by_key(|f| f.t_ns);
        poses.sort_by_key(|p| p.0);
        scans.sort_by_key(|s| s.0);
        let pose_source = match pose_topic.as_deref().and_then(|t| kinds.get(t)).map(|k| k.0) {
            Some(TopicKind::RosOdometry) => "odometry",
            _ => "pose_stamped",
        };
        let gap = (self.cfg.max_pose_gap_s * 1e9) as i64;
        let mut rows = Vec::with_capacity(frames.len());
        for (i, f) in frames.into_iter().enumerate() {
            let pose = pose_at(&poses, f.t_ns, gap);
            match pose {
                Some((_, true)) => summary.poses_exact += 1,
                Some((_, false)) => summary.poses_interpolated += 1,
                None => summary.poses_missing += 1,
            }
            let k = scans.partition_point(|(ts, _)| *ts <= f.t_ns);
            let collision = k
                .checked_sub(1)
                .map(|j| scans[j])
                .filter(|(ts, _)| f.t_ns - ts <= gap)
                .and_then(|(_, r)| r)
                .is_some_and(|r| r < self.cfg.collision_range_m);
            summary.collisions += usize::from(collision);
            rows.push(ObservationRow {
                obs_id: format!("{run_id}-f{i:06}"),
                run_id: run_id.clone(),
                episode_id: None,
                step: i as i64,
                t: TimestampMicros(f.t_ns.div_euclid(1000)),
                pose_x: pose.map(|(p, _)| p.x as f32),
                pose_y: pose.map(|(p, _)| p.y as f32),
                pose_yaw: pose.map(|(p, _)| p.yaw as f32),
                pose_source: match pose {
                    Some((_, true)) => pose_source.into(),
                    Some((_, false)) => "interpolated".into(),
                    None => "none".into(),
                },
                image: f.image,
                image_format: f.format,
                width: f.width as i32,
                height: f.height as i32,
                embedding: None,
                collision,
            });
        }
        summary.frames = rows.len();
        Ok((summary, rows, poses.last().map(|p| p.0)))
    }

    /// Appends `rows`, then (with `with_run`) the `runs` row last.
    async fn commit(
        &self,
        summary: &IngestSummary,
        rows: &[ObservationRow],
        with_run: bool,
    ) -> Result<(), IngestError> {
        let run_id = &summary.run_id;
        let ctx = WriteContext::new("ingest", format!("{run_id}/ingest")).with_params(&self.cfg);
        self.lake.append(rows, &ctx).await?;
        if with_run {
            let config_json = serde_json::to_string(
                &serde_json::json!({ "ingest": &self.cfg, "summary": summary }),
            )
            .map_err(|e| IngestError::Input(e.to_string()))?;
            let names: Vec<&str> =
                summary.files.iter().map(|f| f.rsplit('/').next().unwrap_or(f)).collect();
            let run = RunRow {
                run_id: run_id.clone(),
                kind: "ingest".into(),
                started_at: rows[0].t,
                seed: 0,
                config_json,
                code_version: concat!("alldaynav-ingest ", env!("CARGO_PKG_VERSION")).into(),
                scene: summary.scene.clone(),
                source: format!("mcap:{}", names.join(",")),
            };
            self.lake.append(&[run], &ctx).await?;
        }
        Ok(())
    }
}
