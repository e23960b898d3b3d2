//! The ingest job: a recording's frames become `observations` rows of a new run, each with
//! the pose interpolated from the pose topic at its timestamp and a collision flag from the
//! nearest laser return; with a velocity command topic, consecutive frames become
//! `transitions` rows whose action is the commands that followed the first (see
//! [`crate::commands`]).

use std::collections::BTreeMap;
use std::path::PathBuf;

use alldaynav_lake::{Lake, RunLease, Scan, WriteContext, WriterRole};
use alldaynav_schemas::{ObservationRow, RunRow, TimestampMicros, TransitionRow, Waypoints};
use serde::{Deserialize, Serialize};

use crate::IngestError;
use crate::commands::{CommandTiming, action_at, horizon_covered};
use crate::frames::{encode_raw, pose_at, probe};
use crate::read::{GrowingFile, RawMessage, Recording, TopicKind, read_all};
use crate::ros::{self, Pose2, Twist};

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
    /// Velocity command topic (`geometry_msgs/msg/Twist`); default: the only one (none: no
    /// transitions, frames only).
    pub command_topic: Option<String>,
    /// One action waypoint per this many seconds (the policy's control period, 5 Hz).
    pub command_period_s: f64,
    /// A command older than this no longer moves the robot (a base controller's watchdog).
    pub command_timeout_s: f64,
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
            command_topic: None,
            command_period_s: 0.2,
            command_timeout_s: 0.5,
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
    pub command_topic: Option<String>,
    /// Transitions written (consecutive frames, with a command topic).
    pub transitions: usize,
    /// Action components beyond the normalised range, clamped to it.
    pub actions_clamped: usize,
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

/// The topics an ingest reads.
#[derive(Debug, Clone, PartialEq)]
struct Topics {
    image: String,
    pose: Option<String>,
    scan: Option<String>,
    command: Option<String>,
    /// `pose_source` of a frame whose pose came straight from a sample.
    pose_source: &'static str,
}

impl Topics {
    fn uses(&self, topic: &str) -> bool {
        [Some(&self.image), self.pose.as_ref(), self.scan.as_ref(), self.command.as_ref()]
            .into_iter()
            .flatten()
            .any(|t| t == topic)
    }
}

/// What a frame's transition needs of it once it is a row.
#[derive(Debug, Clone)]
struct FrameRef {
    obs_id: String,
    t_ns: i64,
    collision: bool,
}

/// Decoded messages, per topic, in arrival order until [`Decoded::sort`].
#[derive(Debug, Default, PartialEq)]
struct Decoded {
    frames: BTreeMap<String, Vec<Frame>>,
    poses: BTreeMap<String, Vec<(i64, Pose2)>>,
    scans: BTreeMap<String, Vec<(i64, Option<f32>)>>,
    commands: BTreeMap<String, Vec<(i64, Twist)>>,
    counts: BTreeMap<String, TopicCounts>,
}

const NONE_POSES: &[(i64, Pose2)] = &[];

/// Below this many messages one thread decodes them (a `--follow` poll's few new ones).
const PARALLEL_DECODE_MIN_MESSAGES: usize = 2_000;

impl Decoded {
    /// Decodes `messages` of the topics `want` keeps; a message that does not decode is
    /// counted under its topic with the reason. Large batches are split into contiguous
    /// parts decoded on the machine's cores and joined in message order, so the result is
    /// the same as one thread's.
    fn decode(
        &mut self,
        rec: &Recording,
        messages: &[RawMessage],
        want: impl Fn(&str) -> bool + Sync,
    ) {
        let threads = if messages.len() < PARALLEL_DECODE_MIN_MESSAGES {
            1
        } else {
            std::thread::available_parallelism().map_or(1, |n| n.get()).min(8)
        };
        self.decode_on(rec, messages, want, threads);
    }

    fn decode_on(
        &mut self,
        rec: &Recording,
        messages: &[RawMessage],
        want: impl Fn(&str) -> bool + Sync,
        threads: usize,
    ) {
        if threads < 2 {
            return self.decode_part(rec, messages, &want);
        }
        let part = messages.len().div_ceil(threads);
        let parts: Vec<Decoded> = std::thread::scope(|scope| {
            let handles: Vec<_> = messages
                .chunks(part)
                .map(|chunk| {
                    let want = &want;
                    scope.spawn(move || {
                        let mut d = Decoded::default();
                        d.decode_part(rec, chunk, want);
                        d
                    })
                })
                .collect();
            // A panic in a part is a bug in a decoder: raise it here as it would have been.
            handles
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
                .collect()
        });
        for d in parts {
            self.append(d);
        }
    }

    /// Appends what a later part of the messages decoded to.
    fn append(&mut self, later: Decoded) {
        fn join<T>(into: &mut BTreeMap<String, Vec<T>>, from: BTreeMap<String, Vec<T>>) {
            for (topic, v) in from {
                into.entry(topic).or_default().extend(v);
            }
        }
        join(&mut self.frames, later.frames);
        join(&mut self.poses, later.poses);
        join(&mut self.scans, later.scans);
        join(&mut self.commands, later.commands);
        for (topic, c) in later.counts {
            let mine = self.counts.entry(topic).or_default();
            mine.used += c.used;
            mine.skipped += c.skipped;
            for (reason, n) in c.reasons {
                *mine.reasons.entry(reason).or_default() += n;
            }
        }
    }

    fn decode_part(
        &mut self,
        rec: &Recording,
        messages: &[RawMessage],
        want: &impl Fn(&str) -> bool,
    ) {
        for m in messages {
            let Some(info) = rec.topics.get(&m.topic) else { continue };
            if !want(&m.topic) {
                continue;
            }
            let (schema, encoding) = (info.schema.as_str(), info.message_encoding.as_str());
            let topic = m.topic.clone();
            let outcome: Result<(), String> = (|| {
                match info.kind {
                    TopicKind::RosCompressedImage => {
                        let c = ros::CompressedImage::decode(&m.data).map_err(|e| e.to_string())?;
                        let t = stamp_or(Some(c.header.stamp_ns), m.log_time_ns)?;
                        self.frames.entry(topic).or_default().push(Frame::compressed(t, c.data)?);
                    }
                    TopicKind::RosImage => {
                        let i = ros::Image::decode(&m.data).map_err(|e| e.to_string())?;
                        let t = stamp_or(Some(i.header.stamp_ns), m.log_time_ns)?;
                        let f = Frame::raw(t, i.width, i.height, &i.encoding, i.step, &i.data)?;
                        self.frames.entry(topic).or_default().push(f);
                    }
                    TopicKind::FoxgloveCompressedImage | TopicKind::FoxgloveRawImage => {
                        use crate::foxglove::FoxgloveImage;
                        let image = crate::foxglove::decode_image(schema, encoding, &m.data)
                            .map_err(|e| e.to_string())?;
                        let f = match image {
                            FoxgloveImage::Compressed { stamp_ns, data, .. } => {
                                Frame::compressed(stamp_or(stamp_ns, m.log_time_ns)?, data)?
                            }
                            FoxgloveImage::Raw {
                                stamp_ns,
                                width,
                                height,
                                encoding,
                                step,
                                data,
                            } => {
                                let t = stamp_or(stamp_ns, m.log_time_ns)?;
                                Frame::raw(t, width, height, &encoding, step, &data)?
                            }
                        };
                        self.frames.entry(topic).or_default().push(f);
                    }
                    TopicKind::RosOdometry => {
                        let o = ros::Odometry::decode(&m.data).map_err(|e| e.to_string())?;
                        let t = stamp_or(Some(o.header.stamp_ns), m.log_time_ns)?;
                        self.poses.entry(topic).or_default().push((t, finite_pose(o.pose)?));
                    }
                    TopicKind::RosPoseStamped => {
                        let p = ros::PoseStamped::decode(&m.data).map_err(|e| e.to_string())?;
                        let t = stamp_or(Some(p.header.stamp_ns), m.log_time_ns)?;
                        self.poses.entry(topic).or_default().push((t, finite_pose(p.pose)?));
                    }
                    TopicKind::FoxglovePoseInFrame => {
                        let (stamp, p) = crate::foxglove::decode_pose(encoding, &m.data)
                            .map_err(|e| e.to_string())?;
                        let t = stamp_or(stamp, m.log_time_ns)?;
                        self.poses.entry(topic).or_default().push((t, finite_pose(p)?));
                    }
                    TopicKind::RosLaserScan => {
                        let s = ros::LaserScan::decode(&m.data).map_err(|e| e.to_string())?;
                        let t = stamp_or(Some(s.header.stamp_ns), m.log_time_ns)?;
                        self.scans.entry(topic).or_default().push((t, s.nearest()));
                    }
                    TopicKind::RosTwist => {
                        // A bare Twist has no header: the log time is its time.
                        let c = ros::Twist::decode(&m.data).map_err(|e| e.to_string())?;
                        let t = stamp_or(None, m.log_time_ns)?;
                        self.commands.entry(topic).or_default().push((t, c));
                    }
                    TopicKind::Other => {}
                }
                Ok(())
            })();
            let counts = self.counts.entry(m.topic.clone()).or_default();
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
    }

    /// Time order (stable: messages of one time keep their order).
    fn sort(&mut self) {
        self.frames.values_mut().for_each(|v| v.sort_by_key(|f| f.t_ns));
        self.poses.values_mut().for_each(|v| v.sort_by_key(|p| p.0));
        self.scans.values_mut().for_each(|v| v.sort_by_key(|p| p.0));
        self.commands.values_mut().for_each(|v| v.sort_by_key(|p| p.0));
    }

    fn poses_of(&self, topic: Option<&String>) -> &[(i64, Pose2)] {
        topic.and_then(|t| self.poses.get(t)).map_or(NONE_POSES, |v| v.as_slice())
    }
    fn scans_of(&self, topic: Option<&String>) -> &[(i64, Option<f32>)] {
        topic.and_then(|t| self.scans.get(t)).map_or(&[], |v| v.as_slice())
    }
    fn commands_of(&self, topic: Option<&String>) -> Option<&[(i64, Twist)]> {
        topic.map(|t| self.commands.get(t).map_or(&[][..], |v| v.as_slice()))
    }
}

#[derive(Debug, PartialEq)]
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

/// The latest time a recording may name, 2200-01-01 in ns since the epoch: later times are
/// faults (u64::MAX once wrapped round to 1677), not a robot's clock.
const LATEST_TIME_NS: i64 = 7_258_118_400_000_000_000;

/// A message's time: its header stamp when it has one, else its log time; refused when
/// neither lies between the epoch and [`LATEST_TIME_NS`].
fn stamp_or(stamp_ns: Option<i64>, log_ns: u64) -> Result<i64, String> {
    let t = match stamp_ns {
        Some(s) if s > 0 => s,
        _ => i64::try_from(log_ns).unwrap_or(i64::MAX),
    };
    if t > LATEST_TIME_NS {
        // One text for every such message, so the skip reasons group.
        return Err("a time after 2200-01-01 (header stamp, or log time)".into());
    }
    Ok(t)
}

/// A pose with a NaN or infinite coordinate is refused, not stored as exact.
fn finite_pose(p: Pose2) -> Result<Pose2, String> {
    if p.x.is_finite() && p.y.is_finite() && p.yaw.is_finite() {
        Ok(p)
    } else {
        Err("a non-finite pose (NaN or infinite x, y or yaw)".into())
    }
}

impl IngestJob<'_> {
    pub async fn run(&self, paths: &[PathBuf]) -> Result<IngestSummary, IngestError> {
        let start = std::time::Instant::now();
        let ms = |since: std::time::Instant| since.elapsed().as_secs_f64() * 1e3;
        let rec = read_all(paths, self.cfg.allow_truncated)?;
        let read_ms = ms(start);
        let topics = self.topics(&rec)?;
        let mut summary = self.summary(&rec, &topics);
        let at = std::time::Instant::now();
        let mut d = Decoded::default();
        d.decode(&rec, &rec.messages, |t| topics.uses(t));
        drop(rec);
        d.sort();
        let decode_ms = ms(at);
        let frames = d.frames.remove(&topics.image).unwrap_or_default();
        if frames.is_empty() {
            return Err(no_frames(&topics, &d));
        }
        let at = std::time::Instant::now();
        let (rows, refs) = self.observation_rows(&topics, &d, frames, 0, &mut summary);
        let trs = self.transition_rows(&topics, &d, &refs, 0..refs.len() - 1, true, &mut summary);
        finish_summary(&mut summary, &d, &topics, rows.len());
        let rows_ms = ms(at);
        // The check that the run is new and the commit are one writer's: held to the end.
        let at = std::time::Instant::now();
        let _lease = self.lake.lease_run(&summary.run_id, WriterRole::Ingest)?;
        self.refuse_existing(&summary.run_id).await?;
        let check_ms = ms(at);
        let at = std::time::Instant::now();
        self.commit(&summary, &rows, &trs, true).await?;
        let commit_ms = ms(at);
        tracing::info!(run = %summary.run_id, frames = summary.frames, transitions = summary.transitions, "ingested");
        tracing::debug!(read_ms, decode_ms, rows_ms, check_ms, commit_ms, "ingest phases");
        Ok(summary)
    }

    async fn refuse_existing(&self, run_id: &str) -> Result<(), IngestError> {
        let quoted = alldaynav_lake::sql_string(run_id);
        let existing: Vec<RunRow> =
            self.lake.read(None, &Scan::default().filter(format!("run_id = {quoted}"))).await?;
        if !existing.is_empty() {
            return Err(IngestError::Input(format!(
                "run `{run_id}` is already in the lake; ingest under another name with --run"
            )));
        }
        Ok(())
    }

    /// `--follow`: ingests a recording that is still being written. Every `poll` the bytes
    /// appended since the last poll are read ([`GrowingFile`]: the reader keeps its place and
    /// only new messages are decoded, so an hour-long recording costs what its new minutes
    /// cost); frames up to the last pose sample (so their poses are final) are committed, and
    /// the transitions whose next frame and 8 periods of commands have arrived, one commit
    /// per poll (the `runs` row comes with the first; a recording without a pose topic
    /// commits its frames when it ends). Ends when the file is complete (it ends with the
    /// MCAP magic) or has not grown for `idle`.
    pub async fn follow(
        &self,
        path: &std::path::Path,
        poll: std::time::Duration,
        idle: std::time::Duration,
    ) -> Result<IngestSummary, IngestError> {
        let mut file = GrowingFile::new(path);
        let mut rec = Recording { files: vec![path.to_path_buf()], ..Default::default() };
        let mut d = Decoded::default();
        let mut committed: Vec<FrameRef> = Vec::new();
        let mut transitions_to = 0usize;
        let mut summary: Option<IngestSummary> = None;
        // Taken with the first frames and held while following.
        let mut _lease: Option<RunLease> = None;
        let mut last_change = std::time::Instant::now();
        loop {
            if file.poll(&mut rec)? > 0 {
                last_change = std::time::Instant::now();
            }
            let last_poll = file.complete || last_change.elapsed() >= idle;
            if last_poll {
                file.finish(&mut rec)?;
            }
            let fresh = std::mem::take(&mut rec.messages);
            // Every topic an ingest can read: which ones are used may only be clear later.
            d.decode(&rec, &fresh, |_| true);
            d.sort();
            let topics = match self.topics(&rec) {
                Ok(t) => t,
                Err(e) if last_poll => return Err(e),
                // Not yet a camera topic: the recording has just begun.
                Err(_) => {
                    tokio::time::sleep(poll).await;
                    continue;
                }
            };
            let s = match &mut summary {
                Some(s) if s.image_topic != topics.image => {
                    return Err(IngestError::Topics(format!(
                        "a second camera topic `{}` appeared after frames of `{}` were committed; name one with --image-topic",
                        topics.image, s.image_topic
                    )));
                }
                Some(s) => {
                    s.pose_topic = topics.pose.clone();
                    s.scan_topic = topics.scan.clone();
                    s.command_topic = topics.command.clone();
                    s
                }
                None => {
                    let s = self.summary(&rec, &topics);
                    _lease = self.lake.lease_run(&s.run_id, WriterRole::Ingest)?;
                    self.refuse_existing(&s.run_id).await?;
                    summary.insert(s)
                }
            };
            // Frames of other camera topics are not kept.
            d.frames.retain(|t, _| *t == topics.image);
            let last_pose = d.poses_of(topics.pose.as_ref()).last().map(|p| p.0);
            let pending = d.frames.entry(topics.image.clone()).or_default();
            let ready = pending
                .iter()
                .take_while(|f| last_poll || last_pose.is_some_and(|p| f.t_ns <= p))
                .count();
            let frames: Vec<Frame> = pending.drain(..ready).collect();
            let (rows, refs) = self.observation_rows(&topics, &d, frames, committed.len(), s);
            committed.extend(refs);
            // A transition waits for the frame after its next one (so `done` is known) and
            // for the commands of its 8 waypoints; at the end, every pair is written.
            let n = committed.len();
            let last_cmd =
                d.commands_of(topics.command.as_ref()).and_then(|c| c.last()).map(|c| c.0);
            let timing = self.timing();
            let upto = if last_poll {
                n.saturating_sub(1)
            } else {
                let mut i = transitions_to;
                while i + 2 < n && horizon_covered(committed[i].t_ns, last_cmd, timing) {
                    i += 1;
                }
                i
            };
            let trs = if topics.command.is_some() && upto > transitions_to {
                let range = transitions_to..upto;
                transitions_to = upto;
                self.transition_rows(&topics, &d, &committed, range, last_poll, s)
            } else {
                Vec::new()
            };
            if !rows.is_empty() || !trs.is_empty() {
                s.frames = n;
                let first = rows.len() == n;
                self.commit(s, &rows, &trs, first).await?;
                tracing::info!(run = %s.run_id, frames = n, transitions = s.transitions, "followed");
            }
            if last_poll {
                let mut s = summary.take().unwrap_or_default();
                if n == 0 {
                    return Err(no_frames(&topics, &d));
                }
                // As of the end: the reader's warnings and whether a pose topic came.
                s.warnings = self.summary(&rec, &topics).warnings;
                if !file.complete {
                    s.warnings.push(format!(
                        "{} stopped growing for {} s before it was complete",
                        path.display(),
                        idle.as_secs()
                    ));
                }
                finish_summary(&mut s, &d, &topics, n);
                return Ok(s);
            }
            tokio::time::sleep(poll).await;
        }
    }

    fn timing(&self) -> CommandTiming {
        CommandTiming {
            period_ns: (self.cfg.command_period_s * 1e9).round() as i64,
            timeout_ns: (self.cfg.command_timeout_s * 1e9).round() as i64,
        }
    }

    fn run_id(&self, rec: &Recording) -> String {
        match &self.cfg.run {
            Some(r) => r.clone(),
            None => rec
                .files
                .first()
                .and_then(|f| f.file_stem())
                .map(|s| s.to_string_lossy().to_string())
                .unwrap_or_else(|| "ingest".into()),
        }
    }

    /// The camera, pose, laser and command topics, named or found by schema.
    fn topics(&self, rec: &Recording) -> Result<Topics, IngestError> {
        let files: Vec<String> = rec.files.iter().map(|f| f.display().to_string()).collect();
        let image = pick(rec, self.cfg.image_topic.as_deref(), "camera image", "--image-topic", TopicKind::is_image)?
            .ok_or_else(|| {
                let unreadable = rec.unreadable_image_topics();
                if !unreadable.is_empty() {
                    return IngestError::Topics(format!(
                        "the camera topics of {} are in a message encoding this ingest does not read: {}. It reads sensor_msgs images in cdr and Foxglove images in protobuf or json; re-record or convert the camera topic to one of those",
                        files.join(", "),
                        unreadable.join(", ")
                    ));
                }
                IngestError::Topics(format!(
                    "no camera image topic in {} (looked for sensor_msgs/msg/CompressedImage, sensor_msgs/msg/Image, foxglove.CompressedImage, foxglove.RawImage); topics found: {}",
                    files.join(", "),
                    rec.topic_list()
                ))
            })?;
        let pose =
            pick(rec, self.cfg.pose_topic.as_deref(), "pose", "--pose-topic", TopicKind::is_pose)?;
        let scan =
            pick(rec, None, "laser scan", "(one laser topic)", |k| k == TopicKind::RosLaserScan)?;
        let command = pick(
            rec,
            self.cfg.command_topic.as_deref(),
            "velocity command",
            "--command-topic",
            |k| k == TopicKind::RosTwist,
        )?;
        let pose_source = match pose.as_ref().and_then(|t| rec.topics.get(t)).map(|i| i.kind) {
            Some(TopicKind::RosOdometry) => "odometry",
            _ => "pose_stamped",
        };
        Ok(Topics { image, pose, scan, command, pose_source })
    }

    fn summary(&self, rec: &Recording, topics: &Topics) -> IngestSummary {
        let mut summary = IngestSummary {
            run_id: self.run_id(rec),
            files: rec.files.iter().map(|f| f.display().to_string()).collect(),
            image_topic: topics.image.clone(),
            pose_topic: topics.pose.clone(),
            scan_topic: topics.scan.clone(),
            command_topic: topics.command.clone(),
            warnings: rec.warnings.clone(),
            scene: rec.metadata.get("alldaynav").and_then(|m| m.get("scene")).cloned(),
            ..Default::default()
        };
        if topics.pose.is_none() {
            let w = format!(
                "no pose topic (nav_msgs/msg/Odometry, geometry_msgs/msg/PoseStamped, foxglove.PoseInFrame) in the recording; poses stay null. Topics: {}",
                rec.topic_list()
            );
            tracing::warn!("{w}");
            summary.warnings.push(w);
        }
        summary
    }

    /// `frames` (sorted) as rows numbered from `first`, with poses and collisions.
    fn observation_rows(
        &self,
        topics: &Topics,
        d: &Decoded,
        frames: Vec<Frame>,
        first: usize,
        summary: &mut IngestSummary,
    ) -> (Vec<ObservationRow>, Vec<FrameRef>) {
        let run_id = summary.run_id.clone();
        let poses = d.poses_of(topics.pose.as_ref());
        let scans = d.scans_of(topics.scan.as_ref());
        let gap = (self.cfg.max_pose_gap_s * 1e9) as i64;
        let mut rows = Vec::with_capacity(frames.len());
        let mut refs = Vec::with_capacity(frames.len());
        for (k, f) in frames.into_iter().enumerate() {
            let i = first + k;
            let pose = pose_at(poses, f.t_ns, gap);
            match pose {
                Some((_, true)) => summary.poses_exact += 1,
                Some((_, false)) => summary.poses_interpolated += 1,
                None => summary.poses_missing += 1,
            }
            let j = scans.partition_point(|(ts, _)| *ts <= f.t_ns);
            let collision = j
                .checked_sub(1)
                .map(|j| scans[j])
                .filter(|(ts, _)| f.t_ns - ts <= gap)
                .and_then(|(_, r)| r)
                .is_some_and(|r| r < self.cfg.collision_range_m);
            summary.collisions += usize::from(collision);
            let obs_id = format!("{run_id}-f{i:06}");
            // The transition's timing keeps the nanoseconds the row's microseconds drop.
            refs.push(FrameRef { obs_id: obs_id.clone(), t_ns: f.t_ns, collision });
            rows.push(ObservationRow {
                obs_id,
                run_id: run_id.clone(),
                episode_id: None,
                step: i as i64,
                t: TimestampMicros(f.t_ns.div_euclid(1000)),
                pose_x: pose.map(|(p, _)| p.x as f32),
                pose_y: pose.map(|(p, _)| p.y as f32),
                pose_yaw: pose.map(|(p, _)| p.yaw as f32),
                pose_source: match pose {
                    Some((_, true)) => topics.pose_source.into(),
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
        (rows, refs)
    }

    /// The transitions from frame `i` to `i + 1` for `i` in `range` (none without a command
    /// topic). The log is one episode (`episode_id` = the run); `done` on the pair that ends
    /// it when `ends`. No goal was given, so `goal_id` is empty, `similarity` NaN and the
    /// success and progress rewards zero; the step and collision rewards are the paper's.
    fn transition_rows(
        &self,
        topics: &Topics,
        d: &Decoded,
        frames: &[FrameRef],
        range: std::ops::Range<usize>,
        ends: bool,
        summary: &mut IngestSummary,
    ) -> Vec<TransitionRow> {
        let Some(commands) = d.commands_of(topics.command.as_ref()) else { return Vec::new() };
        let timing = self.timing();
        let run_id = summary.run_id.clone();
        let mut out = Vec::with_capacity(range.len());
        for i in range {
            let (from, to) = (&frames[i], &frames[i + 1]);
            let (action, clamped) = action_at(commands, from.t_ns, timing);
            summary.actions_clamped += clamped;
            let reward_step = -0.01;
            let reward_collision = if to.collision { -0.1 } else { 0.0 };
            out.push(TransitionRow {
                transition_id: format!("{run_id}-t{i:06}"),
                run_id: run_id.clone(),
                episode_id: run_id.clone(),
                step: i as i64,
                obs_id: from.obs_id.clone(),
                next_obs_id: to.obs_id.clone(),
                goal_id: String::new(),
                action: Waypoints(action),
                stop: false,
                reward: reward_step + reward_collision,
                reward_success: 0.0,
                reward_progress: 0.0,
                reward_step,
                reward_collision,
                similarity: f32::NAN,
                done: ends && i + 2 == frames.len(),
                success: false,
                collision: to.collision,
                // Not a policy's action: what was recorded.
                policy_version: -1,
            });
        }
        summary.transitions += out.len();
        out
    }

    /// Appends `rows`, then `transitions`, then (with `with_run`) the `runs` row last.
    async fn commit(
        &self,
        summary: &IngestSummary,
        rows: &[ObservationRow],
        transitions: &[TransitionRow],
        with_run: bool,
    ) -> Result<(), IngestError> {
        let run_id = &summary.run_id;
        let ctx = WriteContext::new("ingest", format!("{run_id}/ingest")).with_params(&self.cfg);
        if !rows.is_empty() {
            self.lake.append(rows, &ctx).await?;
        }
        if !transitions.is_empty() {
            self.lake.append(transitions, &ctx).await?;
        }
        if with_run && let Some(first) = rows.first() {
            let config_json = serde_json::to_string(
                &serde_json::json!({ "ingest": &self.cfg, "summary": summary }),
            )
            .map_err(|e| IngestError::Input(e.to_string()))?;
            let names: Vec<&str> =
                summary.files.iter().map(|f| f.rsplit('/').next().unwrap_or(f)).collect();
            let run = RunRow {
                run_id: run_id.clone(),
                kind: "ingest".into(),
                started_at: first.t,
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

fn no_frames(topics: &Topics, d: &Decoded) -> IngestError {
    IngestError::Topics(format!(
        "image topic `{}` has no frame that decodes ({:?}); nothing was written",
        topics.image,
        d.counts.get(&topics.image).map(|c| &c.reasons)
    ))
}

/// Per-topic counts of the topics used, and a warning for each with skipped messages.
fn finish_summary(summary: &mut IngestSummary, d: &Decoded, topics: &Topics, frames: usize) {
    summary.frames = frames;
    summary.topics = d
        .counts
        .iter()
        .filter(|(t, _)| topics.uses(t))
        .map(|(t, c)| (t.clone(), c.clone()))
        .collect();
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
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decoding_on_several_threads_gives_one_threads_result() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../data_samples/mcap/sim-s1-ros2.mcap");
        let mut rec = crate::read::read_all(&[path.into()], false).unwrap();
        // A message that does not decode, in the middle, is counted the same way.
        let mut bad = rec.messages[rec.messages.len() / 2].clone();
        bad.data.truncate(3);
        rec.messages.insert(rec.messages.len() / 2, bad);
        let mut one = Decoded::default();
        one.decode_on(&rec, &rec.messages, |_| true, 1);
        assert_eq!(one.frames.values().map(Vec::len).sum::<usize>(), 89);
        assert!(one.counts.values().any(|c| c.skipped == 1));
        for threads in [2, 3, 7] {
            let mut many = Decoded::default();
            many.decode_on(&rec, &rec.messages, |_| true, threads);
            assert!(many == one, "{threads} threads");
        }
    }

    #[test]
    fn times_outside_the_epoch_to_2200_are_refused() {
        assert_eq!(stamp_or(Some(5), 9), Ok(5), "the header stamp first");
        assert_eq!(stamp_or(Some(0), 9), Ok(9), "no stamp: the log time");
        assert!(stamp_or(None, u64::MAX).unwrap_err().contains("2200"), "not 1677");
        assert!(stamp_or(Some(LATEST_TIME_NS + 1), 9).is_err());
        assert_eq!(stamp_or(None, LATEST_TIME_NS as u64), Ok(LATEST_TIME_NS));
    }

    #[test]
    fn non_finite_poses_are_refused() {
        assert!(finite_pose(Pose2 { x: 1.0, y: 2.0, yaw: 0.5 }).is_ok());
        for p in [
            Pose2 { x: f64::NAN, y: 0.0, yaw: 0.0 },
            Pose2 { x: 0.0, y: f64::INFINITY, yaw: 0.0 },
            Pose2 { x: 0.0, y: 0.0, yaw: f64::NEG_INFINITY },
        ] {
            assert!(finite_pose(p).unwrap_err().contains("non-finite"));
        }
    }
}
