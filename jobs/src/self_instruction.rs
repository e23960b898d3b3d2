//! Self-instruction (DESIGN.md section 4): the agent writes its own curriculum from its
//! memory. A round is due every 10 episodes or when the memory has grown 20% since the last
//! round; it gives the VLM every caption in memory and asks for 50 instructions across the
//! five categories. Each round lands in `instructions` with the memory version it read, and
//! its trigger (episode, memory size) in the commit's lineage parameters, so a restarted
//! explorer resumes the schedule from the lake.

use alldaynav_lake::{Lake, WriteContext, now_micros};
use alldaynav_models::vlm::Vlm;
use alldaynav_schemas::{InstructionRow, TimestampMicros};
use rand::Rng;
use serde::{Deserialize, Serialize};
use tracing::info;

use crate::JobError;
use crate::goal::MemorySnapshot;

const JOB: &str = "self_instruction";

/// Self-instruction settings (the paper's constants).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SelfInstructionConfig {
    /// A round every this many episodes...
    pub every_episodes: u64,
    /// ...or when the memory has grown by this fraction since the last round.
    pub memory_growth: f64,
    /// Instructions asked for per round.
    pub per_round: usize,
}

impl Default for SelfInstructionConfig {
    fn default() -> Self {
        Self { every_episodes: 10, memory_growth: 0.2, per_round: 50 }
    }
}

/// What triggered a round, as recorded in its lineage parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoundTrigger {
    pub round: i64,
    /// Episode index the round was written before.
    pub episode: u64,
    pub memory_size: u64,
    pub memory_version: u64,
}

#[derive(Serialize)]
struct RoundParams<'a> {
    trigger: RoundTrigger,
    config: &'a SelfInstructionConfig,
    /// The VLM that wrote the round.
    vlm: &'a str,
}

#[derive(Deserialize)]
struct StoredParams {
    trigger: RoundTrigger,
}

/// The self-instruction job of one run.
#[derive(Debug, Clone)]
pub struct SelfInstructionJob {
    pub config: SelfInstructionConfig,
    pub run_id: String,
    last: Option<RoundTrigger>,
    current: Vec<InstructionRow>,
}

impl SelfInstructionJob {
    /// Resumes the run's schedule from the lake: the last round's trigger from lineage and
    /// its instructions from `instructions`.
    pub async fn resume(
        lake: &Lake,
        run_id: &str,
        config: SelfInstructionConfig,
    ) -> Result<Self, JobError> {
        let writer = format!("{run_id}/explorer");
        let last = lake
            .read_lineage(None)
            .await?
            .into_iter()
            .filter(|l| l.job == JOB && l.writer == writer && l.table_name == "instructions")
            .filter_map(|l| serde_json::from_str::<StoredParams>(&l.params_json).ok())
            .map(|p| p.trigger)
            .max_by_key(|t| t.round);
        let esc = alldaynav_lake::sql_string(run_id);
        let written: Vec<InstructionRow> = lake
            .read(
                None,
                &alldaynav_lake::Scan::default().filter(format!("run_id = {esc} AND NOT held_out")),
            )
            .await?;
        // A round whose rows were committed but whose lineage row was not (the explorer
        // killed in between) is the last round all the same: writing it again would repeat
        // its instruction ids. Its trigger is taken as now (episodes so far, memory now).
        let newest = written.iter().map(|r| r.round).max();
        let last = match (last, newest) {
            (l, Some(round)) if l.is_none_or(|t| round > t.round) => {
                let episodes =
                    lake.count_rows_where("episodes", None, &format!("run_id = {esc}")).await?;
                let memory_size = lake.count_rows("memory", None).await?;
                let memory_version = written
                    .iter()
                    .find(|r| r.round == round)
                    .map_or(0, |r| r.memory_version.max(0) as u64);
                tracing::warn!(
                    run = run_id,
                    round,
                    "a round without its lineage row: kept as the last round"
                );
                Some(RoundTrigger { round, episode: episodes, memory_size, memory_version })
            }
            (l, _) => l,
        };
        let mut job = Self { config, run_id: run_id.into(), last, current: Vec::new() };
        if let Some(t) = last {
            job.current = written.into_iter().filter(|r| r.round == t.round).collect();
            job.current.sort_by(|a, b| a.instruction_id.cmp(&b.instruction_id));
        }
        Ok(job)
    }

    pub fn last_round(&self) -> Option<RoundTrigger> {
        self.last
    }

    /// The latest round's instructions.
    pub fn instructions(&self) -> &[InstructionRow] {
        &self.current
    }

    /// Whether a round is due before `episode` with the memory at `memory_size` entries.
    pub fn due(&self, episode: u64, memory_size: u64) -> bool {
        if memory_size == 0 {
            return false;
        }
        match self.last {
            None => true,
            Some(t) => {
                episode >= t.episode + self.config.every_episodes
                    || memory_size as f64
                        >= t.memory_size as f64 * (1.0 + self.config.memory_growth)
            }
        }
    }

    /// Writes a round from the memory as it is now: every caption to the VLM, its
    /// instructions to the lake. Returns them.
    pub async fn run_round(
        &mut self,
        lake: &Lake,
        vlm: &dyn Vlm,
        episode: u64,
    ) -> Result<&[InstructionRow], JobError> {
        let memory = MemorySnapshot::read(lake, None).await?;
        if memory.entries.is_empty() {
            return Err(JobError::Config(
                "self-instruction needs captions: the memory is empty (run the memory build \
                 or a few exploration episodes first)"
                    .into(),
            ));
        }
        let captions: Vec<String> = memory.entries.iter().map(|e| e.caption.clone()).collect();
        let generated = vlm.generate_instructions(&captions, self.config.per_round).await?;
        let round = self.last.map_or(1, |t| t.round + 1);
        let created_at = TimestampMicros(now_micros().0);
        let rows: Vec<InstructionRow> = generated
            .iter()
            .enumerate()
            .map(|(k, g)| InstructionRow {
                instruction_id: format!("{}-r{round:04}-{k:02}", self.run_id),
                run_id: self.run_id.clone(),
                round,
                text: g.text.clone(),
                category: g.category.as_str().into(),
                memory_version: memory.version as i64,
                held_out: false,
                created_at,
            })
            .collect();
        let trigger = RoundTrigger {
            round,
            episode,
            memory_size: memory.entries.len() as u64,
            memory_version: memory.version,
        };
        let writer = format!("{}/explorer", self.run_id);
        let mut ctx = WriteContext::new(JOB, &writer).with_params(&RoundParams {
            trigger,
            config: &self.config,
            vlm: vlm.name(),
        });
        ctx.reads.push(format!("memory@{}", memory.version));
        lake.append(&rows, &ctx).await?;
        info!(
            round,
            episode,
            memory = memory.entries.len(),
            instructions = rows.len(),
            "self-instruction round"
        );
        self.last = Some(trigger);
        self.current = rows;
        Ok(&self.current)
    }

    /// One instruction of the latest round, uniformly (None before the first round).
    pub fn sample(&self, rng: &mut impl Rng) -> Option<&InstructionRow> {
        if self.current.is_empty() {
            return None;
        }
        Some(&self.current[rng.random_range(0..self.current.len())])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounds_are_due_every_ten_episodes_or_at_20_percent_growth() {
        let mut job = SelfInstructionJob {
            config: SelfInstructionConfig::default(),
            run_id: "r".into(),
            last: None,
            current: Vec::new(),
        };
        assert!(!job.due(0, 0), "nothing to write from");
        assert!(job.due(0, 1));
        job.last = Some(RoundTrigger { round: 1, episode: 5, memory_size: 50, memory_version: 3 });
        assert!(!job.due(14, 59));
        assert!(job.due(15, 50), "ten episodes later");
        assert!(job.due(6, 60), "20% more entries");
    }
}
