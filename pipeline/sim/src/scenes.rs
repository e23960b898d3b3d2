//! Scenes by name or by path. The evaluation scenes are compiled in from
//! `data_samples/scenes/`, so `S1` works from any folder.

use crate::SimError;
use crate::scene::SceneFile;

/// The shipped scenes: name and JSON text.
pub const BUILTIN: &[(&str, &str)] = &[
    ("S1", include_str!("../../../data_samples/scenes/S1.json")),
    ("S2", include_str!("../../../data_samples/scenes/S2.json")),
    ("S3", include_str!("../../../data_samples/scenes/S3.json")),
    ("S4", include_str!("../../../data_samples/scenes/S4.json")),
    ("S5", include_str!("../../../data_samples/scenes/S5.json")),
    ("large", include_str!("../../../data_samples/scenes/large.json")),
    ("dynamic", include_str!("../../../data_samples/scenes/dynamic.json")),
];

/// Loads a scene by built-in name (`S1`..`S5`, `large`, `dynamic`), `train:<seed>` for a
/// generated training scene, or a path to a scene file.
pub fn load(name_or_path: &str) -> Result<SceneFile, SimError> {
    if let Some((_, text)) = BUILTIN.iter().find(|(n, _)| *n == name_or_path) {
        return SceneFile::parse(text);
    }
    if let Some(seed) = name_or_path.strip_prefix("train:") {
        let seed: u64 = seed.parse().map_err(|_| SimError::UnknownScene {
            name: name_or_path.into(),
            known: "train:<integer seed>".into(),
        })?;
        return Ok(crate::generate::training_scene(seed));
    }
    let path = std::path::Path::new(name_or_path);
    if !path.exists() {
        return Err(SimError::UnknownScene {
            name: name_or_path.into(),
            known: BUILTIN.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ")
                + ", train:<seed>",
        });
    }
    let text = std::fs::read_to_string(path)
        .map_err(|e| SimError::SceneIo { path: name_or_path.into(), reason: e.to_string() })?;
    SceneFile::parse(&text)
}
