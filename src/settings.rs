//! The resolved configuration of a run: one section per component, each with the paper's
//! values as defaults (configs/default.toml spells them out). Unknown keys are errors that
//! list the valid ones; the resolved file is written beside every run's results.

use serde::{Deserialize, Serialize};

use crate::kitchen::env::EnvConfig;

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Settings {
    /// the 10 Hz loop: chunk length, latency, suppression, guidance rates, rewrite rule
    pub control: checkvla_control::ControlConfig,
    /// the keyframe bank
    pub memory: checkvla_memory::MemoryConfig,
    /// monitoring: span bound, window, α, distance
    pub verifier: checkvla_verifier::config::VerifierConfig,
    /// the kitchen environment's controllers and observations
    pub env: EnvConfig,
    /// how the policy turns its flow model into one chunk per call
    pub policy: PolicySampling,
}

/// Sampling of the policy at run time (not part of the checkpoint).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicySampling {
    /// chunks drawn per policy call; the medoid of their running sums is executed (1: one
    /// draw, as in the paper; see `PolicyRuntimeConfig::consensus_samples`). 8 by default:
    /// measured in README "Policy sampling".
    pub consensus_samples: usize,
    /// scale of each draw's initial noise (`PolicyRuntimeConfig::noise_scale`; 1: the flow
    /// model's own distribution)
    pub noise_scale: f32,
    /// width (odd, ticks) of a centred moving average over the executed chunk's base
    /// commands, from the executing prefix on (`checkvla_policy::smooth_mobility`); 1: none,
    /// as in the paper. Measured in README "Policy sampling".
    pub mobility_smoothing_ticks: usize,
    /// mix the guidance on the running sums of the rate channels, where the commands take the
    /// robot, instead of on each position's command (`PolicyRuntimeConfig::
    /// guidance_on_positions`); false: the paper's mix. Measured in README "Policy sampling".
    pub guidance_on_positions: bool,
    /// classifier-free guidance on the scene (`PolicyRuntimeConfig::scene_guidance`): each
    /// velocity is v_u + w (v_c − v_u), the scene-free field v_u extrapolated through the
    /// observed one; needs a policy trained with `[policy.model] scene_dropout`. 1: off.
    /// Left out of the serialised settings (and so of their hash) when 1.
    #[serde(skip_serializing_if = "is_one")]
    pub scene_guidance: f32,
}

fn is_one(x: &f32) -> bool {
    *x == 1.0
}

impl Default for PolicySampling {
    fn default() -> Self {
        PolicySampling {
            consensus_samples: 8,
            noise_scale: 1.0,
            mobility_smoothing_ticks: 1,
            guidance_on_positions: false,
            scene_guidance: 1.0,
        }
    }
}

impl PolicySampling {
    pub fn validate(&self) -> anyhow::Result<()> {
        if !(self.noise_scale.is_finite() && self.noise_scale >= 0.0) {
            anyhow::bail!(
                "policy.noise_scale = {} is not a noise scale: use a finite value >= 0 (1: the \
                 flow model's own distribution)",
                self.noise_scale
            );
        }
        if !(self.scene_guidance.is_finite() && self.scene_guidance >= 0.0) {
            anyhow::bail!(
                "policy.scene_guidance = {} is not a guidance scale: use a finite value >= 0 \
                 (1: off; above 1 strengthens what the scene changes in a chunk)",
                self.scene_guidance
            );
        }
        if self.mobility_smoothing_ticks % 2 == 0 || self.mobility_smoothing_ticks > 49 {
            anyhow::bail!(
                "policy.mobility_smoothing_ticks = {} is not a smoothing width: use an odd \
                 number of ticks from 1 (no smoothing) to 49",
                self.mobility_smoothing_ticks
            );
        }
        Ok(())
    }

    /// The policy's run-time configuration under these settings, detector samples off.
    pub fn runtime(&self) -> checkvla_policy::PolicyRuntimeConfig {
        checkvla_policy::PolicyRuntimeConfig {
            detector_samples: 0,
            consensus_samples: self.consensus_samples.max(1),
            noise_scale: self.noise_scale,
            mobility_smoothing_ticks: self.mobility_smoothing_ticks,
            guidance_on_positions: self.guidance_on_positions,
            scene_guidance: self.scene_guidance,
            ..Default::default()
        }
    }
}

impl Settings {
    /// Defaults ← file ← `--set key=value` overrides.
    pub fn load(file: Option<&std::path::Path>, sets: &[String]) -> anyhow::Result<Settings> {
        let s: Settings = crate::config::resolve(file, sets)?;
        s.env.validate()?;
        s.policy.validate()?;
        Ok(s)
    }

    /// A short content hash of the resolved configuration (for provenance).
    pub fn hash(&self) -> String {
        let text = toml::to_string(self).unwrap_or_default();
        format!("{:016x}", fnv1a(text.as_bytes()))
    }
}

fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_default_config_equals_the_built_in_defaults() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/default.toml");
        let from_file = Settings::load(Some(&path), &[]).unwrap();
        assert_eq!(from_file, Settings::default());
    }

    #[test]
    fn an_unknown_section_or_key_names_the_valid_ones() {
        let e = Settings::load(None, &["contrl.d_lat=4".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("contrl") && e.contains("control"), "{e}");
        let e = Settings::load(None, &["control.d_latt=4".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("d_latt"), "{e}");
    }

    #[test]
    fn a_negative_or_nan_noise_scale_is_refused_by_name() {
        for bad in ["-0.5", "nan"] {
            let e = Settings::load(None, &[format!("policy.noise_scale={bad}")])
                .unwrap_err()
                .to_string();
            assert!(e.contains("policy.noise_scale"), "{e}");
        }
        assert!(Settings::load(None, &["policy.noise_scale=0.5".into()]).is_ok());
    }

    #[test]
    fn scene_guidance_is_checked_by_name_and_left_out_of_the_hash_when_off() {
        for bad in ["-1", "nan", "inf"] {
            let e = Settings::load(None, &[format!("policy.scene_guidance={bad}")])
                .unwrap_err()
                .to_string();
            assert!(e.contains("policy.scene_guidance"), "{e}");
        }
        let on = Settings::load(None, &["policy.scene_guidance=1.5".into()]).unwrap();
        assert_eq!(on.policy.runtime().scene_guidance, 1.5);
        // off, the settings (and so every earlier run record's hash) are as before the key
        let off = Settings::load(None, &["policy.scene_guidance=1".into()]).unwrap();
        assert!(!toml::to_string(&off).unwrap().contains("scene_guidance"));
        assert_eq!(off.hash(), Settings::default().hash());
        assert_ne!(on.hash(), off.hash());
    }
}
