//! The goal gallery: the paper's "internet" images, the fallback when memory is sparse or
//! unsure.
//!
//! `GalleryBuildJob` photographs every object category in a studio of its own (a room kind
//! the category is not usually found in, a colour outside its usual ones for the first shot,
//! a narrower lens, a higher camera, off-centre framing and a colour grade with vignette), so
//! gallery images are never renders of the evaluation scenes and differ from the robot's view
//! as web photos do. It writes JPEGs and `gallery.jsonl` to `data_samples/gallery/`;
//! `load_gallery` embeds them and writes the lake's `gallery` table.

use std::path::Path;

use alldaynav_lake::{Lake, Scan, WriteContext};
use alldaynav_models::ImageTextEmbedder;
use alldaynav_schemas::{Embedding, GalleryRow};
use alldaynav_sim::render::CameraConfig;
use alldaynav_sim::scene::{ObjectSpec, RoomSpec, SceneFile, Side};
use alldaynav_sim::vocab::{CATEGORIES, COLOURS, ROOM_KINDS};
use alldaynav_sim::{SimConfig, Simulator};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tracing::info;

use crate::JobError;
use crate::files::{io_error, read_jsonl, write_jsonl};

/// One gallery image as listed in `gallery.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GalleryItem {
    pub gallery_id: String,
    /// JPEG file next to the manifest.
    pub file: String,
    pub caption: String,
    pub category: String,
    pub colour: String,
    /// How it was made (studio room kind, lens, camera height).
    pub source: String,
}

/// Gallery settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GalleryBuildConfig {
    pub per_category: usize,
    pub seed: u64,
    pub width: u32,
    pub height: u32,
}

impl Default for GalleryBuildConfig {
    fn default() -> Self {
        let cam = CameraConfig::default();
        Self { per_category: 3, seed: 11, width: cam.width, height: cam.height }
    }
}

const STUDIO: f32 = 6.0;

/// A studio scene: one room of `room_kind` with one object in the middle facing south.
fn studio(category: &str, colour: &str, size: &str, room_kind: &str) -> SceneFile {
    SceneFile {
        format: "alldaynav-scene".into(),
        version: alldaynav_sim::scene::SCENE_FORMAT_VERSION,
        name: format!("studio-{category}"),
        rooms: vec![RoomSpec {
            name: "studio".into(),
            kind: room_kind.into(),
            rect: [0.0, 0.0, STUDIO, STUDIO],
        }],
        doors: Vec::new(),
        windows: Vec::new(),
        objects: vec![ObjectSpec {
            id: "item".into(),
            category: category.into(),
            colour: colour.into(),
            size: size.into(),
            at: [STUDIO / 2.0, STUDIO * 0.62],
            facing: Side::South,
        }],
        starts: Vec::new(),
        events: Vec::new(),
    }
}

/// A warm or cool grade, a contrast lift and a vignette: what a phone camera does.
fn grade(img: &mut image::RgbImage, rng: &mut ChaCha8Rng) {
    let tint =
        [rng.random_range(0.9..1.12), rng.random_range(0.95..1.05), rng.random_range(0.88..1.1)];
    let contrast: f32 = rng.random_range(1.05..1.25);
    let (w, h) = (img.width() as f32, img.height() as f32);
    for (x, y, p) in img.enumerate_pixels_mut() {
        let dx = (x as f32 + 0.5) / w - 0.5;
        let dy = (y as f32 + 0.5) / h - 0.5;
        let vignette = 1.0 - 0.8 * (dx * dx + dy * dy);
        for (c, t) in p.0.iter_mut().zip(tint) {
            let v = *c as f32 / 255.0;
            let v = ((v - 0.5) * contrast + 0.5) * t * vignette;
            *c = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        }
    }
}

/// Renders the gallery into `dir` (JPEGs and `gallery.jsonl`); deterministic per seed.
pub fn build_gallery(dir: &Path, cfg: &GalleryBuildConfig) -> Result<Vec<GalleryItem>, JobError> {
    std::fs::create_dir_all(dir).map_err(|e| io_error(dir, e))?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut items = Vec::new();
    for cat in CATEGORIES {
        for shot in 0..cfg.per_category {
            // First shot in a colour the category does not usually come in, if there is one.
            let unusual: Vec<&str> =
                COLOURS.iter().map(|c| c.0).filter(|c| !cat.colours.contains(c)).collect();
            let colour = if shot == 0 && !unusual.is_empty() {
                unusual[rng.random_range(0..unusual.len())]
            } else {
                cat.colours[rng.random_range(0..cat.colours.len())]
            };
            let elsewhere: Vec<&str> =
                ROOM_KINDS.iter().map(|r| r.name).filter(|r| !cat.rooms.contains(r)).collect();
            let room = elsewhere[rng.random_range(0..elsewhere.len())];
            let size = ["small", "medium", "large"][rng.random_range(0..3)];
            let fov: f32 = rng.random_range(60.0..90.0);
            let height_m: f32 = rng.random_range(0.9..1.4);
            let camera = CameraConfig {
                width: cfg.width,
                height: cfg.height,
                fov_deg: fov,
                height_m,
                lighting_jitter: 0.3,
                lighting_seed: rng.random(),
                ..CameraConfig::default()
            };
            let sim = Simulator::new(
                studio(cat.name, colour, size, room),
                SimConfig { camera, ..SimConfig::default() },
            )?;
            let o = &sim.scene().objects[0];
            // Far enough to frame the whole object in the narrower lens, a little off-axis.
            let extent = o.half[0].max(o.half[1]).max(o.height * 0.5);
            let dist = (1.2 + 2.2 * extent + rng.random_range(0.0..0.8)).min(o.y - 0.4);
            let side = rng.random_range(-0.6f32..0.6);
            let (cx, cy) = (o.x + side, o.y - dist);
            let yaw = (o.y - cy).atan2(o.x - cx) + rng.random_range(-0.12f32..0.12);
            let (frame, _) = sim.render_at([cx, cy, yaw], false);
            let mut img = frame.to_image();
            grade(&mut img, &mut rng);
            let gallery_id = format!("gallery-{}-{shot}", cat.name.replace(' ', "-"));
            let file = format!("{gallery_id}.jpg");
            let mut jpeg = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90)
                .encode_image(&img)
                .map_err(|e| JobError::Image(e.to_string()))?;
            let path = dir.join(&file);
            std::fs::write(&path, &jpeg).map_err(|e| io_error(&path, e))?;
            let noun = if size == "medium" {
                format!("{colour} {}", cat.name)
            } else {
                format!("{size} {colour} {}", cat.name)
            };
            let caption = match shot % 3 {
                0 => format!("Stock photo of a {noun}."),
                1 => format!("A {noun} in a {room}, product shot."),
                _ => format!("Interior photo: {noun}."),
            };
            items.push(GalleryItem {
                gallery_id,
                file,
                caption,
                category: cat.name.into(),
                colour: colour.into(),
                source: format!("studio {room}, {fov:.0} deg lens, camera at {height_m:.2} m"),
            });
        }
    }
    write_jsonl(&dir.join("gallery.jsonl"), &items)?;
    info!(images = items.len(), dir = %dir.display(), "gallery written");
    Ok(items)
}

/// Reads `gallery.jsonl` of a gallery folder.
pub fn read_gallery(dir: &Path) -> Result<Vec<GalleryItem>, JobError> {
    read_jsonl(&dir.join("gallery.jsonl"), "a gallery item")
}

/// The gallery folder shipped with the repository.
pub fn default_gallery_dir() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../data_samples/gallery")
}

/// Embeds a gallery folder's images and writes them to the lake's `gallery` table (an upsert
/// on `gallery_id`, so loading twice changes nothing). Returns the rows written.
pub async fn load_gallery(
    lake: &Lake,
    dir: &Path,
    embedder: &dyn ImageTextEmbedder,
) -> Result<usize, JobError> {
    let items = read_gallery(dir)?;
    let mut rows = Vec::with_capacity(items.len());
    for chunk in items.chunks(32) {
        let mut bytes = Vec::new();
        let mut images = Vec::new();
        for item in chunk {
            let path = dir.join(&item.file);
            let b = std::fs::read(&path).map_err(|e| io_error(&path, e))?;
            let img = image::load_from_memory(&b)
                .map_err(|e| JobError::Image(format!("{}: {e}", path.display())))?
                .to_rgb8();
            bytes.push(b);
            images.push(img);
        }
        let refs: Vec<&image::RgbImage> = images.iter().collect();
        let embeddings = embedder.embed_images(&refs)?;
        for ((item, b), e) in chunk.iter().zip(bytes).zip(embeddings) {
            rows.push(GalleryRow {
                gallery_id: item.gallery_id.clone(),
                image: b,
                image_format: "jpeg".into(),
                caption: item.caption.clone(),
                embedding: Embedding(e),
                source: format!("{} ({})", item.file, item.source),
            });
        }
    }
    let ctx = WriteContext::new("gallery_load", "gallery").with_params(&serde_json::json!({
        "dir": dir.display().to_string(),
        "embedder": embedder.name(),
    }));
    lake.upsert("gallery_id", &rows, &ctx).await?;
    Ok(rows.len())
}

/// Loads the shipped gallery into the lake unless its table already has rows.
pub async fn ensure_gallery(
    lake: &Lake,
    embedder: &dyn ImageTextEmbedder,
) -> Result<u64, JobError> {
    let n = lake.count_rows("gallery", None).await?;
    if n > 0 {
        return Ok(n);
    }
    info!("gallery table empty: loading data_samples/gallery");
    Ok(load_gallery(lake, &default_gallery_dir(), embedder).await? as u64)
}

/// Gallery rows without their images, for search results.
pub async fn gallery_rows(lake: &Lake) -> Result<Vec<GalleryRow>, JobError> {
    Ok(lake.read::<GalleryRow>(None, &Scan::default()).await?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn committed_gallery_equals_a_fresh_build() {
        let tmp = tempfile::tempdir().unwrap();
        let items = build_gallery(tmp.path(), &GalleryBuildConfig::default()).unwrap();
        let committed = read_gallery(&default_gallery_dir()).unwrap();
        assert_eq!(items, committed, "run `alldaynav gallery build`");
        assert_eq!(items.len(), CATEGORIES.len() * 3);
        for i in &items {
            let fresh = std::fs::read(tmp.path().join(&i.file)).unwrap();
            let shipped = std::fs::read(default_gallery_dir().join(&i.file)).unwrap();
            assert!(fresh == shipped, "{} differs from a fresh build", i.file);
        }
        // Every category, never in a room kind it is placed in by the generator.
        for cat in CATEGORIES {
            let mine: Vec<&GalleryItem> = items.iter().filter(|i| i.category == cat.name).collect();
            assert_eq!(mine.len(), 3);
            assert!(
                mine.iter()
                    .all(|i| cat.rooms.iter().all(|r| !i.source.contains(&format!("studio {r},"))))
            );
        }
    }
}
