//! Named queries: `.sql` files in `queries/sql/`, compiled in so the binary carries them.
//! Each file starts with `-- name:` and `-- description:` lines.

use crate::QueryError;

/// A named query.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NamedQuery {
    pub name: &'static str,
    pub description: &'static str,
    pub sql: &'static str,
}

macro_rules! named {
    ($($file:literal),* $(,)?) => {
        &[$(include_str!(concat!("../sql/", $file, ".sql"))),*]
    };
}

const FILES: &[&str] = named!(
    "tables",
    "run_summary",
    "episode_outcomes",
    "success_by_goal_source",
    "memory_evolution",
    "memory_nearest_pairs",
    "reward_breakdown",
    "lineage_of_memory",
    "checkpoints_timeline",
    "instructions_by_category",
);

fn header<'a>(sql: &'a str, key: &str) -> Option<&'a str> {
    sql.lines()
        .map_while(|l| l.strip_prefix("--"))
        .find_map(|l| l.trim().strip_prefix(key).map(|v| v.trim_start_matches(':').trim()))
}

/// Every named query, sorted by name.
pub fn named_queries() -> Vec<NamedQuery> {
    let mut out: Vec<NamedQuery> = FILES
        .iter()
        .map(|sql| NamedQuery {
            name: header(sql, "name").unwrap_or("unnamed"),
            description: header(sql, "description").unwrap_or(""),
            sql,
        })
        .collect();
    out.sort_by_key(|q| q.name);
    out
}

/// The named query `name`.
pub fn named_query(name: &str) -> Result<NamedQuery, QueryError> {
    let all = named_queries();
    all.iter().find(|q| q.name == name).copied().ok_or_else(|| QueryError::UnknownQuery {
        name: name.to_string(),
        known: all.iter().map(|q| q.name).collect::<Vec<_>>().join(", "),
    })
}
