//! The same lake on `s3://`, against a local S3-compatible server (moto) on 127.0.0.1.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use alldaynav_lake::{AsOf, Lake, LakeOptions, WriteContext};
use alldaynav_queries::LakeSql;
use alldaynav_schemas::{RunRow, TimestampMicros};

/// A moto server on a free loopback port, killed on drop.
struct MotoServer {
    child: Child,
    port: u16,
}

impl Drop for MotoServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[allow(clippy::disallowed_methods)] // polls a child process on a blocking thread
fn start_moto() -> Option<MotoServer> {
    let port = TcpListener::bind("127.0.0.1:0").ok()?.local_addr().ok()?.port();
    let args = ["-H", "127.0.0.1", "-p", &port.to_string()];
    let child = Command::new("moto_server")
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .or_else(|_| {
            Command::new("python3")
                .args(["-m", "moto.server"])
                .args(args)
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
        })
        .ok()?;
    let mut server = MotoServer { child, port };
    let deadline = Instant::now() + Duration::from_secs(30);
    while Instant::now() < deadline {
        if let Ok(Some(_)) = server.child.try_wait() {
            return None; // exited: moto not installed
        }
        if TcpStream::connect(("127.0.0.1", port)).is_ok() {
            return Some(server);
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let _ = server.child.kill();
    None
}

/// Creates a bucket with a plain HTTP PUT (moto does not check signatures).
fn create_bucket(port: u16, bucket: &str) {
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    write!(
        s,
        "PUT /{bucket} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut resp = String::new();
    s.read_to_string(&mut resp).unwrap();
    assert!(resp.starts_with("HTTP/1.1 200") || resp.starts_with("HTTP/1.0 200"), "{resp}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lake_on_s3_append_versions_sql() {
    let Some(server) = tokio::task::spawn_blocking(start_moto).await.unwrap() else {
        assert!(!crate::required(), "moto_server is required (pip install 'moto[server]')");
        eprintln!("skipping the S3 test: moto_server not available (pip install 'moto[server]')");
        return;
    };
    let port = server.port;
    tokio::task::spawn_blocking(move || create_bucket(port, "alldaynav-test")).await.unwrap();
    let opts = LakeOptions {
        storage_options: vec![
            ("aws_endpoint".into(), format!("http://127.0.0.1:{}", server.port)),
            ("aws_access_key_id".into(), "testing".into()),
            ("aws_secret_access_key".into(), "testing".into()),
            ("aws_region".into(), "us-east-1".into()),
            ("allow_http".into(), "true".into()),
        ],
        ..Default::default()
    };
    let uri = "s3://alldaynav-test/lakes/one";
    let lake = Lake::create(uri, opts.clone()).await.unwrap();
    let ctx = WriteContext::new("s3_test", "tester");
    let run = |i: i64| RunRow {
        run_id: format!("s3-run-{i}"),
        kind: "lifelong".into(),
        started_at: TimestampMicros(i),
        seed: i,
        config_json: "{}".into(),
        code_version: "t".into(),
        scene: None,
        source: "sim".into(),
    };
    let c1 = lake.append(&[run(1)], &ctx).await.unwrap();
    let c2 = lake.append(&[run(2), run(3)], &ctx).await.unwrap();
    assert!(c2.table_version > c1.table_version);
    let versions = lake.versions("runs").await.unwrap();
    assert_eq!(versions.last().unwrap().version, c2.table_version);
    lake.tag("s3-tag").await.unwrap();

    // Reopen from the URI alone, as another process would.
    let again = Lake::open(uri, opts).await.unwrap();
    let sql = LakeSql::new(&again, &AsOf::Latest).await.unwrap();
    let r = sql.sql("SELECT COUNT(*) AS n FROM runs").await.unwrap();
    let n =
        r.batches[0].column(0).as_any().downcast_ref::<arrow_array::Int64Array>().unwrap().value(0);
    assert_eq!(n, 3);
    let old = LakeSql::new(&again, &AsOf::LakeVersion(c1.lake_version)).await.unwrap();
    let r = old.sql("SELECT run_id FROM runs").await.unwrap();
    assert_eq!(r.num_rows(), 1);
    let tagged = again.resolve(&AsOf::Tag("s3-tag".into())).await.unwrap();
    assert_eq!(tagged.versions["runs"], c2.table_version);
}
