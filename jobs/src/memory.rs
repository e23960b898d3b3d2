//! The self-evolving memory as lake jobs (DESIGN.md section 4, "Memory"): keyframe
//! candidates from an observation stream, and the memory update that inserts, replaces or
//! skips each, every decision a `memory_events` row with the numbers that decided it.
//!
//! - keyframes: every `capture_every` steps, a candidate when `1 - cos(e_t, e_last) >
//!   change_threshold` (the first sampled frame of an episode is always one);
//! - update: the nearest memory entry by cosine (a LanceDB vector search on `memory`); novel
//!   when the best similarity is `<= duplicate_threshold`: captioned by the VLM and inserted;
//!   otherwise entry j's image, timestamp and embedding are replaced only if
//!   `e_new . E_txt(d_j) > e_j . E_txt(d_j)` (its caption d_j stays). A candidate that is the
//!   same view again (similarity >= 0.999) is `skip_duplicate`; one that does not align
//!   better is `skip_worse`.

use alldaynav_lake::{Lake, Scan, WriteContext};
use alldaynav_models::{ImageTextEmbedder, Vlm, VlmFrame, cosine};
use alldaynav_schemas::{
    Embedding, KeyframeRow, LakeRow, MemoryEventKind, MemoryEventRow, MemoryRow, ObservationRow,
    RunRow,
};
use alldaynav_sim::{SimConfig, Simulator};
use serde::{Deserialize, Serialize};

use crate::JobError;

/// Similarity at or above which a candidate is the same view as its match.
const SAME_VIEW: f32 = 0.999;

/// Every memory hyperparameter; defaults from the paper.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MemoryConfig {
    /// Sample a frame every this many steps.
    pub capture_every: i64,
    /// Candidate when `1 - cos(e_t, e_last)` exceeds this.
    pub change_threshold: f32,
    /// Novel when the best match's cosine is at most this.
    pub duplicate_threshold: f32,
    /// The "no cross-episode memory" ablation: memory starts empty each episode.
    pub clear_each_episode: bool,
    /// `false` inserts every candidate, with no duplicate search and no replacement (the
    /// ReMEmbR-style baseline's memory, with `change_threshold` below 0 so that every sampled
    /// frame is a candidate).
    pub dedup: bool,
    /// Use the ANN index for the nearest-entry search when the table has one.
    pub use_index: bool,
    /// Build the ANN index once the memory has this many entries (0: never); exact search
    /// below it. See BENCHMARKS.md, "Memory lookup", for where the index starts to pay.
    pub index_min_entries: u64,
    /// Decisions per commit (a batch also ends with its episode). Changes no decision, only
    /// how many lake versions a build makes.
    pub commit_every: usize,
    /// Compact the memory table's fragments after this many commits to it (0: never); each
    /// upsert adds a fragment, and a search visits every fragment.
    pub compact_every: usize,
}

impl Default for MemoryConfig {
    fn default() -> Self {
        Self {
            capture_every: 5,
            change_threshold: 0.15,
            duplicate_threshold: 0.7,
            clear_each_episode: false,
            dedup: true,
            use_index: true,
            index_min_entries: 10_000,
            commit_every: 64,
            compact_every: 16,
        }
    }
}

impl MemoryConfig {
    /// The paper's rules with the thresholds of an embedder's `calibration.json`
    /// (`alldaynav eval embedder --save-to-model`).
    pub fn calibrated(path: &std::path::Path) -> Result<Self, JobError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| JobError::Io { path: path.display().to_string(), source: e })?;
        let v: serde_json::Value = serde_json::from_str(&text)?;
        let t = &v["thresholds"];
        let get = |k: &str| {
            t[k].as_f64().map(|x| x as f32).ok_or_else(|| {
                JobError::Config(format!("{} has no thresholds.{k}", path.display()))
            })
        };
        Ok(Self {
            change_threshold: get("change")?,
            duplicate_threshold: get("duplicate")?,
            ..Self::default()
        })
    }
}

/// Picks keyframe candidates from one episode's embeddings in step order.
#[derive(Debug, Clone)]
pub struct KeyframeSelector {
    every: i64,
    threshold: f32,
    last: Option<Vec<f32>>,
}

impl KeyframeSelector {
    pub fn new(cfg: &MemoryConfig) -> Self {
        Self { every: cfg.capture_every.max(1), threshold: cfg.change_threshold, last: None }
    }

    /// The change score when the frame at `step` is a candidate.
    pub fn offer(&mut self, step: i64, e: &[f32]) -> Option<f32> {
        if step % self.every != 0 {
            return None;
        }
        let change = match &self.last {
            None => 1.0,
            Some(last) => 1.0 - cosine(last, e),
        };
        if self.last.is_none() || change > self.threshold {
            self.last = Some(e.to_vec());
            Some(change)
        } else {
            None
        }
    }
}

/// The `keyframes` row of a candidate frame.
pub fn keyframe_row(o: &ObservationRow, change: f32, embedding: &[f32]) -> KeyframeRow {
    KeyframeRow {
        keyframe_id: format!("kf-{}", o.obs_id),
        run_id: o.run_id.clone(),
        obs_id: o.obs_id.clone(),
        step: o.step,
        t: o.t,
        change_score: change,
        embedding: Embedding(embedding.to_vec()),
    }
}

/// A keyframe candidate for the memory update.
#[derive(Debug, Clone)]
pub struct Candidate {
    pub obs: ObservationRow,
    pub embedding: Vec<f32>,
    /// For the built-in VLM: the renderer's ground truth of the frame.
    pub meta: Option<alldaynav_sim::RenderMeta>,
}

/// What every memory commit records in lineage, so a replay can run the same way.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MemoryParams {
    pub memory: MemoryConfig,
    pub embedder: String,
    pub vlm: String,
}

/// One thing to decide, in arrival order.
#[derive(Debug, Clone)]
enum Item {
    Candidate(Box<Candidate>),
    /// Could not even be a candidate (its image or embedding is bad).
    Rejected {
        obs: Box<ObservationRow>,
        reason: String,
    },
}

impl Item {
    fn obs(&self) -> &ObservationRow {
        match self {
            Item::Candidate(c) => &c.obs,
            Item::Rejected { obs, .. } => obs,
        }
    }
}

/// An entry this batch inserted or replaced, not yet committed.
#[derive(Debug, Clone)]
struct PendingEntry {
    row: MemoryRow,
    /// False while its caption is still to be written (an insert of this batch).
    captioned: bool,
}

/// A caption and its text embedding, or why the VLM or the embedder could not give them.
type CaptionResult = Result<(String, Vec<f32>), String>;

/// The nearest entry found for a candidate.
struct Match {
    row: MemoryRow,
    similarity: f32,
    captioned: bool,
}

/// The memory update: decides candidates one at a time against the memory table (a LanceDB
/// vector search at the batch's base version) plus the batch's own uncommitted entries, and
/// commits a batch of decisions at once (every `commit_every` decisions, at each episode's
/// end and on [`MemoryUpdateJob::flush`]): one commit per table per batch.
///
/// Captioning is off the decision path: an insert's caption is written only when a later
/// decision needs it (a candidate matched the new entry) or when the batch commits, and then
/// for every waiting entry at once, concurrently. The decisions are the same as captioning
/// each insert at once: a decision reads a caption only through its match, which is
/// captioned first, and a caption that fails turns its insert into a `reject` and the batch
/// is decided again from its start with that outcome known (captions are cached, so
/// nothing is asked twice).
pub struct MemoryUpdateJob<'a> {
    lake: &'a Lake,
    embedder: &'a dyn ImageTextEmbedder,
    vlm: &'a dyn Vlm,
    cfg: MemoryConfig,
    writer: String,
    /// The lake state this batch reads.
    base: Option<alldaynav_lake::Snapshot>,
    /// This batch's items and, for the first `events.len()` of them, their decisions.
    items: Vec<Item>,
    events: Vec<MemoryEventRow>,
    entries: std::collections::BTreeMap<String, PendingEntry>,
    keyframes: Vec<KeyframeRow>,
    /// Per observation id, for inserts of this batch.
    captions: std::collections::BTreeMap<String, CaptionResult>,
    episode: Option<Option<String>>,
    /// The "no cross-episode memory" ablation: the committed entries of this episode.
    episode_entries: std::collections::BTreeSet<String>,
    committed: Vec<MemoryEventRow>,
    memory_commits: usize,
    /// The memory table at the batch's version, searched in process (`None` where the
    /// memory is too large for one, or at another version: then LanceDB answers).
    mirror: Option<crate::memory_mirror::MemoryMirror>,
}

impl<'a> MemoryUpdateJob<'a> {
    pub fn new(
        lake: &'a Lake,
        embedder: &'a dyn ImageTextEmbedder,
        vlm: &'a dyn Vlm,
        cfg: MemoryConfig,
        writer: impl Into<String>,
    ) -> Self {
        Self {
            lake,
            embedder,
            vlm,
            cfg,
            writer: writer.into(),
            base: None,
            mirror: None,
            items: Vec::new(),
            events: Vec::new(),
            entries: Default::default(),
            keyframes: Vec::new(),
            captions: Default::default(),
            episode: None,
            episode_entries: Default::default(),
            committed: Vec::new(),
            memory_commits: 0,
        }
    }

    pub fn params(&self) -> MemoryParams {
        MemoryParams {
            memory: self.cfg.clone(),
            embedder: self.embedder.name().to_string(),
            vlm: self.vlm.name().to_string(),
        }
    }

    /// Decisions offered so far, committed or not.
    pub fn decisions(&self) -> usize {
        self.committed.len() + self.items.len()
    }

    /// Every committed decision since this job started, in decision order.
    pub fn committed_events(&self) -> &[MemoryEventRow] {
        &self.committed
    }

    fn ctx(&self, job: &str, reads: &[&str]) -> WriteContext {
        let ctx = WriteContext::new(job, &self.writer).with_params(&self.params());
        match &self.base {
            Some(s) => ctx.reading(s, reads),
            None => ctx,
        }
    }

    /// Starts a batch on a new episode when `obs` opens one.
    async fn enter(&mut self, obs: &ObservationRow) -> Result<(), JobError> {
        if self.episode.as_ref() != Some(&obs.episode_id) {
            self.flush().await?;
            self.episode = Some(obs.episode_id.clone());
            self.episode_entries.clear();
        }
        if self.base.is_none() {
            let base = self.lake.snapshot().await.map_err(JobError::Lake)?;
            self.refresh_mirror(base.versions["memory"]).await?;
            self.base = Some(base);
        }
        Ok(())
    }

    /// Keeps the mirror at the memory table's `version`: reloaded from the lake when it holds
    /// another, dropped when the memory is too large for one.
    async fn refresh_mirror(&mut self, version: u64) -> Result<(), JobError> {
        let cap = match (self.cfg.use_index, self.cfg.index_min_entries) {
            (true, n) if n > 0 => n.min(crate::memory_mirror::MIRROR_MAX_ENTRIES),
            _ => crate::memory_mirror::MIRROR_MAX_ENTRIES,
        };
        if self.mirror.as_ref().is_some_and(|m| m.version() == version && (m.len() as u64) < cap) {
            return Ok(());
        }
        let rows = self.lake.count_rows("memory", Some(version)).await.map_err(JobError::Lake)?;
        self.mirror = if rows < cap {
            Some(crate::memory_mirror::MemoryMirror::load(self.lake, version).await?)
        } else {
            None
        };
        Ok(())
    }

    /// Records a keyframe candidate (written with the batch's commit).
    pub fn keyframe(&mut self, row: KeyframeRow) {
        self.keyframes.push(row);
    }

    /// Records that an observation could not be decided, and why.
    pub async fn reject(&mut self, obs: ObservationRow, reason: String) -> Result<(), JobError> {
        tracing::warn!(obs = %obs.obs_id, %reason, "memory candidate rejected");
        self.enter(&obs).await?;
        self.items.push(Item::Rejected { obs: Box::new(obs), reason });
        self.settle().await?;
        self.flush_if_full().await
    }

    /// Decides one candidate (written with the batch's commit).
    pub async fn offer(&mut self, c: Candidate) -> Result<(), JobError> {
        self.enter(&c.obs).await?;
        self.items.push(Item::Candidate(Box::new(c)));
        self.settle().await?;
        self.flush_if_full().await
    }

    async fn flush_if_full(&mut self) -> Result<(), JobError> {
        if self.items.len() >= self.cfg.commit_every.max(1) {
            self.flush().await?;
        }
        Ok(())
    }

    /// Decides every undecided item of the batch, captioning entries when a decision needs
    /// their caption.
    async fn settle(&mut self) -> Result<(), JobError> {
        while self.events.len() < self.items.len() {
            let i = self.events.len();
            match self.decide(i).await? {
                Some(event) => self.events.push(event),
                None => self.caption_waiting().await?,
            }
        }
        Ok(())
    }

    /// The nearest visible entry: the committed table's (from the mirror or through LanceDB,
    /// without the entries this batch changed) or this batch's own, whichever is more similar.
    async fn nearest(&self, e: &[f32]) -> Result<Option<Match>, JobError> {
        let search_lake = !self.cfg.clear_each_episode
            || self.episode_entries.iter().any(|id| !self.entries.contains_key(id));
        let base = self.base.as_ref().map(|s| s.versions["memory"]);
        let mut best: Option<Match> = if !search_lake {
            None
        } else {
            match self.mirror.as_ref().filter(|m| Some(m.version()) == base) {
                Some(m) => {
                    let clear = self.cfg.clear_each_episode;
                    let visible = |id: &str| {
                        !self.entries.contains_key(id)
                            && (!clear || self.episode_entries.contains(id))
                    };
                    m.nearest(e, visible).map(|(row, similarity)| Match {
                        row: row.clone(),
                        similarity,
                        captioned: true,
                    })
                }
                None => self.lake_nearest(e, base).await?,
            }
        };
        for p in self.entries.values() {
            let similarity = cosine(e, &p.row.embedding.0);
            let better = match &best {
                None => true,
                Some(b) => {
                    similarity > b.similarity
                        || (similarity == b.similarity && p.row.entry_id < b.row.entry_id)
                }
            };
            if better {
                best = Some(Match { row: p.row.clone(), similarity, captioned: p.captioned });
            }
        }
        Ok(best)
    }

    /// The nearest committed entry through LanceDB at `base`, with the same visibility as the
    /// mirror's (this batch's changed entries hidden; this episode's alone when memory is
    /// cleared each episode).
    async fn lake_nearest(&self, e: &[f32], base: Option<u64>) -> Result<Option<Match>, JobError> {
        let quote = |id: &String| alldaynav_lake::sql_string(id);
        let mut filters = Vec::new();
        if self.cfg.clear_each_episode {
            let visible: Vec<String> = self
                .episode_entries
                .iter()
                .filter(|id| !self.entries.contains_key(*id))
                .map(quote)
                .collect();
            if !visible.is_empty() {
                filters.push(format!("entry_id IN ({})", visible.join(", ")));
            }
        }
        if !self.entries.is_empty() {
            let changed: Vec<String> = self.entries.keys().map(quote).collect();
            filters.push(format!("entry_id NOT IN ({})", changed.join(", ")));
        }
        let filter = (!filters.is_empty()).then(|| filters.join(" AND "));
        let hits = self
            .lake
            .nearest("memory", "embedding", e, 1, base, self.cfg.use_index, filter.as_deref())
            .await
            .map_err(JobError::Lake)?;
        let Some(b) = hits.iter().find(|b| b.num_rows() > 0) else {
            return Ok(None);
        };
        let row = MemoryRow::from_batch(b).map_err(|e| JobError::Config(e.to_string()))?;
        // Our own cosine, so a decision's numbers do not depend on which side (lake or
        // batch) the entry was on.
        Ok(row.into_iter().next().map(|row| {
            let similarity = cosine(e, &row.embedding.0);
            Match { row, similarity, captioned: true }
        }))
    }

    /// The decision of item `i`, or `None` when it needs a caption not yet written.
    async fn decide(&mut self, i: usize) -> Result<Option<MemoryEventRow>, JobError> {
        let memory_version = self.base.as_ref().map_or(0, |s| s.versions["memory"]) as i64;
        let obs = self.items[i].obs();
        let mut event = MemoryEventRow {
            event_id: format!("ev-{}", obs.obs_id),
            run_id: obs.run_id.clone(),
            t: obs.t,
            kind: String::new(),
            entry_id: None,
            obs_id: obs.obs_id.clone(),
            similarity: None,
            align_new: None,
            align_old: None,
            memory_version,
            reason: None,
        };
        let c = match &self.items[i] {
            Item::Rejected { reason, .. } => {
                event.kind = MemoryEventKind::Reject.to_string();
                event.reason = Some(reason.clone());
                return Ok(Some(event));
            }
            Item::Candidate(c) => c.clone(),
        };
        let obs = &c.obs;
        // Without dedup (the ReMEmbR-style baseline) every candidate is a new entry.
        let nearest = if self.cfg.dedup { self.nearest(&c.embedding).await? } else { None };
        match nearest {
            Some(m) if m.similarity > self.cfg.duplicate_threshold => {
                if !m.captioned {
                    return Ok(None);
                }
                let entry = m.row;
                let cap = &entry.caption_embedding.0;
                let align_new = cosine(&c.embedding, cap);
                let align_old = cosine(&entry.embedding.0, cap);
                event.similarity = Some(m.similarity);
                event.align_new = Some(align_new);
                event.align_old = Some(align_old);
                event.entry_id = Some(entry.entry_id.clone());
                if m.similarity >= SAME_VIEW {
                    event.kind = MemoryEventKind::SkipDuplicate.to_string();
                } else if align_new > align_old {
                    event.kind = MemoryEventKind::Replace.to_string();
                    let replaced = MemoryRow {
                        image: obs.image.clone(),
                        image_format: obs.image_format.clone(),
                        timestamp: obs.t,
                        embedding: Embedding(c.embedding.clone()),
                        pose_x: obs.pose_x,
                        pose_y: obs.pose_y,
                        pose_yaw: obs.pose_yaw,
                        source_obs_id: obs.obs_id.clone(),
                        revision: entry.revision + 1,
                        ..entry
                    };
                    self.entries.insert(
                        replaced.entry_id.clone(),
                        PendingEntry { row: replaced, captioned: true },
                    );
                } else {
                    event.kind = MemoryEventKind::SkipWorse.to_string();
                }
            }
            other => {
                event.similarity = other.map(|m| m.similarity);
                let (caption, caption_embedding, captioned) = match self.captions.get(&obs.obs_id) {
                    Some(Err(reason)) => {
                        event.kind = MemoryEventKind::Reject.to_string();
                        event.reason = Some(reason.clone());
                        return Ok(Some(event));
                    }
                    Some(Ok((caption, e))) => (caption.clone(), e.clone(), true),
                    None => (String::new(), Vec::new(), false),
                };
                let entry_id = format!("mem-{}", obs.obs_id);
                let row = MemoryRow {
                    entry_id: entry_id.clone(),
                    image: obs.image.clone(),
                    image_format: obs.image_format.clone(),
                    caption,
                    timestamp: obs.t,
                    embedding: Embedding(c.embedding.clone()),
                    caption_embedding: Embedding(caption_embedding),
                    pose_x: obs.pose_x,
                    pose_y: obs.pose_y,
                    pose_yaw: obs.pose_yaw,
                    source_obs_id: obs.obs_id.clone(),
                    revision: 0,
                };
                self.entries.insert(entry_id.clone(), PendingEntry { row, captioned });
                event.kind = MemoryEventKind::Insert.to_string();
                event.entry_id = Some(entry_id);
            }
        }
        tracing::debug!(obs = %obs.obs_id, kind = %event.kind, similarity = ?event.similarity, "memory decision");
        Ok(Some(event))
    }

    /// Captions every entry of the batch still waiting for one, concurrently. When one
    /// fails, the batch is decided again from its start.
    async fn caption_waiting(&mut self) -> Result<(), JobError> {
        let waiting: Vec<(String, VlmFrame)> = self
            .items
            .iter()
            .filter_map(|item| match item {
                Item::Candidate(c)
                    if self
                        .entries
                        .get(&format!("mem-{}", c.obs.obs_id))
                        .is_some_and(|p| !p.captioned) =>
                {
                    Some((
                        c.obs.obs_id.clone(),
                        VlmFrame { image: c.obs.image.clone(), meta: c.meta.clone() },
                    ))
                }
                _ => None,
            })
            .collect();
        if waiting.is_empty() {
            return Ok(());
        }
        let vlm = self.vlm;
        let answers = futures::future::join_all(waiting.iter().map(|(_, f)| vlm.caption(f))).await;
        let mut texts = Vec::new();
        for ((obs_id, _), answer) in waiting.iter().zip(answers) {
            match answer {
                Ok(caption) => texts.push((obs_id.clone(), caption)),
                Err(err) => {
                    tracing::warn!(obs = %obs_id, %err, "caption failed; the insert becomes a reject");
                    self.captions.insert(obs_id.clone(), Err(err.to_string()));
                }
            }
        }
        // One text per call: batched BERT pads to the longest caption and padding changes
        // the low bits, so a caption's vector would depend on which captions shared its
        // batch (measured: differences of about 1e-7 in the alignments).
        for (obs_id, caption) in texts {
            let result = match self.embedder.embed_texts(&[caption.as_str()]) {
                Ok(mut v) if v.len() == 1 => Ok((caption, v.remove(0))),
                Ok(_) => Err("the embedder returned no text vector".to_string()),
                Err(err) => Err(err.to_string()),
            };
            self.captions.insert(obs_id, result);
        }
        let failed = waiting.iter().any(|(id, _)| matches!(self.captions.get(id), Some(Err(_))));
        if failed {
            // Decide the batch again: the failed inserts are rejects now, and a later
            // decision may have counted the failed entry as its nearest.
            self.events.clear();
            self.entries.clear();
        } else {
            for (obs_id, _) in &waiting {
                if let (Some(p), Some(Ok((caption, v)))) =
                    (self.entries.get_mut(&format!("mem-{obs_id}")), self.captions.get(obs_id))
                {
                    p.row.caption = caption.clone();
                    p.row.caption_embedding = Embedding(v.clone());
                    p.captioned = true;
                }
            }
        }
        Ok(())
    }

    /// Commits the batch: the changed entries in one upsert, then the decisions, then the
    /// keyframes; builds or refreshes the ANN index when the memory has grown enough.
    pub async fn flush(&mut self) -> Result<(), JobError> {
        while self.entries.values().any(|p| !p.captioned) {
            self.caption_waiting().await?;
            self.settle().await?;
        }
        if !self.entries.is_empty() {
            let rows: Vec<MemoryRow> = self.entries.values().map(|p| p.row.clone()).collect();
            let ctx = self.ctx("memory_update", &["memory"]);
            let commit = self.lake.upsert("entry_id", &rows, &ctx).await.map_err(JobError::Lake)?;
            // The mirror follows its own commit; anything else moving the table reloads it.
            if let Some(m) = self.mirror.as_mut()
                && !m.apply_upsert(&rows, commit.table_version)
            {
                self.mirror = None;
            }
        }
        if !self.events.is_empty() {
            let ctx = self.ctx("memory_update", &["memory"]);
            self.lake.append(&self.events, &ctx).await.map_err(JobError::Lake)?;
        }
        if !self.keyframes.is_empty() {
            let ctx = self.ctx("keyframes", &[]);
            self.lake.append(&self.keyframes, &ctx).await.map_err(JobError::Lake)?;
        }
        for ev in &self.events {
            if let (Ok(MemoryEventKind::Insert), Some(id)) = (ev.event_kind(), &ev.entry_id)
                && self.cfg.clear_each_episode
            {
                self.episode_entries.insert(id.clone());
            }
        }
        let had_changes = !self.entries.is_empty();
        self.committed.append(&mut self.events);
        self.items.clear();
        self.entries.clear();
        self.keyframes.clear();
        self.captions.clear();
        self.base = None;
        if had_changes {
            self.memory_commits += 1;
            let every = self.cfg.compact_every;
            if every > 0 && self.memory_commits.is_multiple_of(every) {
                let ctx = WriteContext::new("memory_compact", &self.writer);
                let commit =
                    self.lake.compact_table("memory", &ctx).await.map_err(JobError::Lake)?;
                if let (Some(m), Some(c)) = (self.mirror.as_mut(), commit)
                    && !m.apply_unchanged(c.table_version)
                {
                    self.mirror = None;
                }
            }
            self.maybe_index().await?;
        }
        Ok(())
    }

    /// Builds the ANN index once the memory reaches `index_min_entries`, and rebuilds it when
    /// the rows it does not cover outnumber those it does.
    async fn maybe_index(&self) -> Result<(), JobError> {
        let min = self.cfg.index_min_entries;
        if !self.cfg.use_index || min == 0 {
            return Ok(());
        }
        let rows = self.lake.count_rows("memory", None).await.map_err(JobError::Lake)?;
        if rows < min {
            return Ok(());
        }
        let stale = match self
            .lake
            .vector_index_stats("memory", "embedding")
            .await
            .map_err(JobError::Lake)?
        {
            None => true,
            Some((indexed, unindexed)) => unindexed > indexed,
        };
        if stale {
            let ctx = WriteContext::new("memory_index", &self.writer).with_params(&self.params());
            self.lake
                .create_vector_index("memory", "embedding", &ctx)
                .await
                .map_err(JobError::Lake)?;
        }
        Ok(())
    }
}

/// What a memory build wrote.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct MemoryBuildSummary {
    pub observations: usize,
    pub keyframes: usize,
    pub inserts: usize,
    pub replaces: usize,
    pub skip_duplicate: usize,
    pub skip_worse: usize,
    /// Candidates that could not be decided (see `memory_events.reason`).
    pub rejects: usize,
    pub memory_entries: u64,
}

impl MemoryBuildSummary {
    pub fn decisions(&self) -> usize {
        self.inserts + self.replaces + self.skip_duplicate + self.skip_worse + self.rejects
    }
}

/// `alldaynav memory build --run R`: keyframes and memory over a recorded run. Frames of a
/// run with a `scene` (a simulator run, or an ingested log of one) are captioned from the
/// render metadata of their pose (dynamic scenes are rendered in their first state).
pub struct MemoryBuildJob<'a> {
    pub lake: &'a Lake,
    pub embedder: &'a dyn ImageTextEmbedder,
    pub vlm: &'a dyn Vlm,
    pub cfg: MemoryConfig,
    /// Stop after this many decisions (a replay up to a recorded point).
    pub max_decisions: Option<usize>,
}

impl MemoryBuildJob<'_> {
    pub async fn run(&self, run_id: &str) -> Result<MemoryBuildSummary, JobError> {
        let lake = self.lake;
        let quoted = alldaynav_lake::sql_string(run_id);
        let runs: Vec<RunRow> = lake
            .read(None, &Scan::default().filter(format!("run_id = {quoted}")))
            .await
            .map_err(JobError::Lake)?;
        let run = runs.into_iter().next().ok_or_else(|| {
            JobError::Config(format!(
                "no run `{run_id}` in the lake (see `alldaynav query run_summary`)"
            ))
        })?;
        let sim = match &run.scene {
            // A simulator run, or a log of one (an ingest of our own MCAP names its scene).
            Some(scene) => {
                Some(Simulator::new(alldaynav_sim::scenes::load(scene)?, SimConfig::default())?)
            }
            _ => None,
        };
        let mut obs: Vec<ObservationRow> = lake
            .read(None, &Scan::default().filter(format!("run_id = {quoted}")))
            .await
            .map_err(JobError::Lake)?;
        obs.sort_by(|a, b| {
            a.episode_id.cmp(&b.episode_id).then(a.step.cmp(&b.step)).then(a.obs_id.cmp(&b.obs_id))
        });
        let writer = format!("{run_id}/memory");
        let mut update =
            MemoryUpdateJob::new(lake, self.embedder, self.vlm, self.cfg.clone(), writer);
        let mut summary = MemoryBuildSummary { observations: obs.len(), ..Default::default() };
        let mut selector = KeyframeSelector::new(&self.cfg);
        let mut episode: Option<Option<String>> = None;
        let bar = crate::progress::bar(obs.len() as u64, "memory build (frames)");
        for o in obs {
            bar.inc(1);
            if episode.as_ref() != Some(&o.episode_id) {
                episode = Some(o.episode_id.clone());
                selector = KeyframeSelector::new(&self.cfg);
            }
            if o.step % self.cfg.capture_every.max(1) != 0 {
                continue;
            }
            if self.max_decisions.is_some_and(|m| update.decisions() >= m) {
                break;
            }
            let img = match image::load_from_memory(&o.image) {
                Ok(img) => img.to_rgb8(),
                Err(err) => {
                    update.reject(o, format!("the image does not decode: {err}")).await?;
                    continue;
                }
            };
            let e = self.embedder.embed_images(&[&img])?.pop().unwrap_or_default();
            if e.iter().any(|x| !x.is_finite()) || e.iter().all(|x| *x == 0.0) {
                update.reject(o, "the embedding is zero or not finite".into()).await?;
                continue;
            }
            let Some(change) = selector.offer(o.step, &e) else { continue };
            summary.keyframes += 1;
            update.keyframe(keyframe_row(&o, change, &e));
            let meta = match (&sim, o.pose_x, o.pose_y, o.pose_yaw) {
                (Some(s), Some(x), Some(y), Some(yaw)) => s.render_at([x, y, yaw], true).1,
                _ => None,
            };
            update.offer(Candidate { obs: o, embedding: e, meta }).await?;
        }
        update.flush().await?;
        bar.finish_and_clear();
        for ev in update.committed_events() {
            let count = match ev.event_kind()? {
                MemoryEventKind::Insert => &mut summary.inserts,
                MemoryEventKind::Replace => &mut summary.replaces,
                MemoryEventKind::SkipDuplicate => &mut summary.skip_duplicate,
                MemoryEventKind::SkipWorse => &mut summary.skip_worse,
                MemoryEventKind::Reject => &mut summary.rejects,
            };
            *count += 1;
        }
        summary.memory_entries = lake.count_rows("memory", None).await.map_err(JobError::Lake)?;
        Ok(summary)
    }
}

/// The outcome of a replay.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    pub run_id: String,
    pub lake_version: u64,
    pub recorded_entries: usize,
    pub replayed_entries: usize,
    pub recorded_events: usize,
    pub replayed_events: usize,
    /// Empty when the replay equals the record.
    pub differences: Vec<String>,
}

/// `alldaynav memory replay --run R [--until VERSION]`: rebuilds run R's memory from its
/// observation log alone, in a scratch lake, with the parameters its commits recorded, and
/// compares entries and decisions with the record. Covers a memory built from empty by R's
/// own frames (entries of other runs that R's frames replaced are not rebuilt).
pub struct MemoryReplayJob<'a> {
    pub source: &'a Lake,
    pub embedder: &'a dyn ImageTextEmbedder,
    pub vlm: &'a dyn Vlm,
}

impl MemoryReplayJob<'_> {
    pub async fn run(
        &self,
        run_id: &str,
        until: Option<u64>,
        scratch_uri: &str,
    ) -> Result<ReplayReport, JobError> {
        let src = self.source;
        // A decision is two commits (the entry, then its event): a version between them is
        // moved back to the last whole decision.
        let until = match until {
            Some(v) if v >= 2 => {
                let lineage = src.read_lineage(Some(v)).await.map_err(JobError::Lake)?;
                Some(match lineage.last() {
                    Some(l) if l.job == "memory_update" && l.table_name == "memory" => v - 1,
                    _ => v,
                })
            }
            other => other,
        };
        let as_of =
            until.map(alldaynav_lake::AsOf::LakeVersion).unwrap_or(alldaynav_lake::AsOf::Latest);
        let snap = src.resolve(&as_of).await.map_err(JobError::Lake)?;
        let v = |t: &str| Some(snap.versions[t]);
        let quoted = alldaynav_lake::sql_string(run_id);
        let by_run = Scan::default().filter(format!("run_id = {quoted}"));
        let runs: Vec<RunRow> = src.read(v("runs"), &by_run).await.map_err(JobError::Lake)?;
        if runs.is_empty() {
            return Err(JobError::Config(format!(
                "no run `{run_id}` in the lake at version {}",
                snap.lake_version
            )));
        }
        // The parameters the recorded decisions ran with.
        let writer = format!("{run_id}/memory");
        let lineage = src.read_lineage(Some(snap.lake_version)).await.map_err(JobError::Lake)?;
        let recorded = lineage
            .iter()
            .find(|l| l.job == "memory_update" && l.writer == writer)
            .ok_or_else(|| JobError::Config(format!("run `{run_id}` has no memory decisions to replay (run `alldaynav memory build --run {run_id}` first)")))?;
        let params: MemoryParams = serde_json::from_str(&recorded.params_json)?;
        if params.embedder != self.embedder.name() || params.vlm != self.vlm.name() {
            return Err(JobError::Config(format!(
                "run `{run_id}` was decided with embedder `{}` and VLM `{}`; replay with the same (got `{}` and `{}`)",
                params.embedder,
                params.vlm,
                self.embedder.name(),
                self.vlm.name()
            )));
        }
        let mut rec_events: Vec<MemoryEventRow> =
            src.read(v("memory_events"), &by_run).await.map_err(JobError::Lake)?;
        let prefix = alldaynav_lake::sql_string(&format!("mem-{}%", run_id.replace('%', "")));
        let mut rec_memory: Vec<MemoryRow> = src
            .read(v("memory"), &Scan::default().filter(format!("entry_id LIKE {prefix}")))
            .await
            .map_err(JobError::Lake)?;
        let observations: Vec<ObservationRow> =
            src.read(v("observations"), &by_run).await.map_err(JobError::Lake)?;

        let scratch = Lake::create(scratch_uri, alldaynav_lake::LakeOptions::default())
            .await
            .map_err(JobError::Lake)?;
        let ctx = WriteContext::new("memory_replay", format!("{run_id}/replay"))
            .reading(&snap, &["runs", "observations"]);
        scratch.append(&runs, &ctx).await.map_err(JobError::Lake)?;
        if !observations.is_empty() {
            scratch.append(&observations, &ctx).await.map_err(JobError::Lake)?;
        }
        MemoryBuildJob {
            lake: &scratch,
            embedder: self.embedder,
            vlm: self.vlm,
            cfg: params.memory,
            max_decisions: Some(rec_events.len()),
        }
        .run(run_id)
        .await?;
        let mut rep_events: Vec<MemoryEventRow> =
            scratch.read(None, &by_run).await.map_err(JobError::Lake)?;
        let mut rep_memory: Vec<MemoryRow> =
            scratch.read(None, &Scan::default()).await.map_err(JobError::Lake)?;

        rec_memory.sort_by(|a, b| a.entry_id.cmp(&b.entry_id));
        rep_memory.sort_by(|a, b| a.entry_id.cmp(&b.entry_id));
        // The memory table's own version differs between lakes; everything else must not.
        for e in rec_events.iter_mut().chain(rep_events.iter_mut()) {
            e.memory_version = 0;
        }
        rec_events.sort_by(|a, b| a.event_id.cmp(&b.event_id));
        rep_events.sort_by(|a, b| a.event_id.cmp(&b.event_id));
        let mut differences = Vec::new();
        let ids = |m: &[MemoryRow]| {
            m.iter().map(|r| r.entry_id.clone()).collect::<std::collections::BTreeSet<_>>()
        };
        let (a, b) = (ids(&rec_memory), ids(&rep_memory));
        for id in a.difference(&b) {
            differences.push(format!("entry {id} is recorded but not replayed"));
        }
        for id in b.difference(&a) {
            differences.push(format!("entry {id} is replayed but not recorded"));
        }
        for r in &rec_memory {
            if let Some(p) = rep_memory.iter().find(|p| p.entry_id == r.entry_id)
                && p != r
            {
                differences.push(format!(
                    "entry {} differs (recorded revision {} from {}, replayed revision {} from {})",
                    r.entry_id, r.revision, r.source_obs_id, p.revision, p.source_obs_id
                ));
            }
        }
        for (r, p) in rec_events.iter().zip(&rep_events) {
            if r != p {
                differences.push(format!(
                    "decision {} differs: recorded {} {:?}, replayed {} {:?}",
                    r.event_id, r.kind, r.entry_id, p.kind, p.entry_id
                ));
            }
        }
        if rec_events.len() != rep_events.len() {
            differences.push(format!(
                "{} decisions recorded, {} replayed",
                rec_events.len(),
                rep_events.len()
            ));
        }
        Ok(ReplayReport {
            run_id: run_id.to_string(),
            lake_version: snap.lake_version,
            recorded_entries: rec_memory.len(),
            replayed_entries: rep_memory.len(),
            recorded_events: rec_events.len(),
            replayed_events: rep_events.len(),
            differences,
        })
    }
}

/// Every decision about one memory entry, oldest first (`alldaynav memory history`).
pub async fn entry_history(
    lake: &Lake,
    entry_id: &str,
) -> Result<(Option<MemoryRow>, Vec<MemoryEventRow>), JobError> {
    let q = alldaynav_lake::sql_string(entry_id);
    let filter = Scan::default().filter(format!("entry_id = {q}"));
    let entry: Vec<MemoryRow> = lake.read(None, &filter).await.map_err(JobError::Lake)?;
    let mut events: Vec<MemoryEventRow> = lake.read(None, &filter).await.map_err(JobError::Lake)?;
    events.sort_by(|a, b| a.t.0.cmp(&b.t.0).then(a.event_id.cmp(&b.event_id)));
    Ok((entry.into_iter().next(), events))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keyframes_sample_every_n_steps_and_need_change() {
        let cfg = MemoryConfig::default();
        let mut k = KeyframeSelector::new(&cfg);
        let a = [1.0, 0.0];
        let near = [0.99, 0.14]; // 1 - cos = 0.0099
        let far = [0.0, 1.0];
        assert_eq!(k.offer(0, &a), Some(1.0), "an episode's first sample is a candidate");
        assert_eq!(k.offer(3, &far), None, "not a sampled step");
        assert_eq!(k.offer(5, &near), None, "too little change");
        let c = k.offer(10, &far).unwrap();
        assert!((c - 1.0).abs() < 1e-6);
        // Change is measured against the last keyframe, not the last sample.
        assert_eq!(k.offer(15, &far), None);
    }

    #[test]
    fn calibrated_thresholds_come_from_the_model_folder() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("calibration.json");
        std::fs::write(&p, r#"{"thresholds": {"change": 0.2, "duplicate": 0.4, "success": 0.6}}"#)
            .unwrap();
        let c = MemoryConfig::calibrated(&p).unwrap();
        assert_eq!((c.change_threshold, c.duplicate_threshold, c.capture_every), (0.2, 0.4, 5));
        std::fs::write(&p, r#"{"thresholds": {}}"#).unwrap();
        assert!(
            MemoryConfig::calibrated(&p).unwrap_err().to_string().contains("thresholds.change")
        );
    }
}
