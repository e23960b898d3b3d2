//! The loopback load test: N robot sessions, each streaming frames at a fixed rate (the
//! paper's 5 Hz) for a bounded time, each frame's latency measured from send to waypoints.

use std::time::{Duration, Instant};

use serde::Serialize;

use crate::BridgeError;
use crate::client::{BridgeClient, Link, frame_message};

/// What to run.
#[derive(Debug, Clone)]
pub struct LoadConfig {
    pub sessions: usize,
    pub hz: f64,
    pub seconds: f64,
    pub websocket: bool,
    /// JPEG frames every session cycles through (each starts at its own offset).
    pub frames: Vec<Vec<u8>>,
    pub instruction: String,
}

/// What it measured.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct LoadReport {
    pub sessions: usize,
    pub hz: f64,
    pub seconds: f64,
    pub transport: String,
    pub frames_answered: u64,
    pub errors: u64,
    /// Frames answered per second per session (the target is `hz`).
    pub achieved_hz: f64,
    pub latency_p50_ms: f64,
    pub latency_p90_ms: f64,
    pub latency_p99_ms: f64,
    pub latency_max_ms: f64,
    pub episodes: u64,
}

/// The `q` quantile of sorted values (nearest rank).
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let k = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[k - 1]
}

/// Runs the sessions against `client`'s server.
pub async fn run_load(client: &BridgeClient, cfg: &LoadConfig) -> Result<LoadReport, BridgeError> {
    if cfg.frames.is_empty() || cfg.sessions == 0 || cfg.hz <= 0.0 {
        return Err(BridgeError::Config("load: frames, sessions and hz must be non-empty".into()));
    }
    let mut tasks = Vec::new();
    for s in 0..cfg.sessions {
        let client = client.clone();
        let cfg = cfg.clone();
        tasks.push(tokio::spawn(async move { one_session(client, cfg, s).await }));
    }
    let mut latencies = Vec::new();
    let mut report = LoadReport {
        sessions: cfg.sessions,
        hz: cfg.hz,
        seconds: cfg.seconds,
        transport: if cfg.websocket { "websocket" } else { "http" }.into(),
        ..Default::default()
    };
    for t in tasks {
        let (lat, errors, episodes) =
            t.await.map_err(|e| BridgeError::Client(format!("load session: {e}")))??;
        latencies.extend(lat);
        report.errors += errors;
        report.episodes += episodes;
    }
    latencies.sort_by(f64::total_cmp);
    report.frames_answered = latencies.len() as u64;
    report.achieved_hz = latencies.len() as f64 / cfg.sessions as f64 / cfg.seconds;
    report.latency_p50_ms = quantile(&latencies, 0.50);
    report.latency_p90_ms = quantile(&latencies, 0.90);
    report.latency_p99_ms = quantile(&latencies, 0.99);
    report.latency_max_ms = latencies.last().copied().unwrap_or(f64::NAN);
    Ok(report)
}

/// One robot: open, instruct, stream at `hz` until the time is up, close. Latencies (ms) of
/// answered frames, errors, episodes begun.
async fn one_session(
    client: BridgeClient,
    cfg: LoadConfig,
    index: usize,
) -> Result<(Vec<f64>, u64, u64), BridgeError> {
    let opened = client.open(&format!("load-{index:03}")).await?;
    let mut link = if cfg.websocket {
        Link::Ws(Box::new(client.websocket(&opened.session_id).await?))
    } else {
        Link::Http { client: client.clone(), session: opened.session_id.clone() }
    };
    let mut ticker = tokio::time::interval(Duration::from_secs_f64(1.0 / cfg.hz));
    // A robot that fell behind sends its next frame at the next tick, not a burst.
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let end = Instant::now() + Duration::from_secs_f64(cfg.seconds);
    let (mut lat, mut errors, mut episodes) = (Vec::new(), 0u64, 0u64);
    let mut in_episode = false;
    let mut k = index * 7;
    let t0 = Instant::now();
    while Instant::now() < end {
        if !in_episode {
            match link.instruction(Some(&cfg.instruction)).await {
                Ok(_) => {
                    episodes += 1;
                    in_episode = true;
                }
                Err(e) => {
                    tracing::warn!(error = %e, "load: instruction failed");
                    errors += 1;
                    continue;
                }
            }
        }
        ticker.tick().await;
        let jpeg = &cfg.frames[k % cfg.frames.len()];
        k += 1;
        let t = t0.elapsed().as_micros() as i64;
        let sent = Instant::now();
        match link.frame(frame_message(jpeg, t, None, false)).await {
            Ok(r) => {
                lat.push(sent.elapsed().as_secs_f64() * 1e3);
                in_episode = !r.episode_done;
            }
            Err(e) => {
                tracing::warn!(error = %e, "load: frame failed");
                errors += 1;
            }
        }
    }
    if in_episode {
        let _ = link.end("load test over").await;
    }
    if let Link::Ws(ws) = link {
        let _ = ws.close().await;
    }
    client.close(&opened.session_id).await?;
    Ok((lat, errors, episodes))
}

#[cfg(test)]
mod tests {
    #[test]
    fn quantiles() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(super::quantile(&v, 0.5), 50.0);
        assert_eq!(super::quantile(&v, 0.99), 99.0);
        assert_eq!(super::quantile(&v, 1.0), 100.0);
        assert!(super::quantile(&[], 0.5).is_nan());
    }
}
