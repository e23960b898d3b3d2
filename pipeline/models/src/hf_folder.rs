//! A Hugging Face style model folder: `config.json`, `model.safetensors` (or a sharded
//! `model.safetensors.index.json`) and `tokenizer.json`.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use serde::de::DeserializeOwned;

use crate::ModelError;

#[derive(Debug, Clone)]
pub struct HfFolder {
    dir: PathBuf,
    /// Said in every "missing" error: how to get this model.
    fix: String,
}

impl HfFolder {
    /// Opens `dir`; `fix` tells the user how to obtain the model if a file is missing.
    pub fn open(dir: impl Into<PathBuf>, fix: impl Into<String>) -> Result<Self, ModelError> {
        let dir = dir.into();
        let fix = fix.into();
        if !dir.is_dir() {
            return Err(ModelError::Missing {
                path: dir.display().to_string(),
                what: "entirely (no such folder)".into(),
                fix,
            });
        }
        Ok(Self { dir, fix })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn require(&self, name: &str) -> Result<PathBuf, ModelError> {
        let p = self.dir.join(name);
        if p.is_file() {
            Ok(p)
        } else {
            Err(ModelError::Missing {
                path: self.dir.display().to_string(),
                what: format!("`{name}`"),
                fix: self.fix.clone(),
            })
        }
    }

    /// Parses `config.json` into `T`.
    pub fn config<T: DeserializeOwned>(&self) -> Result<T, ModelError> {
        let p = self.require("config.json")?;
        let text = std::fs::read_to_string(&p).map_err(|e| ModelError::io(&p, e))?;
        serde_json::from_str(&text).map_err(|e| ModelError::Invalid {
            path: p.display().to_string(),
            reason: format!("config.json does not parse: {e}"),
        })
    }

    /// The raw `config.json`, for configs candle does not deserialise itself.
    pub fn config_value(&self) -> Result<serde_json::Value, ModelError> {
        self.config()
    }

    /// The weights as a VarBuilder (safetensors, one file or shards).
    pub fn weights(
        &self,
        dtype: DType,
        device: &Device,
    ) -> Result<VarBuilder<'static>, ModelError> {
        Ok(VarBuilder::from_tensors(self.tensors(device)?, dtype, device))
    }

    /// Every tensor of the weights by name (safetensors, one file or shards), read once.
    pub fn tensors(
        &self,
        device: &Device,
    ) -> Result<std::collections::HashMap<String, candle_core::Tensor>, ModelError> {
        let single = self.dir.join("model.safetensors");
        let files = if single.is_file() {
            vec![single]
        } else {
            let index = self.dir.join("model.safetensors.index.json");
            if !index.is_file() {
                return Err(ModelError::Missing {
                    path: self.dir.display().to_string(),
                    what: "`model.safetensors` (or `model.safetensors.index.json`)".into(),
                    fix: self.fix.clone(),
                });
            }
            let text = std::fs::read_to_string(&index).map_err(|e| ModelError::io(&index, e))?;
            let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| {
                ModelError::Invalid { path: index.display().to_string(), reason: e.to_string() }
            })?;
            let mut shards: Vec<String> = v["weight_map"]
                .as_object()
                .map(|m| m.values().filter_map(|s| s.as_str().map(str::to_string)).collect())
                .unwrap_or_default();
            shards.sort();
            shards.dedup();
            shards.into_iter().map(|s| self.dir.join(s)).collect()
        };
        for f in &files {
            if !f.is_file() {
                return Err(ModelError::Missing {
                    path: self.dir.display().to_string(),
                    what: format!("weight shard `{}`", f.display()),
                    fix: self.fix.clone(),
                });
            }
        }
        // Read, not memory-mapped: candle's mmap constructor is `unsafe` (the file must not
        // change while mapped) and the workspace denies unsafe code.
        let mut tensors = std::collections::HashMap::new();
        for f in &files {
            let loaded = candle_core::safetensors::load(f, device).map_err(|e| {
                ModelError::Invalid { path: f.display().to_string(), reason: e.to_string() }
            })?;
            tensors.extend(loaded);
        }
        Ok(tensors)
    }

    /// `tokenizer.json`.
    pub fn tokenizer(&self) -> Result<tokenizers::Tokenizer, ModelError> {
        let p = self.require("tokenizer.json")?;
        tokenizers::Tokenizer::from_file(&p).map_err(|e| ModelError::Invalid {
            path: p.display().to_string(),
            reason: format!("tokenizer.json does not load: {e}"),
        })
    }
}
