//! The training set of the feature policy, in memory: every frame's quantised features once,
//! and episodes as runs of consecutive frames with their labels. What the trainer samples
//! from; built by [`crate::generate`] or read back from a lake snapshot ([`crate::lake`]).

use alldaynav_models::nav::features::{QUANT_RANGE, dequantise_into};
use alldaynav_models::nav::session::dead_reckon;

/// One step of an episode: what was executed, and the labels of its state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavStep {
    /// The first waypoint the driver executed from this state (zero for a stop).
    pub executed: [f32; 3],
    /// That step collided.
    pub collided: bool,
    /// The searching expert's first waypoint here (the action label).
    pub label: [f32; 3],
    /// The expert's own decision here was to stop (its label then carries no motion).
    pub label_stop: bool,
    /// Inside the success region (1 m geodesic, 45 degrees): the stop head's label.
    pub at_goal: bool,
    /// Geodesic metres to the goal view.
    pub geodesic_m: f32,
    /// The goal object is in view (a share of the frame, within range).
    pub visible: bool,
    /// The goal has been in view at some step up to this one (the expert knows where it is).
    pub found: bool,
    /// The goal view's pose in the robot frame (x, y metres, yaw radians).
    pub goal_pose: [f32; 3],
    /// Share of each feature-grid cell the goal object covers, x 255 (where it is in view).
    pub goal_cells: [u8; GOAL_CELLS],
}

/// Cells of the feature grid (8 x 6 at 128 x 96), the goal-in-cell label's length.
pub const GOAL_CELLS: usize = 48;

/// An episode: `steps.len()` frames from `first_frame` on, one per step, and its goal frame.
#[derive(Debug, Clone, PartialEq)]
pub struct NavEpisode {
    pub goal_frame: u32,
    pub first_frame: u32,
    pub steps: Vec<NavStep>,
    /// Dead-reckoned pose of every step's frame in the episode's start frame
    /// ([`dead_reckon`] of the executed moves: what the policy itself can know).
    pub poses: Vec<[f32; 3]>,
    /// Every step's executed first waypoint and collision (the context's input).
    pub moves: Vec<([f32; 3], bool)>,
}

impl NavEpisode {
    pub fn new(goal_frame: u32, first_frame: u32, steps: Vec<NavStep>) -> Self {
        let mut poses = Vec::with_capacity(steps.len());
        let mut p = [0.0; 3];
        for s in &steps {
            poses.push(p);
            p = dead_reckon(p, s.executed, s.collided);
        }
        let moves = steps.iter().map(|s| (s.executed, s.collided)).collect();
        Self { goal_frame, first_frame, steps, poses, moves }
    }
}

/// Frames and episodes.
#[derive(Debug, Clone, Default)]
pub struct NavDataset {
    pub cells: usize,
    pub cell_dim: usize,
    /// Quantised cells of every frame, `frames x cells x cell_dim` bytes.
    pub frames: Vec<u8>,
    /// GAP of every frame's cells, `frames x cell_dim` (a history token's input).
    pub pooled: Vec<f32>,
    pub episodes: Vec<NavEpisode>,
}

impl NavDataset {
    pub fn new(cells: usize, cell_dim: usize) -> Self {
        Self { cells, cell_dim, ..Default::default() }
    }

    pub fn frame_count(&self) -> usize {
        self.frames.len() / (self.cells * self.cell_dim).max(1)
    }

    pub fn steps(&self) -> usize {
        self.episodes.iter().map(|e| e.steps.len()).sum()
    }

    /// Appends a frame's quantised cells; returns its index.
    pub fn push_frame(&mut self, quantised: &[u8]) -> u32 {
        let n = self.cells * self.cell_dim;
        assert_eq!(quantised.len(), n, "a frame of {} numbers, not {n}", quantised.len());
        let index = self.frame_count() as u32;
        self.frames.extend_from_slice(quantised);
        let mut cells = vec![0f32; n];
        dequantise_into(quantised, &mut cells);
        self.pooled.extend(alldaynav_models::nav::net::gap(&cells, self.cell_dim));
        index
    }

    /// A frame's cells, dequantised into `out`.
    pub fn frame_into(&self, frame: u32, out: &mut [f32]) {
        let n = self.cells * self.cell_dim;
        let at = frame as usize * n;
        dequantise_into(&self.frames[at..at + n], out);
    }

    pub fn pooled(&self, frame: u32) -> &[f32] {
        let at = frame as usize * self.cell_dim;
        &self.pooled[at..at + self.cell_dim]
    }

    /// A seeded dataset of random frames and labels (tests and benchmarks): `episodes`
    /// episodes of `len` steps each, and their goals.
    pub fn synthetic(
        cells: usize,
        cell_dim: usize,
        episodes: usize,
        len: usize,
        seed: u64,
    ) -> Self {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut data = Self::new(cells, cell_dim);
        let n = cells * cell_dim;
        let frame = |rng: &mut rand_chacha::ChaCha8Rng, data: &mut Self| {
            let q: Vec<u8> = (0..n).map(|_| rng.random::<u8>()).collect();
            data.push_frame(&q)
        };
        for _ in 0..episodes {
            let goal = frame(&mut rng, &mut data);
            let first = data.frame_count() as u32;
            let steps = (0..len)
                .map(|_| {
                    frame(&mut rng, &mut data);
                    let w = [
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                    ];
                    NavStep {
                        executed: w,
                        collided: rng.random::<f32>() < 0.05,
                        label: w,
                        label_stop: false,
                        at_goal: rng.random::<f32>() < 0.1,
                        geodesic_m: rng.random_range(0.0..10.0),
                        visible: rng.random::<f32>() < 0.3,
                        found: rng.random::<f32>() < 0.5,
                        goal_pose: [
                            rng.random_range(-4.0..4.0),
                            rng.random_range(-4.0..4.0),
                            rng.random_range(-3.0..3.0),
                        ],
                        goal_cells: [0; GOAL_CELLS].map(|_| rng.random::<u8>()),
                    }
                })
                .collect();
            data.episodes.push(NavEpisode::new(goal, first, steps));
        }
        data
    }

    /// Appends another dataset's frames and episodes.
    pub fn extend(&mut self, other: NavDataset) {
        assert_eq!((self.cells, self.cell_dim), (other.cells, other.cell_dim));
        let offset = self.frame_count() as u32;
        self.frames.extend(other.frames);
        self.pooled.extend(other.pooled);
        self.episodes.extend(other.episodes.into_iter().map(|mut e| {
            e.goal_frame += offset;
            e.first_frame += offset;
            e
        }));
    }
}

/// The range a quantised number covers (for documentation and checks).
pub const RANGE: f32 = QUANT_RANGE;

/// The on-disk form of a dataset for quick experiments outside the lake: a JSON header line
/// (cells, cell_dim, episodes) then the raw frame bytes.
mod file {
    use serde::{Deserialize, Serialize};

    #[derive(Serialize, Deserialize)]
    pub(super) struct Step(
        pub [f32; 3],
        pub bool,
        pub [f32; 3],
        pub bool,
        pub bool,
        pub f32,
        pub bool,
        pub bool,
        pub [f32; 3],
        pub Vec<u8>,
    );

    #[derive(Serialize, Deserialize)]
    pub(super) struct Episode {
        pub goal_frame: u32,
        pub first_frame: u32,
        pub steps: Vec<Step>,
    }

    #[derive(Serialize, Deserialize)]
    pub(super) struct Header {
        pub format: String,
        pub cells: usize,
        pub cell_dim: usize,
        pub frames: usize,
        pub episodes: Vec<Episode>,
    }
}

const FILE_FORMAT: &str = "alldaynav-nav-dataset-3";

impl NavDataset {
    /// Writes the dataset to `path` ([`file`] format).
    pub fn save(&self, path: &std::path::Path) -> Result<(), crate::NavError> {
        use std::io::Write;
        let header = file::Header {
            format: FILE_FORMAT.into(),
            cells: self.cells,
            cell_dim: self.cell_dim,
            frames: self.frame_count(),
            episodes: self
                .episodes
                .iter()
                .map(|e| file::Episode {
                    goal_frame: e.goal_frame,
                    first_frame: e.first_frame,
                    steps: e
                        .steps
                        .iter()
                        .map(|s| {
                            file::Step(
                                s.executed,
                                s.collided,
                                s.label,
                                s.label_stop,
                                s.at_goal,
                                s.geodesic_m,
                                s.visible,
                                s.found,
                                s.goal_pose,
                                s.goal_cells.to_vec(),
                            )
                        })
                        .collect(),
                })
                .collect(),
        };
        let io = |e| crate::NavError::io(path, e);
        let mut f = std::io::BufWriter::new(std::fs::File::create(path).map_err(io)?);
        serde_json::to_writer(&mut f, &header)?;
        f.write_all(b"\n").map_err(io)?;
        f.write_all(&self.frames).map_err(io)?;
        f.flush().map_err(io)
    }

    /// Reads a dataset written by [`Self::save`].
    pub fn load(path: &std::path::Path) -> Result<Self, crate::NavError> {
        let bytes = std::fs::read(path).map_err(|e| crate::NavError::io(path, e))?;
        let nl = bytes.iter().position(|b| *b == b'\n').ok_or_else(|| {
            crate::NavError::Config(format!(
                "{}: not a nav dataset file (no header line)",
                path.display()
            ))
        })?;
        let header: file::Header = serde_json::from_slice(&bytes[..nl])?;
        if header.format != FILE_FORMAT {
            return Err(crate::NavError::Config(format!(
                "{}: format {} is not {FILE_FORMAT}",
                path.display(),
                header.format
            )));
        }
        let raw = &bytes[nl + 1..];
        let n = header.cells * header.cell_dim;
        if raw.len() != header.frames * n {
            return Err(crate::NavError::Config(format!(
                "{}: {} bytes of frames where the header says {} frames of {n}",
                path.display(),
                raw.len(),
                header.frames
            )));
        }
        let mut data = NavDataset::new(header.cells, header.cell_dim);
        for f in raw.chunks_exact(n) {
            data.push_frame(f);
        }
        data.episodes = header
            .episodes
            .into_iter()
            .map(|e| {
                let steps = e
                    .steps
                    .into_iter()
                    .map(|s| NavStep {
                        executed: s.0,
                        collided: s.1,
                        label: s.2,
                        label_stop: s.3,
                        at_goal: s.4,
                        geodesic_m: s.5,
                        visible: s.6,
                        found: s.7,
                        goal_pose: s.8,
                        goal_cells: {
                            let mut c = [0u8; GOAL_CELLS];
                            for (d, v) in c.iter_mut().zip(&s.9) {
                                *d = *v;
                            }
                            c
                        },
                    })
                    .collect();
                NavEpisode::new(e.goal_frame, e.first_frame, steps)
            })
            .collect();
        Ok(data)
    }
}
