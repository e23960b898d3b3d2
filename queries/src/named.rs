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
    "memory_growth_per_episode",
    "memory_replacements_per_entry",
    "memory_captions_containing",
    "memory_seen_between",
    "self_instruction_rounds",
    "goal_fallbacks",
    "optimiser_rounds",
    "policy_versions",
    "hindsight_by_horizon",
);

fn header<'a>(sql: &'a str, key: &str) -> Option<&'a str> {
    sql.lines()
        .map_while(|l| l.strip_prefix("--"))
        .find_map(|l| l.trim().strip_prefix(key).map(|v| v.trim_start_matches(':').trim()))
}

impl NamedQuery {
    /// Parameters from `-- param: NAME = DEFAULT` header lines, in order.
    pub fn params(&self) -> Vec<(&'static str, &'static str)> {
        self.sql
            .lines()
            .map_while(|l| l.strip_prefix("--"))
            .filter_map(|l| l.trim().strip_prefix("param:"))
            .filter_map(|l| l.split_once('='))
            .map(|(k, v)| (k.trim(), v.trim()))
            .collect()
    }

    /// The SQL with every `${NAME}` replaced by a quoted string literal: the given value, or
    /// the parameter's default. An unknown name is an error.
    pub fn bind(&self, given: &[(String, String)]) -> Result<String, QueryError> {
        let declared = self.params();
        for (k, _) in given {
            if !declared.iter().any(|(d, _)| d == k) {
                return Err(QueryError::UnknownParam {
                    query: self.name.to_string(),
                    param: k.clone(),
                    known: if declared.is_empty() {
                        "none".into()
                    } else {
                        declared.iter().map(|(d, _)| *d).collect::<Vec<_>>().join(", ")
                    },
                });
            }
        }
        let mut sql = self.sql.to_string();
        for (name, default) in declared {
            let value = given.iter().rev().find(|(k, _)| k == name).map(|(_, v)| v.as_str());
            let literal = alldaynav_lake::sql_string(value.unwrap_or(default));
            sql = sql.replace(&format!("${{{name}}}"), &literal);
        }
        Ok(sql)
    }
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

#[cfg(test)]
mod registry_tests {
    /// A `.sql` file left out of `FILES` is a query the README documents and the binary
    /// does not know (issue 49: `optimiser_rounds`, `policy_versions`).
    #[test]
    fn every_sql_file_is_a_named_query() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("sql");
        let mut files: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| {
                let p = e.unwrap().path();
                (p.extension()? == "sql").then(|| p.file_stem()?.to_str().map(String::from))?
            })
            .collect();
        files.sort();
        let mut named: Vec<String> =
            super::named_queries().iter().map(|q| q.name.to_string()).collect();
        named.sort();
        assert_eq!(files, named, "queries/sql/ and the registry in named.rs differ");
    }
}
