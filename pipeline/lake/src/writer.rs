//! Buffered writers: every Lance append is a commit (a version and new files), so rows are
//! buffered and committed in batches.

use std::time::{Duration, Instant};

use alldaynav_schemas::LakeRow;

use crate::{Commit, Lake, Result, WriteContext};

/// When a [`BufferedWriter`] commits: after `max_rows` rows or `max_age` since the first
/// buffered row, whichever comes first, and on every explicit [`BufferedWriter::flush`]
/// (writers flush at the end of each episode). A crash loses at most the unflushed buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommitPolicy {
    pub max_rows: usize,
    #[serde(with = "secs")]
    pub max_age: Duration,
}

mod secs {
    use std::time::Duration;

    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(d: &Duration, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_f64(d.as_secs_f64())
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Duration, D::Error> {
        Ok(Duration::from_secs_f64(f64::deserialize(d)?))
    }
}

impl Default for CommitPolicy {
    fn default() -> Self {
        Self { max_rows: 512, max_age: Duration::from_secs(10) }
    }
}

/// Buffers rows of one table and commits them through the lake in batches.
#[derive(Debug)]
pub struct BufferedWriter<R: LakeRow> {
    ctx: WriteContext,
    policy: CommitPolicy,
    buffer: Vec<R>,
    first_buffered: Option<Instant>,
    commits: Vec<Commit>,
}

impl<R: LakeRow> BufferedWriter<R> {
    pub fn new(ctx: WriteContext, policy: CommitPolicy) -> Self {
        Self { ctx, policy, buffer: Vec::new(), first_buffered: None, commits: Vec::new() }
    }

    /// Buffers a row, committing if the policy says so.
    pub async fn push(&mut self, lake: &Lake, row: R) -> Result<Option<Commit>> {
        self.buffer.push(row);
        let first = *self.first_buffered.get_or_insert_with(Instant::now);
        if self.buffer.len() >= self.policy.max_rows || first.elapsed() >= self.policy.max_age {
            return self.flush(lake).await;
        }
        Ok(None)
    }

    /// Commits whatever is buffered (nothing when empty).
    pub async fn flush(&mut self, lake: &Lake) -> Result<Option<Commit>> {
        if self.buffer.is_empty() {
            return Ok(None);
        }
        let commit = lake.append(&self.buffer, &self.ctx).await?;
        self.buffer.clear();
        self.first_buffered = None;
        self.commits.push(commit.clone());
        Ok(Some(commit))
    }

    /// Rows waiting for a commit.
    pub fn buffered(&self) -> usize {
        self.buffer.len()
    }

    /// Commits made so far.
    pub fn commits(&self) -> &[Commit] {
        &self.commits
    }

    /// The context recorded with each commit; jobs update `reads` as they go.
    pub fn context_mut(&mut self) -> &mut WriteContext {
        &mut self.ctx
    }
}
