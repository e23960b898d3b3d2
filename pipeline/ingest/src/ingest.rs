//! The ingest job: a recording's frames become `observations` rows of a new run, each with
//! the pose interpolated from the pose topic at its timestamp and a collision flag from the
//! nearest laser return.

use std::collections::BTreeMap;
use std::path::PathBuf;

use alldaynav_lake::{Lake, Scan, WriteContext};
use alldaynav_schemas::{ObservationRow, RunRow, TimestampMicros};
use serde::{Deserialize, Serialize};

use crate::IngestError;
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

/// Encodes a raw image (rgb8, bgr8, mono8, rgba8, bgra8) once, as PNG.
fn encode_raw(
    width: u32,
    height: u32,
    encoding: &str,
    step: u32,
    data: &[u8],
) -> Result<Vec<u8>, String> {
    let channels = match encoding {
        "rgb8" | "bgr8" | "8UC3" => 3,
        "mono8" | "8UC1" => 1,
        "rgba8" | "bgra8" => 4,
        other => {
            return Err(format!(
                "raw encoding `{other}` is not supported (rgb8, bgr8, mono8, rgba8, bgra8)"
            ));
        }
    };
    let row = (width * channels) as usize;
    let step = if step == 0 { row } else { step as usize };
    if step < row
        || data.len() < step * (height as usize).saturating_sub(1) + row
        || width == 0
        || height == 0
    {
        return Err(format!(
            "{width}x{height} {encoding} needs {} bytes, the message has {}",
            step * height as usize,
            data.len()
        ));
    }
    let mut rgb = image::RgbImage::new(width, height);
    for y in 0..height as usize {
        let line = &data[y * step..y * step + row];
        for x in 0..width as usize {
            let px = &line[x * channels as usize..(x + 1) * channels as usize];
            let c = match encoding {
                "bgr8" | "bgra8" => [px[2], px[1], px[0]],
                "mono8" | "8UC1" => [px[0]; 3],
                _ => [px[0], px[1], px[2]],
            };
            rgb.put_pixel(x as u32, y as u32, image::Rgb(c));
        }
    }
    let mut out = Vec::new();
    image::DynamicImage::ImageRgb8(rgb)
        .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .map_err(|e| e.to_string())?;
    Ok(out)
}

/// Checks a compressed image decodes; its format and size.
fn probe(data: &[u8]) -> Result<(String, u32, u32), String> {
    let format = match image::guess_format(data) {
        Ok(image::ImageFormat::Jpeg) => "jpeg",
        Ok(image::ImageFormat::Png) => "png",
        Ok(other) => return Err(format!("image format {other:?} is not supported (JPEG or PNG)")),
        Err(e) => return Err(format!("the image does not decode: {e}")),
    };
    let img =
        image::load_from_memory(data).map_err(|e| format!("the image does not decode: {e}"))?;
    Ok((format.into(), img.width(), img.height()))
}

fn stamp_or(stamp_ns: Option<i64>, log_ns: u64) -> i64 {
    match stamp_ns {
        Some(s) if s > 0 => s,
        _ => log_ns as i64,
    }
}

fn lerp_yaw(a: f64, b: f64, w: f64) -> f64 {
    let d = (b - a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    let y = a + w * d;
    (y + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

/// The pose at `t` from time-sorted samples: exact within 1 ms, interpolated between
/// samples at most `gap` apart, else none.
pub fn pose_at(samples: &[(i64, Pose2)], t: i64, gap_ns: i64) -> Option<(Pose2, bool)> {
    let i = samples.partition_point(|(ts, _)| *ts < t);
    let exact = |k: usize| {
        samples.get(k).filter(|(ts, _)| (ts - t).abs() <= 1_000_000).map(|(_, p)| (*p, true))
    };
    if let Some(e) = exact(i).or_else(|| i.checked_sub(1).and_then(exact)) {
        return Some(e);
    }
    let (a, b) = (samples.get(i.checked_sub(1)?)?, samples.get(i)?);
    if b.0 - a.0 > gap_ns {
        return None;
    }
    let w = (t - a.0) as f64 / (b.0 - a.0) as f64;
    let p = Pose2 {
        x: a.1.x + w * (b.1.x - a.1.x),
        y: a.1.y + w * (b.1.y - a.1.y),
        yaw: lerp_yaw(a.1.yaw, b.1.yaw, w),
    };
    Some((p, false))
}

impl IngestJob<'_> {
    pub async fn run(&self, paths: &[PathBuf]) -> Result<IngestSummary, IngestError> {
        let rec = read_all(paths, self.cfg.allow_truncated)?;
        let first = rec.files.first().cloned().unwrap_or_default();
        let run_id = match &self.cfg.run {
            Some(r) => r.clone(),
            None => first
                .file_stem()
                .map(|s| s.to_string_lossy().to_string())
                .unwrap_or_else(|| "ingest".into()),
        };
        let files: Vec<String> = rec.files.iter().map(|f| f.display().to_string()).collect();
        let image_topic = pick(&rec, self.cfg.image_topic.as_deref(), "camera image", "--image-topic", TopicKind::is_image)?
            .ok_or_else(|| {
                IngestError::Topics(format!(
                    "no camera image topic in {} (looked for sensor_msgs/msg/CompressedImage, sensor_msgs/msg/Image, foxglove.CompressedImage, foxglove.RawImage); topics found: {}",
                    files.join(", "),
                    rec.topic_list()
                ))
            })?;
        let pose_topic =
            pick(&rec, self.cfg.pose_topic.as_deref(), "pose", "--pose-topic", TopicKind::is_pose)?;
        let scan_topic =
            pick(&rec, None, "laser scan", "(one laser topic)", |k| k == TopicKind::RosLaserScan)?;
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
        let quoted = run_id.replace('\'', "''");
        let existing: Vec<RunRow> =
            self.lake.read(None, &Scan::default().filter(format!("run_id = '{quoted}'"))).await?;
        if !existing.is_empty() {
            return Err(IngestError::Input(format!(
                "run `{run_id}` is already in the lake; ingest under another name with --run"
            )));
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
                        let (format, width, height) = probe(&c.data)?;
                        frames.push(Frame {
                            t_ns: stamp_or(Some(c.header.stamp_ns), m.log_time_ns),
                            image: c.data,
                            format,
                            width,
                            height,
                        });
                    }
                    TopicKind::RosImage => {
                        let i = ros::Image::decode(&m.data).map_err(|e| e.to_string())?;
                        let png = encode_raw(i.width, i.height, &i.encoding, i.step, &i.data)?;
                        frames.push(Frame {
                            t_ns: stamp_or(Some(i.header.stamp_ns), m.log_time_ns),
                            image: png,
                            format: "png".into(),
                            width: i.width,
                            height: i.height,
                        });
                    }
                    TopicKind::FoxgloveCompressedImage | TopicKind::FoxgloveRawImage => {
                        match crate::foxglove::decode_image(schema, encoding, &m.data)
                            .map_err(|e| e.to_string())?
                        {
                            crate::foxglove::FoxgloveImage::Compressed {
                                stamp_ns, data, ..
                            } => {
                                let (format, width, height) = probe(&data)?;
                                frames.push(Frame {
                                    t_ns: stamp_or(stamp_ns, m.log_time_ns),
                                    image: data,
                                    format,
                                    width,
                                    height,
                                });
                            }
                            crate::foxglove::FoxgloveImage::Raw {
                                stamp_ns,
                                width,
                                height,
                                encoding,
                                step,
                                data,
                            } => {
                                let png = encode_raw(width, height, &encoding, step, &data)?;
                                frames.push(Frame {
                                    t_ns: stamp_or(stamp_ns, m.log_time_ns),
                                    image: png,
                                    format: "png".into(),
                                    width,
                                    height,
                                });
                            }
                        }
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
        let config_json =
            serde_json::to_string(&serde_json::json!({ "ingest": &self.cfg, "summary": &summary }))
                .map_err(|e| IngestError::Input(e.to_string()))?;
        let ctx = WriteContext::new("ingest", format!("{run_id}/ingest")).with_params(&self.cfg);
        self.lake.append(&rows, &ctx).await?;
        let run = RunRow {
            run_id: run_id.clone(),
            kind: "ingest".into(),
            started_at: rows[0].t,
            seed: 0,
            config_json,
            code_version: concat!("alldaynav-ingest ", env!("CARGO_PKG_VERSION")).into(),
            scene: summary.scene.clone(),
            source: format!(
                "mcap:{}",
                files
                    .iter()
                    .map(|f| f.rsplit('/').next().unwrap_or(f))
                    .collect::<Vec<_>>()
                    .join(",")
            ),
        };
        self.lake.append(&[run], &ctx).await?;
        tracing::info!(run = %run_id, frames = summary.frames, "ingested");
        Ok(summary)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poses_interpolate_and_wrap() {
        let s = vec![
            (0, Pose2 { x: 0.0, y: 0.0, yaw: 3.0 }),
            (100_000_000, Pose2 { x: 1.0, y: 2.0, yaw: -3.0 }),
            (2_000_000_000, Pose2 { x: 5.0, y: 5.0, yaw: 0.0 }),
        ];
        let (p, exact) = pose_at(&s, 50_000_000, 500_000_000).unwrap();
        assert!(!exact && (p.x - 0.5).abs() < 1e-9 && (p.y - 1.0).abs() < 1e-9);
        // Halfway from 3.0 to -3.0 rad the short way round is near pi, not 0.
        assert!(p.yaw.abs() > 3.1, "{}", p.yaw);
        assert!(pose_at(&s, 100_500_000, 500_000_000).unwrap().1, "within 1 ms is exact");
        assert!(pose_at(&s, 1_000_000_000, 500_000_000).is_none(), "samples too far apart");
        assert!(pose_at(&s, 3_000_000_000, 500_000_000).is_none(), "after the last sample");
    }

    #[test]
    fn raw_images_encode_once_as_png() {
        let bgr = [0u8, 0, 255, 0, 255, 0]; // red, green
        let png = encode_raw(2, 1, "bgr8", 6, &bgr).unwrap();
        let img = image::load_from_memory(&png).unwrap().to_rgb8();
        assert_eq!(img.get_pixel(0, 0).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(1, 0).0, [0, 255, 0]);
        assert!(encode_raw(2, 1, "rgb8", 6, &bgr[..4]).unwrap_err().contains("needs"));
        assert!(encode_raw(2, 1, "yuv422", 4, &bgr).unwrap_err().contains("not supported"));
        let mono = encode_raw(1, 1, "mono8", 1, &[7]).unwrap();
        assert_eq!(image::load_from_memory(&mono).unwrap().to_rgb8().get_pixel(0, 0).0, [7, 7, 7]);
    }
}
