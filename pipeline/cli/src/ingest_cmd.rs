//! `alldaynav ingest` and `alldaynav export mcap`.
#![allow(clippy::print_stdout)] // commands print their results

use std::path::PathBuf;

use alldaynav_ingest::export::Layout;
use alldaynav_ingest::{ExportFlavour, IngestConfig, IngestJob, McapExportJob};
use anyhow::Result;
use clap::{Args, Subcommand, ValueEnum};

/// Turn MCAP recordings (ROS 2 CDR or Foxglove) into a lake run.
///
/// Several files, or a folder of them, are one split recording. Topics are found from their
/// schemas when not named. The ingest commits whole or not at all.
///
/// Example: alldaynav ingest data_samples/mcap/sim-s1-ros2.mcap --run robot-1
#[derive(Debug, Args)]
pub struct IngestArgs {
    #[arg(required = true)]
    pub paths: Vec<PathBuf>,
    #[arg(long)]
    pub run: Option<String>,
    #[arg(long)]
    pub image_topic: Option<String>,
    #[arg(long)]
    pub pose_topic: Option<String>,
    /// Velocity command topic (geometry_msgs/msg/Twist); its commands become the actions of
    /// `transitions` rows between consecutive frames. Default: the only Twist topic.
    #[arg(long)]
    pub command_topic: Option<String>,
    /// Seconds per action waypoint (the policy's control period).
    #[arg(long, default_value_t = 0.2)]
    pub command_period: f64,
    /// Nearest laser return (m) under which a frame counts as a collision.
    #[arg(long, default_value_t = 0.25)]
    pub collision_range: f32,
    /// Keep the messages before a fault in a damaged file (cut off, bad CRC) instead of
    /// refusing the file.
    #[arg(long)]
    pub allow_truncated: bool,
    /// Tail one recording that is still being written, committing frames as they arrive;
    /// ends when the file is complete or has not grown for --idle-exit seconds.
    #[arg(long)]
    pub follow: bool,
    #[arg(long, default_value_t = 500)]
    pub poll_ms: u64,
    #[arg(long, default_value_t = 30)]
    pub idle_exit: u64,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum LayoutArg {
    Zstd,
    Lz4,
    Uncompressed,
    Unchunked,
    Summaryless,
}

#[derive(Debug, Subcommand)]
pub enum ExportCommand {
    /// A run's frames and poses as MCAP: Foxglove schemas (default; opens in Foxglove) or
    /// ROS 2 CDR (--ros2). With --ros2 and an --out that does not end in `.mcap`, a rosbag2
    /// folder: `NAME_0.mcap` (and more with --split-every) beside the `metadata.yaml` that
    /// `ros2 bag info` and `ros2 bag play` read.
    ///
    /// Example: alldaynav export mcap --run sim-expert --out out/sim.mcap
    /// Example: alldaynav export mcap --run sim-expert --ros2 --out out/sim_bag
    Mcap {
        #[arg(long)]
        run: String,
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        ros2: bool,
        #[arg(long, value_enum, default_value = "zstd")]
        layout: LayoutArg,
        /// Split into files of this many frames (NAME-000.mcap, ...).
        #[arg(long)]
        split_every: Option<usize>,
    },
    /// A run as a LeRobot v3.0 dataset (images as an `image` feature in Parquet, state =
    /// pose, action = motion to the next frame).
    ///
    /// Example: alldaynav export lerobot --run sim-expert --out out/lerobot
    Lerobot {
        #[arg(long)]
        run: String,
        #[arg(long)]
        out: PathBuf,
    },
}

pub async fn ingest(args: IngestArgs, lake_uri: &str) -> Result<()> {
    let lake =
        alldaynav_lake::Lake::create(lake_uri, alldaynav_lake::LakeOptions::from_env()).await?;
    let cfg = IngestConfig {
        run: args.run,
        image_topic: args.image_topic,
        pose_topic: args.pose_topic,
        command_topic: args.command_topic,
        command_period_s: args.command_period,
        collision_range_m: args.collision_range,
        allow_truncated: args.allow_truncated,
        ..Default::default()
    };
    let job = IngestJob { lake: &lake, cfg };
    let s = if args.follow {
        anyhow::ensure!(args.paths.len() == 1, "--follow tails one file");
        job.follow(
            &args.paths[0],
            std::time::Duration::from_millis(args.poll_ms),
            std::time::Duration::from_secs(args.idle_exit),
        )
        .await?
    } else {
        job.run(&args.paths).await?
    };
    println!(
        "ingested run {}: {} frames from {} ({} file{}); poses {} exact, {} interpolated, {} missing (pose topic {}); {} collisions (scan topic {})",
        s.run_id,
        s.frames,
        s.image_topic,
        s.files.len(),
        if s.files.len() == 1 { "" } else { "s" },
        s.poses_exact,
        s.poses_interpolated,
        s.poses_missing,
        s.pose_topic.as_deref().unwrap_or("none"),
        s.collisions,
        s.scan_topic.as_deref().unwrap_or("none"),
    );
    if let Some(topic) = &s.command_topic {
        println!(
            "{} transitions with actions from {topic} ({} components clamped to the action range)",
            s.transitions, s.actions_clamped
        );
    }
    for w in &s.warnings {
        println!("warning: {w}");
    }
    Ok(())
}

pub async fn export(cmd: ExportCommand, lake_uri: &str) -> Result<()> {
    match cmd {
        ExportCommand::Mcap { run, out, ros2, layout, split_every } => {
            let lake =
                alldaynav_lake::Lake::open(lake_uri, alldaynav_lake::LakeOptions::from_env())
                    .await?;
            let job = McapExportJob {
                lake: &lake,
                flavour: if ros2 { ExportFlavour::Ros2 } else { ExportFlavour::Foxglove },
                layout: match layout {
                    LayoutArg::Zstd => Layout::Zstd,
                    LayoutArg::Lz4 => Layout::Lz4,
                    LayoutArg::Uncompressed => Layout::Uncompressed,
                    LayoutArg::Unchunked => Layout::Unchunked,
                    LayoutArg::Summaryless => Layout::Summaryless,
                },
                split_every,
            };
            let s = job.run(&run, &out).await?;
            println!(
                "wrote {} frames, {} poses and {} velocity commands to {}",
                s.frames,
                s.poses,
                s.commands,
                s.files.join(", ")
            );
            Ok(())
        }
        ExportCommand::Lerobot { run, out } => {
            let lake =
                alldaynav_lake::Lake::open(lake_uri, alldaynav_lake::LakeOptions::from_env())
                    .await?;
            let s = alldaynav_ingest::lerobot::export_lerobot(&lake, &run, &out).await?;
            println!(
                "wrote a LeRobot v3.0 dataset to {}: {} episodes, {} frames, {} tasks, {} fps",
                out.display(),
                s.episodes,
                s.frames,
                s.tasks,
                s.fps
            );
            Ok(())
        }
    }
}
