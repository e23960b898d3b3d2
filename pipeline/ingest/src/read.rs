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
    /// Camera topics whose schema this ingest knows, in a message encoding it does not read
    /// (e.g. Foxglove's flatbuffer), as `topic (schema in encoding)`.
    pub fn unreadable_image_topics(&self) -> Vec<String> {
        self.topics
            .values()
            .filter(|t| t.kind == TopicKind::Other)
            .filter(|t| {
                ["cdr", "protobuf"].iter().any(|e| TopicKind::classify(&t.schema, e).is_image())
            })
            .map(|t| format!("{} ({} in {} encoding)", t.topic, t.schema, t.message_encoding))
            .collect()
    }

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
    let mut pos = mcap::MAGIC.len();
    while let (Some(&op), Some(len)) = (bytes.get(pos), u64_at(bytes, pos + 1)) {
        let start = pos + 9;
        let Some(end) = usize::try_from(len).ok().and_then(|l| start.checked_add(l)) else {
            break;
        };
        // A chunk cut off by the end of the file is still checked as far as it goes.
        let cut = end > bytes.len();
        let Some(body) = bytes.get(start..end.min(bytes.len())) else { break };
        match check_record(op, body, pos, cut) {
            RecordCheck::Bad(reason) => return Some(reason),
            RecordCheck::Unreadable => break,
            RecordCheck::Fine => {}
        }
        if cut {
            break;
        }
        pos = end;
    }
    None
}

fn u64_at(b: &[u8], at: usize) -> Option<u64> {
    b.get(at..at.saturating_add(8)).map(|s| u64::from_le_bytes(s.try_into().unwrap_or([0; 8])))
}

enum RecordCheck {
    Fine,
    /// A layout that does not add up, with why.
    Bad(String),
    /// Too short to tell: the scan stops, the reader reports it.
    Unreadable,
}

/// One top-level record `op` with `body`, at file offset `pos` (`cut`: the file ends inside
/// it): a chunk whose declared sizes or inner records overrun it is bad.
fn check_record(op: u8, body: &[u8], pos: usize, cut: bool) -> RecordCheck {
    const CHUNK: u8 = 0x06;
    if op != CHUNK {
        return RecordCheck::Fine;
    }
    // start, end, uncompressed size (u64 each), CRC (u32), compression (string),
    // compressed size (u64), records.
    let name_len = body.get(28..32).map(|s| u32::from_le_bytes(s.try_into().unwrap_or([0; 4])));
    let Some(name_len) = name_len else { return RecordCheck::Unreadable };
    let name_end = 32usize.saturating_add(name_len as usize);
    let Some(compressed) = u64_at(body, name_end) else { return RecordCheck::Unreadable };
    let Some(records) = body.get(name_end.saturating_add(8)..) else {
        return RecordCheck::Unreadable;
    };
    if !cut && compressed > records.len() as u64 {
        return RecordCheck::Bad(format!(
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
                return RecordCheck::Bad(format!(
                    "a record in the uncompressed chunk at byte {pos} runs past the chunk's end"
                ));
            }
            remaining -= inner.saturating_add(9);
            let Some(next) = rest.get((inner as usize).saturating_add(9)..) else { break };
            rest = next;
        }
    }
    RecordCheck::Fine
}

/// The messages of a whole file through the sans-io reader: how many were read, and the
/// fault that stopped it.
fn read_messages(bytes: &[u8], complete: bool, rec: &mut Recording) -> (usize, Option<String>) {
    let mut reader = mcap::sans_io::MessageReader::new_with_options(reader_options(!complete));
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
                absorb(m, rec);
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

fn reader_options(skip_end_magic: bool) -> mcap::sans_io::LinearReaderOptions {
    mcap::sans_io::LinearReaderOptions::default()
        .with_record_length_limit(MAX_RECORD_BYTES)
        .with_skip_end_magic(skip_end_magic)
        .with_validate_chunk_crcs(true)
}

/// Counts a message under its topic, and keeps it when its schema is one an ingest reads.
fn absorb(m: mcap::Message<'_>, rec: &mut Recording) {
    let topic = m.channel.topic.clone();
    let info = rec.topics.entry(topic.clone()).or_insert_with(|| {
        let schema = m.channel.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default();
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
        rec.messages.push(RawMessage { topic, log_time_ns: m.log_time, data: m.data.into_owned() });
    }
}

/// An MCAP file read as it grows (`ingest --follow`): each [`Self::poll`] reads only the bytes
/// written since the last one, and the sans-io reader keeps its place between polls, so a
/// poll costs the new messages, not the whole file. Top-level records are handed to the
/// reader only once whole, after the same layout check as a whole-file read; what a poll
/// yields goes into `rec.messages` (the caller drains them) and `rec.topics`.
pub struct GrowingFile {
    path: PathBuf,
    reader: mcap::sans_io::MessageReader,
    /// Bytes of the file read so far.
    offset: u64,
    /// Bytes read but not yet a whole record (the start of one still being written), and
    /// whole, checked records the reader has not asked for yet.
    partial: Vec<u8>,
    ready: std::collections::VecDeque<u8>,
    magic_seen: bool,
    /// Messages read so far.
    pub messages: usize,
    pub complete: bool,
}

impl GrowingFile {
    pub fn new(path: &Path) -> Self {
        Self {
            path: path.to_path_buf(),
            reader: mcap::sans_io::MessageReader::new_with_options(reader_options(true)),
            offset: 0,
            partial: Vec::new(),
            ready: Default::default(),
            magic_seen: false,
            messages: 0,
            complete: false,
        }
    }

    /// Reads what was appended since the last poll; returns how many bytes that was. A
    /// damaged record is an error naming the file and how many messages came before it.
    pub fn poll(&mut self, rec: &mut Recording) -> Result<usize, IngestError> {
        use std::io::{Read, Seek};
        let file = self.path.display().to_string();
        let io = |e| IngestError::Io { path: file.clone(), source: e };
        let mut f = std::fs::File::open(&self.path).map_err(io)?;
        f.seek(std::io::SeekFrom::Start(self.offset)).map_err(io)?;
        let mut fresh = Vec::new();
        f.read_to_end(&mut fresh).map_err(io)?;
        self.push(&fresh, rec)?;
        Ok(fresh.len())
    }

    /// [`Self::poll`] on bytes already read: `bytes` continue the file.
    pub fn push(&mut self, bytes: &[u8], rec: &mut Recording) -> Result<(), IngestError> {
        let file = self.path.display().to_string();
        self.partial.extend_from_slice(bytes);
        self.offset += bytes.len() as u64;
        if !self.magic_seen {
            if self.partial.len() < mcap::MAGIC.len() {
                return Ok(());
            }
            if &self.partial[..mcap::MAGIC.len()] != mcap::MAGIC {
                return Err(IngestError::Mcap {
                    file,
                    reason: "not an MCAP file (no MCAP magic at the start)".into(),
                });
            }
            self.magic_seen = true;
            self.ready.extend(self.partial.drain(..mcap::MAGIC.len()));
        }
        // Whole records only: opcode, u64 length, body. The end magic after the footer is
        // not a record; it is passed on once it is all there.
        let mut pos = 0usize;
        loop {
            let rest = &self.partial[pos..];
            if rest == mcap::MAGIC {
                // The reader (told not to expect it) stops at the footer; the magic only
                // says the file is whole.
                self.complete = true;
                break;
            }
            let (Some(&op), Some(len)) = (rest.first(), u64_at(rest, 1)) else { break };
            let Some(end) = usize::try_from(len).ok().and_then(|l| l.checked_add(9)) else {
                return Err(
                    self.fault(format!("a record at byte {} declares {len} bytes", self.at(pos)))
                );
            };
            if len as usize > MAX_RECORD_BYTES {
                return Err(
                    self.fault(format!("a record at byte {} declares {len} bytes", self.at(pos)))
                );
            }
            if rest.len() < end {
                break;
            }
            if let RecordCheck::Bad(reason) = check_record(op, &rest[9..end], self.at(pos), false) {
                return Err(self.fault(reason));
            }
            pos += end;
        }
        self.ready.extend(self.partial.drain(..pos));
        if self.complete {
            self.partial.clear();
        }
        self.feed(rec, false)
    }

    /// Ends the read: a file that did not end with the MCAP magic gets a warning in `rec`
    /// (the bytes of a record still being written are dropped).
    pub fn finish(&mut self, rec: &mut Recording) -> Result<(), IngestError> {
        self.feed(rec, true)?;
        if !self.complete {
            rec.warnings.push(format!(
                "{}: ended without the MCAP magic ({} bytes of an unfinished record dropped)",
                self.path.display(),
                self.partial.len()
            ));
        }
        Ok(())
    }

    fn at(&self, pos: usize) -> usize {
        (self.offset as usize - self.partial.len()) + pos
    }

    fn fault(&self, reason: String) -> IngestError {
        IngestError::Mcap {
            file: self.path.display().to_string(),
            reason: format!("unreadable after {} messages ({reason})", self.messages),
        }
    }

    /// Gives the reader the checked bytes it asks for; at `eof`, tells it the file ended.
    fn feed(&mut self, rec: &mut Recording, eof: bool) -> Result<(), IngestError> {
        let mut ended = false;
        loop {
            let event = quietly(|| match self.reader.next_event() {
                None => Ok(None),
                Some(Err(e)) => Err(e.to_string()),
                Some(Ok(mcap::sans_io::MessageReadEvent::ReadRequest(need))) => Ok(Some(Err(need))),
                Some(Ok(mcap::sans_io::MessageReadEvent::Message(m))) => {
                    absorb(m, rec);
                    Ok(Some(Ok(())))
                }
            });
            match event {
                Ok(Ok(None)) => return Ok(()),
                Ok(Ok(Some(Ok(())))) => self.messages += 1,
                Ok(Ok(Some(Err(need)))) => {
                    let len = need.min(self.ready.len());
                    if len == 0 {
                        if !eof || ended {
                            return Ok(());
                        }
                        ended = true;
                    }
                    let buf = self.reader.insert(len);
                    for (b, v) in buf.iter_mut().zip(self.ready.drain(..len)) {
                        *b = v;
                    }
                    self.reader.notify_read(len);
                }
                Ok(Err(reason)) => return Err(self.fault(reason)),
                Err(_) => {
                    return Err(self.fault("the MCAP reader failed on a malformed record".into()));
                }
            }
        }
    }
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
mod growing {
    use super::*;

    fn sample() -> Vec<u8> {
        let p =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data_samples/mcap/sim-s1-ros2.mcap");
        std::fs::read(p).unwrap()
    }

    /// A file appended to in odd-sized pieces (cutting records and chunks anywhere) yields,
    /// poll by poll, exactly the messages of a whole-file read, each once, reading only
    /// what was appended.
    #[test]
    fn polls_read_only_new_bytes_and_match_a_whole_read() {
        let bytes = sample();
        let mut whole = Recording::default();
        read_bytes(&bytes, "whole", false, &mut whole).unwrap();
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("growing.mcap");
        std::fs::write(&path, b"").unwrap();
        let mut g = GrowingFile::new(&path);
        let mut rec = Recording::default();
        let mut got = Vec::new();
        let (mut at, mut read) = (0usize, 0usize);
        for piece in [3usize, 5, 1000, 7, 40_000, 1, 65_537].iter().cycle() {
            if at == bytes.len() {
                break;
            }
            let end = (at + piece).min(bytes.len());
            let mut f = std::fs::OpenOptions::new().append(true).open(&path).unwrap();
            std::io::Write::write_all(&mut f, &bytes[at..end]).unwrap();
            at = end;
            read += g.poll(&mut rec).unwrap();
            assert_eq!(read, at, "each poll reads what was appended, once");
            got.append(&mut rec.messages);
        }
        assert!(g.complete);
        assert_eq!(g.poll(&mut rec).unwrap(), 0);
        g.finish(&mut rec).unwrap();
        got.append(&mut rec.messages);
        assert!(rec.warnings.is_empty(), "{:?}", rec.warnings);
        assert_eq!(got.len(), whole.messages.len());
        for (a, b) in got.iter().zip(&whole.messages) {
            assert_eq!((&a.topic, a.log_time_ns, &a.data), (&b.topic, b.log_time_ns, &b.data));
        }
        assert_eq!(rec.topics, whole.topics);
    }

    /// A file that stops mid-record ends with a warning, keeping the whole messages; a
    /// flipped byte inside a chunk is an error naming the file.
    #[test]
    fn unfinished_and_damaged_files() {
        let bytes = sample();
        let tmp = tempfile::tempdir().unwrap();
        let cut = tmp.path().join("cut.mcap");
        // The sample is one chunk: cut in the summary section after it.
        std::fs::write(&cut, &bytes[..bytes.len() - 30]).unwrap();
        let mut g = GrowingFile::new(&cut);
        let mut rec = Recording::default();
        g.poll(&mut rec).unwrap();
        g.finish(&mut rec).unwrap();
        assert!(!g.complete && !rec.messages.is_empty());
        assert!(rec.warnings[0].contains("without the MCAP magic"), "{:?}", rec.warnings);
        let mut flipped = bytes.clone();
        let mid = flipped.len() / 2;
        flipped[mid] ^= 0xff;
        let bad = tmp.path().join("flipped.mcap");
        std::fs::write(&bad, &flipped).unwrap();
        let mut g = GrowingFile::new(&bad);
        let e = g.poll(&mut Recording::default()).unwrap_err().to_string();
        assert!(e.contains("flipped.mcap") && e.contains("unreadable after"), "{e}");
        let junk = tmp.path().join("junk.mcap");
        std::fs::write(&junk, b"not an mcap file").unwrap();
        let e = GrowingFile::new(&junk).poll(&mut Recording::default()).unwrap_err().to_string();
        assert!(e.contains("no MCAP magic"), "{e}");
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
