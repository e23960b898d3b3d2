//! One writer per run and role.
//!
//! Jobs that write a run's rows (the explorer, the optimiser, an ingest, a bridge session)
//! first take that run's lease for their role. Checking "does this run exist yet?" and then
//! writing is a race two processes can both win (three concurrent `ingest --run same` once
//! all committed); the lease makes the check and the write one writer's.
//!
//! A lease is an exclusive `flock` on `<lake>/_leases/<run>.<lock>.lock` (`episodes` for the
//! explorer, an ingest and a bridge, `optimiser` for the optimiser), holding its
//! holder's description. The operating system releases it when the holder's file closes,
//! which includes `kill -9` and a crash, so a lease never outlives its process and there is
//! nothing stale to clean up. Lakes on an object store (`s3://`) have no such lock: there
//! the lease is not taken and a warning says so.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::PathBuf;

use serde::Serialize;
use tracing::{debug, warn};

use crate::{Lake, LakeError, Result, is_local};

/// How long the explorer and optimiser wait for a lease whose holder is ending (a killed
/// `run`'s children exit within about 0.2 s).
pub const LEASE_PATIENCE: std::time::Duration = std::time::Duration::from_secs(5);

/// What a lease holder does to its run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum WriterRole {
    /// Walks episodes and writes frames, transitions and episodes.
    Explorer,
    /// Trains and writes checkpoints.
    Optimiser,
    /// Writes a recording's frames and commands.
    Ingest,
    /// Writes a robot's session through the bridge.
    Bridge,
}

impl WriterRole {
    /// The lock a role takes: the explorer, an ingest and a bridge all write a run's frames
    /// and number its episodes, so they exclude each other; the optimiser writes only its
    /// checkpoints.
    fn lock_name(self) -> &'static str {
        match self {
            Self::Optimiser => "optimiser",
            Self::Explorer | Self::Ingest | Self::Bridge => "episodes",
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Self::Explorer => "explorer",
            Self::Optimiser => "optimiser",
            Self::Ingest => "ingest",
            Self::Bridge => "bridge",
        }
    }
}

/// A held lease; dropping it (or the process ending) releases it.
#[derive(Debug)]
pub struct RunLease {
    file: File,
    path: PathBuf,
}

impl RunLease {
    pub fn path(&self) -> &std::path::Path {
        &self.path
    }
}

impl Drop for RunLease {
    fn drop(&mut self) {
        // Empty the file so no reader takes a released lease for a held one; closing the file
        // releases the lock itself.
        let _ = self.file.set_len(0);
        let _ = self.file.unlock();
        debug!(path = %self.path.display(), "released the run lease");
    }
}

/// A run id as a file name: letters, digits, '.', '-', '_' kept, anything else as `_XX`.
fn file_stem(run_id: &str) -> String {
    let mut out = String::new();
    for c in run_id.chars() {
        if c.is_ascii_alphanumeric() || matches!(c, '-' | '_') {
            out.push(c);
        } else {
            for b in c.to_string().bytes() {
                out.push_str(&format!("_{b:02x}"));
            }
        }
    }
    out
}

impl Lake {
    /// Opens (creating it and `<lake>/_leases/` where missing) the lock file `file_name`
    /// of a local lake, unlocked.
    fn lock_file(&self, file_name: &str) -> Result<(File, PathBuf)> {
        let dir = PathBuf::from(self.uri()).join("_leases");
        let io = |path: &PathBuf| {
            let path = path.display().to_string();
            move |source| LakeError::Io { path, source }
        };
        std::fs::create_dir_all(&dir).map_err(io(&dir))?;
        let path = dir.join(file_name);
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io(&path))?;
        Ok((file, path))
    }

    /// Takes the lease of `run_id` for `role`, or fails with [`LakeError::RunLeased`] naming
    /// the process that holds it. `None` on an object-store lake (no lock to take there).
    pub fn lease_run(&self, run_id: &str, role: WriterRole) -> Result<Option<RunLease>> {
        if !is_local(self.uri()) {
            warn!(
                run = run_id,
                role = role.as_str(),
                "run leases need a local lake; on an object store one writer per run is up to you"
            );
            return Ok(None);
        }
        let (mut file, path) =
            self.lock_file(&format!("{}.{}.lock", file_stem(run_id), role.lock_name()))?;
        let io = |source| LakeError::Io { path: path.display().to_string(), source };
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                let holder = holder.trim();
                return Err(LakeError::RunLeased {
                    run: run_id.to_string(),
                    role: role.as_str().to_string(),
                    holder: if holder.is_empty() {
                        "a process starting up".into()
                    } else {
                        holder.to_string()
                    },
                    path: path.display().to_string(),
                });
            }
            Err(TryLockError::Error(source)) => return Err(io(source)),
        }
        // Who holds it, as the refused writer's message shows it.
        let text = format!(
            "pid {}, {}, since {}: {}",
            std::process::id(),
            role.as_str(),
            chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Secs, true),
            std::env::args().collect::<Vec<_>>().join(" ")
        );
        file.set_len(0)
            .and_then(|()| file.seek(SeekFrom::Start(0)))
            .and_then(|_| file.write_all(text.as_bytes()))
            .and_then(|()| file.flush())
            .map_err(io)?;
        debug!(path = %path.display(), "took the run lease");
        Ok(Some(RunLease { file, path }))
    }
}

impl Lake {
    /// [`Lake::lease_run`], waiting up to `patience` for a holder that is ending: a killed
    /// `run`'s children notice within a fraction of a second and exit, and a `run` started
    /// again at once should take over from them, not fail.
    pub async fn lease_run_within(
        &self,
        run_id: &str,
        role: WriterRole,
        patience: std::time::Duration,
    ) -> Result<Option<RunLease>> {
        let t = std::time::Instant::now();
        loop {
            match self.lease_run(run_id, role) {
                Err(LakeError::RunLeased { .. }) if t.elapsed() < patience => {
                    tokio::time::sleep(std::time::Duration::from_millis(100)).await;
                }
                other => return other,
            }
        }
    }
}

/// A held lake-wide lock ([`Lake::lock_lake`]); dropping it (or the process ending) releases it.
#[derive(Debug)]
pub struct LakeLock {
    _file: Option<File>,
}

impl Lake {
    /// Waits for the exclusive lake-wide lock `name` (`<lake>/_leases/_<name>.lock`): for
    /// work that any process opening the lake may start and only one may do, such as recording
    /// a crashed writer's commits. On an object store there is no lock to take, and the
    /// guard holds nothing.
    pub async fn lock_lake(&self, name: &str) -> Result<LakeLock> {
        if !is_local(self.uri()) {
            return Ok(LakeLock { _file: None });
        }
        let (file, path) = self.lock_file(&format!("_{}.lock", file_stem(name)))?;
        let io = |source| LakeError::Io { path: path.display().to_string(), source };
        loop {
            match file.try_lock() {
                Ok(()) => return Ok(LakeLock { _file: Some(file) }),
                Err(TryLockError::WouldBlock) => {
                    tokio::time::sleep(std::time::Duration::from_millis(20)).await;
                }
                Err(TryLockError::Error(source)) => return Err(io(source)),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_second_writer_of_a_run_is_refused_until_the_first_lets_go() {
        let tmp = tempfile::tempdir().unwrap();
        let uri = tmp.path().join("lake");
        let lake = Lake::create(uri.to_str().unwrap(), Default::default()).await.unwrap();
        let first = lake.lease_run("r", WriterRole::Ingest).unwrap().unwrap();
        // The explorer shares the lock of an ingest; the optimiser has its own.
        let e = lake.lease_run("r", WriterRole::Explorer).unwrap_err();
        let LakeError::RunLeased { holder, .. } = &e else { panic!("{e}") };
        assert!(holder.contains(&format!("pid {}", std::process::id())), "{holder}");
        assert!(holder.contains("ingest"), "{holder}");
        let optimiser = lake.lease_run("r", WriterRole::Optimiser).unwrap();
        assert!(optimiser.is_some());
        assert!(lake.lease_run("other", WriterRole::Explorer).unwrap().is_some());
        drop(first);
        assert!(lake.lease_run("r", WriterRole::Explorer).unwrap().is_some());
    }

    /// A new lake at `uri` with a crashed writer's commit: one `runs` row stamped `write_id`,
    /// the data commit of `append_batch` without the lineage row that follows it. Returns the
    /// row.
    async fn crashed_commit(uri: &str, write_id: &str) -> alldaynav_schemas::RunRow {
        use alldaynav_schemas::{LakeRow, RunRow, TimestampMicros};
        let lake = Lake::create(uri, Default::default()).await.unwrap();
        let row = RunRow {
            run_id: "crashed".into(),
            kind: "lifelong".into(),
            started_at: TimestampMicros(1),
            seed: 1,
            config_json: "{}".into(),
            code_version: "test".into(),
            scene: None,
            source: "sim".into(),
        };
        let batch = RunRow::to_batch(std::slice::from_ref(&row), &lake.schema).unwrap();
        let logical = RunRow::schema(&lake.schema);
        let stamped = crate::stamp_write_id(&batch, &logical, write_id).unwrap();
        lake.table("runs").unwrap().add(stamped).execute().await.unwrap();
        row
    }

    /// A crashed writer's commit (rows, no lineage row) found by several processes opening
    /// the lake at once, as `run`, its explorer and its optimiser do: recorded once.
    #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
    async fn concurrent_opens_record_an_orphan_commit_once() {
        let tmp = tempfile::tempdir().unwrap();
        let uri = tmp.path().join("lake").to_str().unwrap().to_string();
        crashed_commit(&uri, "crashed-writer-1").await;
        let opts = || crate::LakeOptions {
            recovery_grace: Some(std::time::Duration::ZERO),
            ..Default::default()
        };
        let opens: Vec<_> = (0..4)
            .map(|_| {
                let uri = uri.clone();
                tokio::spawn(async move { Lake::open(&uri, opts()).await.map(|_| ()) })
            })
            .collect();
        for open in opens {
            open.await.unwrap().unwrap();
        }
        let lake = Lake::open(&uri, opts()).await.unwrap();
        let recorded = lake.read_lineage(None).await.unwrap();
        let rows: Vec<_> = recorded.iter().filter(|l| l.write_id == "crashed-writer-1").collect();
        assert_eq!(rows.len(), 1, "{rows:?}");
        assert_eq!((rows[0].job.as_str(), rows[0].rows), ("unrecorded", 1));
    }

    /// A read-only open (`alldaynav sql`) reads a crashed writer's rows, writes nothing
    /// (no recovery, every write refused), and leaves the commit to the next writable open.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn read_only_open_writes_nothing_and_leaves_recovery_to_writers() {
        let tmp = tempfile::tempdir().unwrap();
        let uri = tmp.path().join("lake").to_str().unwrap().to_string();
        let row = crashed_commit(&uri, "crashed-writer-2").await;
        let grace = Some(std::time::Duration::ZERO);
        let reader = Lake::open(
            &uri,
            crate::LakeOptions { read_only: true, recovery_grace: grace, ..Default::default() },
        )
        .await
        .unwrap();
        let before = reader.snapshot().await.unwrap();
        assert_eq!(reader.count_rows("runs", None).await.unwrap(), 1);
        let ctx = crate::WriteContext::new("test", "reader");
        let refused = reader.append(&[row], &ctx).await.unwrap_err();
        assert!(
            matches!(&refused, LakeError::ReadOnly { action, .. } if action.contains("runs")),
            "{refused}"
        );
        assert!(reader.tag("t").await.is_err());
        assert!(reader.compact_table("runs", &ctx).await.is_err());
        assert_eq!(reader.snapshot().await.unwrap(), before, "a read-only open moved a version");
        assert!(reader.read_lineage(None).await.unwrap().is_empty());
        drop(reader);
        let writer =
            Lake::open(&uri, crate::LakeOptions { recovery_grace: grace, ..Default::default() })
                .await
                .unwrap();
        let lineage = writer.read_lineage(None).await.unwrap();
        assert!(lineage.iter().any(|l| l.write_id == "crashed-writer-2"), "{lineage:?}");
    }

    #[test]
    fn run_ids_become_safe_file_names() {
        assert_eq!(file_stem("s1-run_2"), "s1-run_2");
        assert_eq!(file_stem("a/b c"), "a_2fb_20c");
    }
}
