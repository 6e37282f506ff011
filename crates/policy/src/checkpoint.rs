//! Policy checkpoints: safetensors weights (checked by name and shape by checkvla-nn) plus a
//! JSON sidecar with the architecture, the action normaliser and the weights' content hash.
//! It does not train or sample; it only freezes and thaws a trained policy.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use checkvla_nn::{content_hash, load_safetensors_bytes, to_safetensors_bytes, ParamStore};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::config::PolicyConfig;
use crate::model::PolicyModel;
use crate::normalize::ActionNormalizer;
use crate::PolicyError;

/// Value of the sidecar's `format` field.
pub const SIDECAR_FORMAT: &str = "checkvla-policy/1";

/// The JSON written beside the weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sidecar {
    pub format: String,
    pub config: PolicyConfig,
    pub normalizer: ActionNormalizer,
    /// `sha256:<hex>` of the safetensors file.
    pub weights_hash: String,
    /// μ_F subtracted from exported features (empty: none).
    #[serde(default)]
    pub feature_mean: Vec<f32>,
    /// Free-form provenance (training steps, final loss, ...).
    #[serde(default)]
    pub info: BTreeMap<String, String>,
}

/// A trained (or freshly initialised) policy: architecture, normaliser and weights.
#[derive(Clone, Debug)]
pub struct PolicyCheckpoint {
    pub config: PolicyConfig,
    pub normalizer: ActionNormalizer,
    pub store: ParamStore<f32>,
    /// μ_F, `(pooled_tokens * d_model)`: the mean pooled feature over the training demos,
    /// subtracted from every exported F_t. Without it the tokens share a large common
    /// component and frames tens of ticks apart have cosine > 0.95, so the bank's similarity
    /// filter would reject nearly every write. Empty: no centring.
    pub feature_mean: Vec<f32>,
    pub info: BTreeMap<String, String>,
}

/// The normaliser models exactly the configured cumulative channels, with one scale per
/// chunk position (or none at all).
fn representation_matches(config: &PolicyConfig, n: &ActionNormalizer) -> bool {
    n.cumulative == config.cumulative_channels
        && n.cumulative_scale.len()
            == if n.cumulative.is_empty() {
                0
            } else {
                config.horizon
            }
        && n.cumulative_scale.iter().all(|s| s.is_finite() && *s > 0.0)
        && n.chunk_frame == config.mobility_frame.chunk_frame()
        && n.anchor == config.anchor()
        && n.hand == config.hand_anchor()
        && n.roll == config.roll_anchor()
}

impl PolicyCheckpoint {
    /// A freshly initialised policy (weights from `rng`).
    pub fn init(
        config: &PolicyConfig,
        normalizer: ActionNormalizer,
        rng: &mut impl Rng,
    ) -> Result<Self, PolicyError> {
        if normalizer.action_dim() != config.action_dim {
            return Err(PolicyError::InvalidConfig {
                field: "normalizer",
                why: "has a different action dimension than the model",
            });
        }
        if !representation_matches(config, &normalizer) {
            return Err(PolicyError::InvalidConfig {
                field: "normalizer",
                why: "its cumulative channels (and one scale per chunk position), chunk frame and anchors must match the model's cumulative_channels, mobility_frame, mobility_anchor_m, hand_anchor_reach_m, hand_anchor_feedback, hand_anchor_wait_drive, hand_anchor_torso and roll_anchor_reach_m",
            });
        }
        let mut store = ParamStore::new();
        PolicyModel::new(&mut store, config)?;
        store.init(rng);
        Ok(Self {
            config: config.clone(),
            normalizer,
            store,
            feature_mean: Vec::new(),
            info: BTreeMap::new(),
        })
    }

    /// The network whose parameter ids index `self.store`.
    pub fn model(&self) -> Result<PolicyModel, PolicyError> {
        PolicyModel::new(&mut ParamStore::<f32>::new(), &self.config)
    }

    /// Scalar parameter count.
    pub fn n_params(&self) -> usize {
        self.store.n_params()
    }

    /// The safetensors bytes and the sidecar JSON.
    pub fn to_bytes(&self) -> (Vec<u8>, String) {
        let mut meta = BTreeMap::new();
        meta.insert("model".to_string(), "checkvla-policy".to_string());
        let weights = to_safetensors_bytes(&self.store, &meta);
        let sidecar = Sidecar {
            format: SIDECAR_FORMAT.to_string(),
            config: self.config.clone(),
            normalizer: self.normalizer.clone(),
            weights_hash: content_hash(&weights),
            feature_mean: self.feature_mean.clone(),
            info: self.info.clone(),
        };
        let json = serde_json::to_string_pretty(&sidecar).expect("sidecar serialises");
        (weights, json)
    }

    /// Rebuilds a checkpoint; refuses weights whose tensors are missing, extra or of another
    /// shape than the sidecar's architecture (the message names the tensor and both shapes),
    /// and weights whose hash differs from the sidecar's.
    pub fn from_bytes(
        weights: &[u8],
        sidecar_json: &str,
        origin: &str,
    ) -> Result<Self, PolicyError> {
        let side = |why: String| PolicyError::Sidecar {
            path: origin.to_string(),
            why,
        };
        let sc: Sidecar = serde_json::from_str(sidecar_json).map_err(|e| side(e.to_string()))?;
        if sc.format != SIDECAR_FORMAT {
            return Err(side(format!(
                "format `{}`, expected `{SIDECAR_FORMAT}`",
                sc.format
            )));
        }
        let mut store = ParamStore::<f32>::new();
        PolicyModel::new(&mut store, &sc.config)?;
        let loaded = load_safetensors_bytes(&mut store, weights)?;
        if loaded.hash != sc.weights_hash {
            return Err(side(format!(
                "weights hash {} differs from the sidecar's {}",
                loaded.hash, sc.weights_hash
            )));
        }
        if sc.normalizer.action_dim() != sc.config.action_dim {
            return Err(side("normaliser and model disagree on M".to_string()));
        }
        if !representation_matches(&sc.config, &sc.normalizer) {
            return Err(side(format!(
                "the normaliser's cumulative channels {:?} ({} scales), chunk frame {:?}, anchor {:?}, hand anchor {:?} and roll anchor {:?} do not match the model's cumulative_channels {:?} (H = {}), mobility_frame {:?}, mobility_anchor_m {}, hand_anchor_reach_m {}, hand_anchor_feedback {}, hand_anchor_wait_drive {}, hand_anchor_torso {} and roll_anchor_reach_m {}",
                sc.normalizer.cumulative,
                sc.normalizer.cumulative_scale.len(),
                sc.normalizer.chunk_frame,
                sc.normalizer.anchor,
                sc.normalizer.hand,
                sc.normalizer.roll,
                sc.config.cumulative_channels,
                sc.config.horizon,
                sc.config.mobility_frame,
                sc.config.mobility_anchor_m,
                sc.config.hand_anchor_reach_m,
                sc.config.hand_anchor_feedback,
                sc.config.hand_anchor_wait_drive,
                sc.config.hand_anchor_torso,
                sc.config.roll_anchor_reach_m
            )));
        }
        if !sc.feature_mean.is_empty() && sc.feature_mean.len() != sc.config.feature_len() {
            return Err(side(format!(
                "feature_mean has {} values, the model's features have {}",
                sc.feature_mean.len(),
                sc.config.feature_len()
            )));
        }
        Ok(Self {
            config: sc.config,
            normalizer: sc.normalizer,
            store,
            feature_mean: sc.feature_mean,
            info: sc.info,
        })
    }

    /// Sidecar path of a weights path: `policy.safetensors` → `policy.json`.
    pub fn sidecar_path(weights: &Path) -> PathBuf {
        weights.with_extension("json")
    }

    /// Writes `weights_path` and its sidecar; returns the weights' content hash.
    pub fn save(&self, weights_path: &Path) -> Result<String, PolicyError> {
        let (w, json) = self.to_bytes();
        let io = |p: &Path, e: std::io::Error| PolicyError::Sidecar {
            path: p.display().to_string(),
            why: e.to_string(),
        };
        std::fs::write(weights_path, &w).map_err(|e| io(weights_path, e))?;
        let sp = Self::sidecar_path(weights_path);
        std::fs::write(&sp, json).map_err(|e| io(&sp, e))?;
        Ok(content_hash(&w))
    }

    /// Reads `weights_path` and its sidecar.
    pub fn load(weights_path: &Path) -> Result<Self, PolicyError> {
        let io = |p: &Path, e: std::io::Error| PolicyError::Sidecar {
            path: p.display().to_string(),
            why: e.to_string(),
        };
        let w = std::fs::read(weights_path).map_err(|e| io(weights_path, e))?;
        let sp = Self::sidecar_path(weights_path);
        let json = std::fs::read_to_string(&sp).map_err(|e| io(&sp, e))?;
        Self::from_bytes(&w, &json, &sp.display().to_string())
    }
}
