//! The explicit-map baseline's memory (`bench-paper --methods map`): an occupancy grid of the
//! cells the agent has stood in and an object map of every object it has seen, built from
//! the run's own frames, and goals chosen by matching the instruction's text embedding to the
//! mapped objects' labels.
//!
//! - **Perception** is the one the built-in VLM captions from: the renderer's list of visible
//!   objects at a frame's pose (category, colour, pixel share, distance, image column), so
//!   the baseline sees what our memory's captions say and no more.
//! - **Map**: per object instance the label ("a red sofa in the living room"), the number of
//!   sightings, its position estimated from the pose, the bearing of its image column and
//!   its distance, and its best view (largest pixel share): that frame's pose and
//!   observation id are the goal's viewpoint and image.
//! - **Online and replayable**: the explorer updates the map after each episode from the
//!   frames it has just committed; [`ObjectMap::from_run`] rebuilds the same map from the
//!   run's observations in the lake (every `capture_every`-th step, in episode order), which
//!   is what a resumed explorer and the held-out evaluation use.
//! - **Choice**: the instruction's text embedding against each label's; below
//!   `min_similarity`, or with nothing mapped, the gallery (as the hybrid goal does).

use std::collections::BTreeMap;

use alldaynav_lake::{Lake, Scan};
use alldaynav_models::ImageTextEmbedder;
use alldaynav_schemas::ObservationRow;
use alldaynav_sim::Simulator;
use alldaynav_sim::render::RenderMeta;
use serde::{Deserialize, Serialize};

use crate::JobError;
use crate::goal::{FallbackReason, GoalChoice, GoalSource, search_gallery};

/// Settings of the object map.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObjectMapConfig {
    /// Occupancy cell size, metres.
    pub cell_m: f32,
    /// A frame adds to the map every this many steps (the memory's capture rate).
    pub capture_every: i64,
    /// An object is mapped from a frame where it covers at least this share (the share at
    /// which a caption names it).
    pub min_share: f32,
    /// Below this cosine between instruction and label the gallery is used.
    pub min_similarity: f32,
}

impl Default for ObjectMapConfig {
    fn default() -> Self {
        Self { cell_m: 0.5, capture_every: 5, min_share: 0.01, min_similarity: 0.3 }
    }
}

/// One mapped object.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MappedObject {
    pub object_id: String,
    pub label: String,
    pub sightings: u32,
    /// Estimated position (mean over sightings), metres.
    pub position: [f32; 2],
    /// Its best view: pixel share, pose and observation.
    pub best_share: f32,
    pub view_pose: [f32; 3],
    pub view_obs_id: String,
}

/// The occupancy grid and the object map.
#[derive(Debug, Clone, Default)]
pub struct ObjectMap {
    pub config: ObjectMapConfig,
    /// Frames seen per cell (cells the agent stood in are free space).
    pub occupancy: BTreeMap<(i32, i32), u32>,
    pub objects: BTreeMap<String, MappedObject>,
    fov_rad: f32,
    /// Label embeddings, in `objects` order, when computed for the current labels.
    label_embeddings: Option<Vec<Vec<f32>>>,
}

impl ObjectMap {
    pub fn new(config: ObjectMapConfig, fov_deg: f32) -> Self {
        Self { config, fov_rad: fov_deg.to_radians(), ..Default::default() }
    }

    /// Adds what a frame at `pose` shows.
    pub fn observe(&mut self, obs_id: &str, pose: [f32; 3], meta: &RenderMeta) {
        let cell = (
            (pose[0] / self.config.cell_m).floor() as i32,
            (pose[1] / self.config.cell_m).floor() as i32,
        );
        *self.occupancy.entry(cell).or_default() += 1;
        for o in meta.objects.iter().filter(|o| o.pixel_share >= self.config.min_share) {
            // Image column 0 is the left edge: a bearing to the left of the heading.
            let bearing = pose[2] + (0.5 - o.centre_x) * self.fov_rad;
            let at = [pose[0] + o.distance * bearing.cos(), pose[1] + o.distance * bearing.sin()];
            let new = !self.objects.contains_key(&o.id);
            let m = self.objects.entry(o.id.clone()).or_insert_with(|| MappedObject {
                object_id: o.id.clone(),
                label: format!("a {} {} in the {}", o.colour, o.category, meta.room_kind),
                sightings: 0,
                position: at,
                best_share: 0.0,
                view_pose: pose,
                view_obs_id: obs_id.to_string(),
            });
            let n = m.sightings as f32;
            m.position =
                [(m.position[0] * n + at[0]) / (n + 1.0), (m.position[1] * n + at[1]) / (n + 1.0)];
            m.sightings += 1;
            if o.pixel_share > m.best_share {
                m.best_share = o.pixel_share;
                m.view_pose = pose;
                m.view_obs_id = obs_id.to_string();
            }
            if new {
                self.label_embeddings = None;
            }
        }
    }

    /// Adds the frames of `obs` that are on the capture rate, rendering what each shows.
    pub fn observe_frames(&mut self, sim: &Simulator, obs: &[ObservationRow]) {
        let every = self.config.capture_every.max(1);
        for o in obs.iter().filter(|o| o.step >= 0 && o.step % every == 0) {
            if let (Some(x), Some(y), Some(yaw)) = (o.pose_x, o.pose_y, o.pose_yaw)
                && let (_, Some(meta)) = sim.render_at([x, y, yaw], true)
            {
                self.observe(&o.obs_id, [x, y, yaw], &meta);
            }
        }
    }

    /// The map of `run_id`'s frames in the lake (episodes in id order, steps in order).
    pub async fn from_run(
        lake: &Lake,
        run_id: &str,
        sim: &Simulator,
        config: ObjectMapConfig,
    ) -> Result<Self, JobError> {
        let mut map = Self::new(config, sim.config().camera.fov_deg);
        let filter = format!("run_id = {} AND step >= 0", alldaynav_lake::sql_string(run_id));
        let batches = lake
            .scan(
                "observations",
                None,
                &Scan::default().filter(filter).columns(&[
                    "obs_id",
                    "episode_id",
                    "step",
                    "pose_x",
                    "pose_y",
                    "pose_yaw",
                ]),
            )
            .await?;
        let mut frames: Vec<(String, i64, String, [f32; 3])> = Vec::new();
        for b in &batches {
            use arrow_array::cast::AsArray;
            let col = |n: &str| {
                b.column_by_name(n)
                    .ok_or_else(|| JobError::Config(format!("observations has no `{n}` column")))
            };
            let ids = col("obs_id")?.as_string::<i32>();
            let eps = col("episode_id")?.as_string::<i32>();
            let steps = col("step")?.as_primitive::<arrow_array::types::Int64Type>();
            let xs = col("pose_x")?.as_primitive::<arrow_array::types::Float32Type>();
            let ys = col("pose_y")?.as_primitive::<arrow_array::types::Float32Type>();
            let yaws = col("pose_yaw")?.as_primitive::<arrow_array::types::Float32Type>();
            for i in 0..b.num_rows() {
                use arrow_array::Array;
                let step = steps.value(i);
                if step % config.capture_every.max(1) != 0
                    || xs.is_null(i)
                    || ys.is_null(i)
                    || yaws.is_null(i)
                {
                    continue;
                }
                let ep = if eps.is_null(i) { String::new() } else { eps.value(i).to_string() };
                frames.push((
                    ep,
                    step,
                    ids.value(i).to_string(),
                    [xs.value(i), ys.value(i), yaws.value(i)],
                ));
            }
        }
        frames.sort_by(|a, b| (&a.0, a.1, &a.2).cmp(&(&b.0, b.1, &b.2)));
        for (_, _, id, pose) in frames {
            if let (_, Some(meta)) = sim.render_at(pose, true) {
                map.observe(&id, pose, &meta);
            }
        }
        Ok(map)
    }

    /// The goal for `instruction`: the mapped object whose label is nearest by text
    /// embedding, or the gallery.
    pub async fn choose(
        &mut self,
        lake: &Lake,
        embedder: &dyn ImageTextEmbedder,
        instruction: &str,
    ) -> Result<GoalChoice, JobError> {
        let gallery = |reason: FallbackReason, confidence: Option<f32>, n: usize| async move {
            let (row, similarity) = search_gallery(lake, embedder, instruction).await?;
            Ok::<_, JobError>(GoalChoice {
                source: GoalSource::Gallery,
                goal_id: row.gallery_id,
                caption: row.caption,
                confidence,
                fallback_reason: Some(reason),
                memory_choice: None,
                pose: None,
                gallery_similarity: Some(similarity),
                memory_size: n,
                memory_version: 0,
                image: row.image,
                image_format: row.image_format,
            })
        };
        let n = self.objects.len();
        if n == 0 {
            return gallery(FallbackReason::EmptyMemory, None, 0).await;
        }
        if self.label_embeddings.is_none() {
            let labels: Vec<&str> = self.objects.values().map(|o| o.label.as_str()).collect();
            self.label_embeddings = Some(embedder.embed_texts(&labels)?);
        }
        let q = embedder.embed_texts(&[instruction])?.remove(0);
        let dot = |e: &Vec<f32>| e.iter().zip(&q).map(|(a, b)| a * b).sum::<f32>();
        let (best, similarity) = self
            .label_embeddings
            .as_ref()
            .expect("computed above")
            .iter()
            .enumerate()
            .map(|(i, e)| (i, dot(e)))
            // The first of equals (objects are in id order).
            .fold((0, f32::NEG_INFINITY), |acc, x| if x.1 > acc.1 { x } else { acc });
        if similarity < self.config.min_similarity {
            return gallery(FallbackReason::LowConfidence, Some(similarity), n).await;
        }
        let o = self.objects.values().nth(best).expect("index of a mapped object");
        let esc = alldaynav_lake::sql_string(&o.view_obs_id);
        let row: ObservationRow = lake
            .read::<ObservationRow>(None, &Scan::default().filter(format!("obs_id = {esc}")))
            .await?
            .into_iter()
            .next()
            .ok_or_else(|| {
                JobError::Config(format!("mapped view `{}` is not in observations", o.view_obs_id))
            })?;
        Ok(GoalChoice {
            source: GoalSource::Map,
            goal_id: o.view_obs_id.clone(),
            caption: o.label.clone(),
            confidence: Some(similarity),
            fallback_reason: None,
            memory_choice: Some(o.object_id.clone()),
            pose: Some(o.view_pose),
            gallery_similarity: None,
            memory_size: n,
            memory_version: 0,
            image: row.image,
            image_format: row.image_format,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use alldaynav_sim::render::VisibleObject;

    fn seen(id: &str, share: f32, distance: f32, centre_x: f32) -> VisibleObject {
        VisibleObject {
            id: id.into(),
            category: "sofa".into(),
            colour: "red".into(),
            size: "large".into(),
            pixel_share: share,
            distance,
            centre_x,
            room: "living".into(),
            cell_share: Vec::new(),
        }
    }

    fn meta(objects: Vec<VisibleObject>) -> RenderMeta {
        RenderMeta {
            room: "living".into(),
            room_kind: "living room".into(),
            objects,
            window_share: 0.0,
        }
    }

    #[test]
    fn the_map_keeps_each_objects_best_view_and_estimates_where_it_is() {
        let mut m = ObjectMap::new(ObjectMapConfig::default(), 90.0);
        // Straight ahead (column 0.5) at 2 m, facing +x from the origin: at (2, 0).
        m.observe("a", [0.0, 0.0, 0.0], &meta(vec![seen("sofa-1", 0.05, 2.0, 0.5)]));
        // From (0, 1) facing +x, at the left edge of a 90 degree view: 45 degrees left, 2 m.
        m.observe(
            "b",
            [0.0, 1.0, 0.0],
            &meta(vec![seen("sofa-1", 0.2, 2.0, 0.0), seen("cup-1", 0.001, 1.0, 0.5)]),
        );
        assert_eq!(m.objects.len(), 1, "a share under 1% is not mapped");
        let o = &m.objects["sofa-1"];
        assert_eq!((o.sightings, o.view_obs_id.as_str(), o.view_pose), (2, "b", [0.0, 1.0, 0.0]));
        assert_eq!(o.label, "a red sofa in the living room");
        let second = [
            2.0 * std::f32::consts::FRAC_PI_4.cos(),
            1.0 + 2.0 * std::f32::consts::FRAC_PI_4.sin(),
        ];
        assert!((o.position[0] - (2.0 + second[0]) / 2.0).abs() < 1e-5);
        assert!((o.position[1] - second[1] / 2.0).abs() < 1e-5);
        assert_eq!(m.occupancy.len(), 2);
        assert_eq!(m.occupancy[&(0, 2)], 1);
    }
}
