//! Which model a `--model` value or a shipped name means, for the command line and the service.
//!
//! A value with a path separator, or naming an existing directory, is a model directory. Any other
//! value is a name, looked up as `<models dir>/<name>/` (the models dir: `--models-dir`,
//! `HEATCORR_MODELS_DIR`, else `models`, as for `serve`). The name `default` falls back to the
//! model built into the binary (`models/default/` at build time) when the models dir has none.

use crate::fmnet::model_file::{card_preprocess_and_k, load_model_from_bytes};
use crate::fmnet::{FmNetError, FmNetModel};
use crate::shape::PreprocessParams;
use burn::tensor::Device;
use std::path::{Path, PathBuf};

/// The model used when none is named.
pub const DEFAULT_MODEL: &str = "default";
/// Where model names are looked up when neither `--models-dir` nor `HEATCORR_MODELS_DIR` says.
pub const DEFAULT_MODELS_DIR: &str = "models";
/// The file every model directory holds.
pub const MODEL_CARD: &str = "card.json";

/// The files of the default model built into the binary (name, bytes), card first.
pub const EMBEDDED_DEFAULT: [(&str, &[u8]); 3] = [
    (MODEL_CARD, include_bytes!("../models/default/card.json")),
    (
        "model.safetensors",
        include_bytes!("../models/default/model.safetensors"),
    ),
    ("CARD.md", include_bytes!("../models/default/CARD.md")),
];

/// Where a model's files are.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ModelSource {
    /// A model directory on disk.
    Dir(PathBuf),
    /// The default model built into the binary ([`EMBEDDED_DEFAULT`]).
    Embedded,
}

impl ModelSource {
    /// How errors and reports name it.
    pub fn label(&self) -> String {
        match self {
            ModelSource::Dir(d) => d.display().to_string(),
            ModelSource::Embedded => "default (built in)".into(),
        }
    }

    /// The preprocessing the model was trained with and its k, from the card alone.
    pub fn card_preprocess_and_k(&self) -> Result<(Option<PreprocessParams>, usize), FmNetError> {
        match self {
            ModelSource::Dir(d) => Ok((
                crate::fmnet::model_file::model_preprocess_params(d)?,
                crate::fmnet::model_file::model_spectral_k(d)?,
            )),
            ModelSource::Embedded => card_preprocess_and_k(EMBEDDED_DEFAULT[0].1),
        }
    }

    /// Loads the model onto the plain (inference) flex device.
    pub fn load(&self) -> Result<FmNetModel, FmNetError> {
        self.load_on(&Device::flex())
    }

    /// Loads the model onto `device`.
    pub fn load_on(&self, device: &Device) -> Result<FmNetModel, FmNetError> {
        match self {
            ModelSource::Dir(d) => crate::fmnet::load_model_on(d, device),
            ModelSource::Embedded => {
                load_model_from_bytes(EMBEDDED_DEFAULT[0].1, EMBEDDED_DEFAULT[1].1, device)
            }
        }
    }

    /// Writes the model's files (the plain files of a directory) into `target` (created if
    /// needed), each atomically.
    pub fn write_to(&self, target: &Path) -> std::io::Result<()> {
        std::fs::create_dir_all(target)?;
        match self {
            ModelSource::Dir(dir) => {
                for e in std::fs::read_dir(dir)? {
                    let e = e?;
                    if e.file_type()?.is_file() {
                        crate::fsutil::write_atomic(
                            &target.join(e.file_name()),
                            &std::fs::read(e.path())?,
                        )?;
                    }
                }
                Ok(())
            }
            ModelSource::Embedded => {
                for (name, bytes) in EMBEDDED_DEFAULT {
                    crate::fsutil::write_atomic(&target.join(name), bytes)?;
                }
                Ok(())
            }
        }
    }
}

/// The models directory: `explicit`, else `HEATCORR_MODELS_DIR`, else [`DEFAULT_MODELS_DIR`].
pub fn models_dir(explicit: Option<&Path>) -> PathBuf {
    explicit
        .map(Path::to_path_buf)
        .or_else(|| std::env::var_os("HEATCORR_MODELS_DIR").map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from(DEFAULT_MODELS_DIR))
}

/// The model `name` means in `models_dir`: its directory when that holds a card, the built-in
/// model for [`DEFAULT_MODEL`], else None.
pub fn named(models_dir: &Path, name: &str) -> Option<ModelSource> {
    let dir = models_dir.join(name);
    if dir.join(MODEL_CARD).is_file() {
        Some(ModelSource::Dir(dir))
    } else if name == DEFAULT_MODEL {
        Some(ModelSource::Embedded)
    } else {
        None
    }
}

/// The model a `--model` value means (see the module's doc); errors are one line.
pub fn resolve(value: &str, models_dir: &Path) -> Result<ModelSource, String> {
    let path = Path::new(value);
    if value.contains('/') || value.contains(std::path::MAIN_SEPARATOR) || path.is_dir() {
        if !path.join(MODEL_CARD).is_file() {
            return Err(format!(
                "model {value}: not a model directory (it has no {MODEL_CARD})"
            ));
        }
        return Ok(ModelSource::Dir(path.to_path_buf()));
    }
    if value.is_empty() {
        return Err("--model: empty model name".into());
    }
    named(models_dir, value).ok_or_else(|| {
        format!(
            "unknown model '{value}': no {value}/{MODEL_CARD} in the models directory {} \
             (--models-dir or HEATCORR_MODELS_DIR; a model directory elsewhere: give its path)",
            models_dir.display()
        )
    })
}

/// The models `serve` registers from `models_dir`: each subdirectory holding a card (sorted by
/// name), or the built-in default alone when `models_dir` cannot be read (there is none).
pub fn shipped(models_dir: &Path) -> Vec<(String, ModelSource)> {
    let Ok(entries) = std::fs::read_dir(models_dir) else {
        return vec![(DEFAULT_MODEL.to_string(), ModelSource::Embedded)];
    };
    let mut names: Vec<String> = entries
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
        .into_iter()
        .filter_map(|n| match named(models_dir, &n)? {
            ModelSource::Dir(d) => Some((n, ModelSource::Dir(d))),
            ModelSource::Embedded => None,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_embedded_default_loads_and_names_its_weights_file() {
        let card = EMBEDDED_DEFAULT[0].1;
        let weights = crate::fmnet::model_file::card_weights_file(card).unwrap();
        assert_eq!(weights, EMBEDDED_DEFAULT[1].0);
        let m = ModelSource::Embedded.load().unwrap();
        assert_eq!(
            ModelSource::Embedded.card_preprocess_and_k().unwrap().1,
            m.k
        );
        assert!(m.weights_sha256.is_some());
    }

    #[test]
    fn names_paths_and_the_default_fallback() {
        let root = std::env::temp_dir().join(format!("heatcorr-resolve-{}", std::process::id()));
        let models = root.join("models");
        std::fs::create_dir_all(models.join("mine")).unwrap();
        std::fs::write(models.join("mine").join(MODEL_CARD), b"{}").unwrap();
        std::fs::create_dir_all(models.join("empty")).unwrap();
        assert_eq!(
            resolve("mine", &models),
            Ok(ModelSource::Dir(models.join("mine")))
        );
        // no default in the directory: the built-in one
        assert_eq!(resolve("default", &models), Ok(ModelSource::Embedded));
        assert_eq!(
            resolve("default", &root.join("absent")),
            Ok(ModelSource::Embedded)
        );
        // a default on disk wins
        std::fs::create_dir_all(models.join("default")).unwrap();
        std::fs::write(models.join("default").join(MODEL_CARD), b"{}").unwrap();
        assert_eq!(
            resolve("default", &models),
            Ok(ModelSource::Dir(models.join("default")))
        );
        // a path is a directory, never a name
        let p = models.join("mine");
        assert_eq!(
            resolve(p.to_str().unwrap(), Path::new("/nonexistent")),
            Ok(ModelSource::Dir(p))
        );
        let e = resolve("nope", &models).unwrap_err();
        assert!(
            e.starts_with("unknown model 'nope'") && !e.contains('\n'),
            "{e}"
        );
        let e = resolve(models.join("empty").to_str().unwrap(), &models).unwrap_err();
        assert!(e.contains("not a model directory"), "{e}");
        // serve: the directories with a card; the built-in default only without a directory
        let names: Vec<String> = shipped(&models).into_iter().map(|(n, _)| n).collect();
        assert_eq!(names, ["default", "mine"]);
        assert_eq!(
            shipped(&root.join("absent")),
            vec![("default".to_string(), ModelSource::Embedded)]
        );
        std::fs::remove_dir_all(&root).unwrap();
    }
}
