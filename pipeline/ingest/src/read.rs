//! Reading MCAP files (chunked with zstd or lz4, unchunked, summaryless, split over several
//! files) into messages, and finding the topics by their schemas.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::IngestError;

/// What a topic carries, from its schema name and message encoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, serde::Serialize)]
pub enum TopicKind {
    RosCompressedImage,
    RosImage,
    RosOdometry,
    RosPoseStamped,
    RosTwist,
    RosLaserScan,
    FoxgloveCompressedImage,
    FoxgloveRawImage,
    FoxglovePoseInFrame,
    /// A schema this ingest does not read.
    Other,
}

impl TopicKind {
    pub fn classify(schema: &str, message_encoding: &str) -> Self {
        // rosbag2 names types `pkg/msg/Type`; ROS 1 style `pkg/Type` is accepted too.
        let ros = schema.replace("/msg/", "/");
        match (ros.as_str(), message_encoding) {
            ("sensor_msgs/CompressedImage", "cdr") => Self::RosCompressedImage,
            ("sensor_msgs/Image", "cdr") => Self::RosImage,
            ("nav_msgs/Odometry", "cdr") => Self::RosOdometry,
            ("geometry_msgs/PoseStamped", "cdr") => Self::RosPoseStamped,
            ("geometry_msgs/Twist", "cdr") => Self::RosTwist,
            ("sensor_msgs/LaserScan", "cdr") => Self::RosLaserScan,
            ("foxglove.CompressedImage", "protobuf" | "json") => Self::FoxgloveCompressedImage,
            ("foxglove.RawImage", "protobuf" | "json") => Self::FoxgloveRawImage,
            ("foxglove.PoseInFrame", "protobuf" | "json") => Self::FoxglovePoseInFrame,
            _ => Self::Other,
        }
    }
    pub fn is_image(self) -> bool {
        matches!(
            self,
            Self::RosCompressedImage
                | Self::RosImage
                | Self::FoxgloveCompressedImage
                | Self::FoxgloveRawImage
        )
    }
    pub fn is_pose(self) -> bool {
        matches!(self, Self::RosOdometry | Self::RosPoseStamped | Self::FoxglovePoseInFrame)
    }
}

/// A topic found in the recording.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TopicInfo {
    pub topic: String,
    pub schema: String,
    pub message_encoding: String,
    pub kind: TopicKind,
    pub messages: usize,
}

/// One message, owned.
#[derive(Debug, Clone)]
pub struct RawMessage {
    pub topic: String,
    pub log_time_ns: u64,
    pub data: Vec<u8>,
}

/// The messages of a recording, in log-time order, and what was found.
#[derive(Debug, Default)]
pub struct Recording {
    pub files: Vec<PathBuf>,
    pub topics: BTreeMap<String, TopicInfo>,
    pub messages: Vec<RawMessage>,
    /// Key-value metadata records (`alldaynav` holds the simulator scene of our own logs).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    pub warnings: Vec<String>,
}

impl Recording {
    pub fn topic_list(&self) -> String {
        if self.topics.is_empty() {
            return "none".into();
        }
        self.topics
            .values()
            .map(|t| format!("{} ({}, {} messages)", t.topic, t.schema, t.messages))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// The `.mcap` files of the arguments: files as given, folders' `.mcap` files by name (a
/// split recording).
pub fn expand(paths: &[PathBuf]) -> Result<Vec<PathBuf>, IngestError> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut files: Vec<PathBuf> = std::fs::read_dir(p)
                .map_err(|e| IngestError::Io { path: p.display().to_string(), source: e })?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.extension().is_some_and(|x| x == "mcap"))
                .collect();
            files.sort();
            if files.is_empty() {
                return Err(IngestError::Input(format!("{} has no .mcap files", p.display())));
            }
            out.extend(files);
        } else if p.exists() {
            out.push(p.clone());
        } else {
            return Err(IngestError::Input(format!("{} does not exist", p.display())));
        }
    }
    Ok(out)
}

/// Reads one file's messages. A file that ends early (truncated, a chunk that never
/// closes) or fails a CRC is an error naming the file and how many messages came before
/// the fault, unless `allow_truncated`, when those are kept with a warning.
pub fn read_file(
    path: &Path,
    allow_truncated: bool,
    rec: &mut Recording,
) -> Result<(), IngestError> {
    let file = path.display().to_string();
    let bytes =
        std::fs::read(path).map_err(|e| IngestError::Io { path: file.clone(), source: e })?;
    read_bytes(&bytes, &file, allow_truncated, rec)?;
    rec.files.push(path.to_path_buf());
    Ok(())
}

/// [`read_file`] on bytes already in memory; `file` names them in errors.
pub fn read_bytes(
    bytes: &[u8],
    file: &str,
    allow_truncated: bool,
    rec: &mut Recording,
) -> Result<(), IngestError> {
    let file = file.to_string();
    if bytes.len() < 8 || &bytes[..8] != mcap::MAGIC {
        return Err(IngestError::Mcap {
            file,
            reason: "not an MCAP file (no MCAP magic at the start)".into(),
        });
    }
    // Whole files end with the magic; one still being written (or cut off) does not.
    let complete = bytes.ends_with(mcap::MAGIC);
    // The sans-io reader with a record length limit: mcap 0.26's `MessageStream` applies no
    // limit inside chunks, so a corrupt record length there made it allocate that length and
    // abort the process (found by the `mcap_read` fuzz target).
    if let Some(reason) = bad_uncompressed_chunk(bytes) {
        return fail(&file, 0, reason, allow_truncated, rec);
    }
    let read = quietly(|| read_messages(bytes, complete, rec));
    let (n, mut fault) = match read {
        Ok(r) => r,
        // A backstop: the reader's own arithmetic on a malformed record.
        Err(_) => (0, Some("the MCAP reader failed on a malformed record".to_string())),
    };
    if !complete && fault.is_none() {
        fault = Some(
            "the file does not end with the MCAP magic (cut off or still being written)".into(),
        );
    }
    if let Some(reason) = fault {
        fail(&file, n, reason, allow_truncated, rec)?;
    }
    if complete {
        // The summary goes through the same reader code; a summary that breaks it only
        // costs the metadata.
        let metadata = quietly(|| {
            let mut out = Vec::new();
            if let Ok(Some(summary)) = mcap::Summary::read(bytes) {
                for idx in &summary.metadata_indexes {
                    if let Ok(md) = mcap::read::metadata(bytes, idx) {
                        out.push((md.name.clone(), md.metadata.into_iter().collect()));
                    }
                }
            }
            out
        });
        match metadata {
            Ok(found) => rec.metadata.extend(found),
            Err(_) => rec.warnings.push(format!("{file}: the summary section is unreadable")),
        }
    }
    Ok(())
}

thread_local! {
    static QUIET: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f` catching a panic without printing it: mcap 0.26 still has unchecked arithmetic
/// on some malformed uncompressed chunks that the pre-scan does not foresee (overflow
/// panics in builds with overflow checks; found by the `mcap_read` fuzz target), and such a
/// file is a damaged file to report, not a crash. The panic hook is wrapped once; panics
/// outside `quietly` go to the previous hook as before.
fn quietly<T>(f: impl FnOnce() -> T) -> std::thread::Result<T> {
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !QUIET.with(std::cell::Cell::get) {
                previous(info);
            }
        }));
    });
    QUIET.with(|q| q.set(true));
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    QUIET.with(|q| q.set(false));
    r
}

/// A damaged file: an error naming it, or with `allow_truncated` a warning.
fn fail(
    file: &str,
    n: usize,
    reason: String,
    allow_truncated: bool,
    rec: &mut Recording,
) -> Result<(), IngestError> {
    if !allow_truncated {
        return Err(IngestError::Mcap {
            file: file.to_string(),
            reason: format!(
                "unreadable after {n} messages ({reason}); pass --allow-truncated to keep the messages before the fault"
            ),
        });
    }
    let what = format!("{file}: unreadable after {n} messages: {reason}");
    tracing::warn!("{what}");
    rec.warnings.push(what);
    Ok(())
}

/// A chunk whose layout does not add up: a record inside an uncompressed chunk that runs
/// past the chunk's end (mcap 0.26 subtracts its length from what is left of the chunk
/// without a check, an overflow panic found by the `mcap_read` fuzz target), or a header
/// whose fields run past the record. Scanned by hand, not with mcap's parser, so a damaged
/// record before the chunk cannot hide it.
fn bad_uncompressed_chunk(bytes: &[u8]) -> Option<String> {
    const CHUNK: u8 = 0x06;
    let u64_at = |b: &[u8], at: usize| -> Option<u64> {
        b.get(at..at.saturating_add(8)).map(|s| u64::from_le_bytes(s.try_into().unwrap_or([0; 8])))
    };
    let mut pos = mcap::MAGIC.len();
    while let (Some(&op), Some(len)) = (bytes.get(pos), u64_at(bytes, pos + 1)) {
        let start = pos + 9;
        let Some(end) = usize::try_from(len).ok().and_then(|l| start.checked_add(l)) else {
            break;
        };
        // A chunk cut off by the end of the file is still checked as far as it goes.
        let cut = end > bytes.len();
        let Some(body) = bytes.get(start..end.min(bytes.len())) else { break };
        if op == CHUNK {
            // start, end, uncompressed size (u64 each), CRC (u32), compression (string),
            // compressed size (u64), records.
            let name_len =
                body.get(28..32).map(|s| u32::from_le_bytes(s.try_into().unwrap_or([0; 4])));
            let Some(name_len) = name_len else { break };
            let name_end = 32usize.saturating_add(name_len as usize);
            let Some(compressed) = u64_at(body, name_end) else { break };
            let Some(records) = body.get(name_end.saturating_add(8)..) else { break };
            if !cut && compressed > records.len() as u64 {
                return Some(format!(
                    "the chunk at byte {pos} declares {compressed} compressed bytes and holds {}",
                    records.len()
                ));
            }
            if name_len == 0 {
                let mut remaining = compressed;
                let mut rest = &records[..records.len().min(compressed as usize)];
                while remaining > 0 && rest.len() >= 9 {
                    let inner = u64_at(rest, 1).unwrap_or(u64::MAX);
                    if inner.saturating_add(9) > remaining {
                        return Some(format!(
                            "a record in the uncompressed chunk at byte {pos} runs past the chunk's end"
                        ));
                    }
                    remaining -= inner.saturating_add(9);
                    let Some(next) = rest.get((inner as usize).saturating_add(9)..) else { break };
                    rest = next;
                }
            }
        }
        if cut {
            break;
        }
        pos = end;
    }
    None
}

/// The messages of a whole file through the sans-io reader: how many were read, and the
/// fault that stopped it.
fn read_messages(bytes: &[u8], complete: bool, rec: &mut Recording) -> (usize, Option<String>) {
    let mut reader = mcap::sans_io::MessageReader::new_with_options(
        mcap::sans_io::LinearReaderOptions::default()
            .with_record_length_limit(MAX_RECORD_BYTES)
            .with_skip_end_magic(!complete)
            .with_validate_chunk_crcs(true),
    );
    let mut rest = bytes;
    let mut n = 0usize;
    let mut fault: Option<String> = None;
    while let Some(event) = reader.next_event() {
        match event {
            Ok(mcap::sans_io::MessageReadEvent::ReadRequest(need)) => {
                let len = need.min(rest.len());
                reader.insert(len).copy_from_slice(&rest[..len]);
                reader.notify_read(len);
                rest = &rest[len..];
            }
            Ok(mcap::sans_io::MessageReadEvent::Message(m)) => {
                let topic = m.channel.topic.clone();
                let info = rec.topics.entry(topic.clone()).or_insert_with(|| {
                    let schema =
                        m.channel.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default();
                    TopicInfo {
                        kind: TopicKind::classify(&schema, &m.channel.message_encoding),
                        topic: topic.clone(),
                        schema,
                        message_encoding: m.channel.message_encoding.clone(),
                        messages: 0,
                    }
                });
                info.messages += 1;
                if info.kind != TopicKind::Other {
                    rec.messages.push(RawMessage {
                        topic,
                        log_time_ns: m.log_time,
                        data: m.data.into_owned(),
                    });
                }
                n += 1;
            }
            Err(e) => {
                fault = Some(e.to_string());
                break;
            }
        }
    }
    (n, fault)
}

/// The largest record (and decompressed chunk) an ingest reads. rosbag2 and Foxglove write
/// chunks of about 1 MiB and frames far smaller; a length beyond this is a corrupt header.
pub const MAX_RECORD_BYTES: usize = 256 << 20;

/// Reads every file, then orders all messages by log time (a stable sort, so messages of
/// one time keep file order).
pub fn read_all(paths: &[PathBuf], allow_truncated: bool) -> Result<Recording, IngestError> {
    let mut rec = Recording::default();
    for p in expand(paths)? {
        read_file(&p, allow_truncated, &mut rec)?;
    }
    rec.messages.sort_by_key(|m| m.log_time_ns);
    Ok(rec)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classify_ros_and_foxglove() {
        assert_eq!(
            TopicKind::classify("sensor_msgs/msg/CompressedImage", "cdr"),
            TopicKind::RosCompressedImage
        );
        assert_eq!(TopicKind::classify("sensor_msgs/Image", "cdr"), TopicKind::RosImage);
        assert_eq!(
            TopicKind::classify("foxglove.PoseInFrame", "json"),
            TopicKind::FoxglovePoseInFrame
        );
        assert_eq!(TopicKind::classify("std_msgs/msg/String", "cdr"), TopicKind::Other);
        assert_eq!(TopicKind::classify("sensor_msgs/msg/Image", "ros1"), TopicKind::Other);
    }
}

#[cfg(test)]
mod fuzz_findings {
    use super::*;

    /// A record inside a chunk that declares an enormous length: once an abort on
    /// allocation, now an error naming the file.
    #[test]
    fn huge_record_inside_a_chunk_is_an_error() {
        let b = include_bytes!("../testdata/fuzz-mcap-huge-record.mcap");
        let mut rec = Recording::default();
        let e = read_bytes(b, "crash.mcap", false, &mut rec).unwrap_err().to_string();
        assert!(e.contains("crash.mcap") && e.contains("--allow-truncated"), "{e}");
        let mut rec = Recording::default();
        read_bytes(b, "crash.mcap", true, &mut rec).unwrap();
        assert_eq!(rec.warnings.len(), 1);
    }

    /// A record in an uncompressed chunk longer than the chunk: once an overflow panic in
    /// mcap, now an error.
    #[test]
    fn record_overrunning_an_uncompressed_chunk_is_an_error() {
        for b in [
            &include_bytes!("../testdata/fuzz-mcap-chunk-overrun.mcap")[..],
            &include_bytes!("../testdata/fuzz-mcap-chunk-overrun-2.mcap")[..],
        ] {
            let mut rec = Recording::default();
            let e = read_bytes(b, "overrun.mcap", false, &mut rec).unwrap_err().to_string();
            assert!(e.contains("overrun.mcap") && e.contains("chunk"), "{e}");
        }
    }

    /// A malformed chunk the pre-scan misses: mcap panics inside, the read reports it.
    #[test]
    fn reader_panics_become_errors() {
        let b = include_bytes!("../testdata/fuzz-mcap-chunk-overrun-3.mcap");
        let mut rec = Recording::default();
        let e = read_bytes(b, "panic.mcap", false, &mut rec).unwrap_err().to_string();
        assert!(e.contains("panic.mcap"), "{e}");
        // The same in the summary section: the messages stand, the metadata is lost.
        let b = include_bytes!("../testdata/fuzz-mcap-summary-overrun.mcap");
        let mut rec = Recording::default();
        let _ = read_bytes(b, "summary.mcap", true, &mut rec);
    }

    /// Lengths near u64::MAX in a chunk header: the pre-scan itself must not overflow.
    #[test]
    fn pre_scan_lengths_saturate() {
        let b = include_bytes!("../testdata/fuzz-mcap-scan-overflow.mcap");
        let mut rec = Recording::default();
        let _ = read_bytes(b, "overflow.mcap", true, &mut rec);
    }

    #[test]
    fn foxglove_stamp_overflow_is_not_a_panic() {
        let b = include_bytes!("../testdata/fuzz-foxglove-stamp-overflow.bin");
        for enc in ["protobuf", "json"] {
            let _ = crate::foxglove::decode_image("foxglove.CompressedImage", enc, b);
            let _ = crate::foxglove::decode_image("foxglove.RawImage", enc, b);
            let _ = crate::foxglove::decode_pose(enc, b);
        }
    }
}
