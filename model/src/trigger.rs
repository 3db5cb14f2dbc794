//! The training-only Transition-Critical Trigger Gate (paper Eqs.
//! latent_transition_score, transition_trigger, binary_trigger_gate; appendix
//! joint-space gate, Eqs. app_bimanual_joint_trigger and
//! app_bimanual_binary_trigger_gate).
//!
//! `m_t = 1[r_lat > eta_lat  or  b_p  or  b_r  or  b_g]` with
//! `r_lat = |F_hat_main - F_main| / (|F_main| + eps)` over the main view's
//! V-JEPA tokens, and the action indicators taken over the chunk
//! `a_t .. a_{t+K-1}` (the gripper and joint changes also need `a_{t-1}`).

use serde::{Deserialize, Serialize};

/// Where the parts of an action live.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub enum ActionSpace {
    /// `[dp, dr, g]` end-effector deltas: half-open index ranges of the
    /// translation and rotation deltas and the gripper's index (Meta-World:
    /// `dp = 0..3`, no rotation, `g = 3`; LIBERO: `0..3`, `3..6`, `6`).
    EndEffector { translation: (usize, usize), rotation: Option<(usize, usize)>, gripper: Option<usize> },
    /// Joint positions per arm (`[q_L, g_L, q_R, g_R]` for a bimanual robot):
    /// each arm's joint range and gripper index.
    Joint { arms: Vec<((usize, usize), usize)> },
}

impl ActionSpace {
    pub fn metaworld() -> Self {
        Self::EndEffector { translation: (0, 3), rotation: None, gripper: Some(3) }
    }

    pub fn libero() -> Self {
        Self::EndEffector { translation: (0, 3), rotation: Some((3, 6)), gripper: Some(6) }
    }

    /// `[q_L (6), g_L, q_R (6), g_R]`, the appendix's dual-arm layout.
    pub fn bimanual_joints() -> Self {
        Self::Joint { arms: vec![((0, 6), 6), ((7, 13), 13)] }
    }

    /// The smallest action width this layout addresses.
    pub fn min_dim(&self) -> usize {
        match self {
            Self::EndEffector { translation, rotation, gripper } => {
                translation.1.max(rotation.map_or(0, |r| r.1)).max(gripper.map_or(0, |g| g + 1))
            }
            Self::Joint { arms } => arms.iter().map(|(q, g)| q.1.max(g + 1)).max().unwrap_or(0),
        }
    }
}

/// Thresholds (paper: eta_lat 0.2-0.5, eta_p = eta_r = 0.8 on LIBERO).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Thresholds {
    pub eta_lat: f32,
    pub eta_p: f32,
    pub eta_r: f32,
    pub eta_g: f32,
    /// Joint-space motion threshold.
    #[serde(default)]
    pub eta_q: f32,
}

/// Which evidence opens the gate (Tab. ablation_trigger; `dense` = always on).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum GateVariant {
    #[default]
    LatentAction,
    LatentOnly,
    ActionOnly,
    Dense,
    /// Fires with probability `rate` (choose it as the default gate's firing rate).
    Random {
        rate: f32,
    },
}

/// Every term of one decision.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct Decision {
    pub m: bool,
    pub r_lat: f32,
    /// End effector: translation, rotation, gripper indicators.
    pub b_p: bool,
    pub b_r: bool,
    pub b_g: bool,
    /// Joint space: per arm, motion and gripper-switch indicators.
    pub b_q_arm: Vec<bool>,
    pub b_g_arm: Vec<bool>,
}

impl Decision {
    pub fn action_fired(&self) -> bool {
        self.b_p || self.b_r || self.b_g || self.b_q_arm.iter().chain(&self.b_g_arm).any(|b| *b)
    }
}

/// Eq. latent_transition_score.
pub fn latent_score(f_hat: &[f32], f: &[f32], eps: f32) -> f32 {
    let num: f32 = f_hat.iter().zip(f).map(|(a, b)| (a - b) * (a - b)).sum::<f32>().sqrt();
    let den: f32 = f.iter().map(|x| x * x).sum::<f32>().sqrt();
    num / (den + eps)
}

fn norm(v: &[f32]) -> f32 {
    v.iter().map(|x| x * x).sum::<f32>().sqrt()
}

/// Largest per-step quantities over the chunk: translation and rotation
/// norms, gripper change; per arm joint-change norm and gripper change.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ChunkMotion {
    pub max_dp: f32,
    pub max_dr: f32,
    pub max_dg: f32,
    pub max_dq_arm: Vec<f32>,
    pub max_dg_arm: Vec<f32>,
}

/// Motion statistics of `chunk` (`K x D`, row-major) after `prev` (`a_{t-1}`).
pub fn chunk_motion(space: &ActionSpace, prev: &[f32], chunk: &[f32], d: usize) -> Result<ChunkMotion, String> {
    if d < space.min_dim() || prev.len() != d || chunk.is_empty() || chunk.len() % d != 0 {
        return Err(format!(
            "trigger gate: prev has {} values and the chunk {} for action dim {d} (the action space needs >= {})",
            prev.len(),
            chunk.len(),
            space.min_dim()
        ));
    }
    let mut m = ChunkMotion::default();
    let mut last = prev;
    for a in chunk.chunks_exact(d) {
        match space {
            ActionSpace::EndEffector { translation, rotation, gripper } => {
                m.max_dp = m.max_dp.max(norm(&a[translation.0..translation.1]));
                if let Some(r) = rotation {
                    m.max_dr = m.max_dr.max(norm(&a[r.0..r.1]));
                }
                if let Some(g) = gripper {
                    m.max_dg = m.max_dg.max((a[*g] - last[*g]).abs());
                }
            }
            ActionSpace::Joint { arms } => {
                m.max_dq_arm.resize(arms.len(), 0.0);
                m.max_dg_arm.resize(arms.len(), 0.0);
                for (i, ((q0, q1), g)) in arms.iter().enumerate() {
                    let dq: f32 = (*q0..*q1).map(|j| (a[j] - last[j]).powi(2)).sum::<f32>().sqrt();
                    m.max_dq_arm[i] = m.max_dq_arm[i].max(dq);
                    m.max_dg_arm[i] = m.max_dg_arm[i].max((a[*g] - last[*g]).abs());
                }
            }
        }
        last = a;
    }
    Ok(m)
}

/// Eqs. transition_trigger / binary_trigger_gate (and the joint-space
/// variants) for one frame. `u` is a uniform draw in [0, 1) for the random
/// variant (ignored otherwise), so the caller owns the seed.
pub fn decide(variant: GateVariant, th: &Thresholds, r_lat: f32, motion: &ChunkMotion, u: f32) -> Decision {
    let mut d = Decision {
        r_lat,
        b_p: motion.max_dp > th.eta_p,
        b_r: motion.max_dr > th.eta_r,
        b_g: motion.max_dg > th.eta_g,
        b_q_arm: motion.max_dq_arm.iter().map(|q| *q > th.eta_q).collect(),
        b_g_arm: motion.max_dg_arm.iter().map(|g| *g > th.eta_g).collect(),
        m: false,
    };
    let lat = r_lat > th.eta_lat;
    d.m = match variant {
        GateVariant::LatentAction => lat || d.action_fired(),
        GateVariant::LatentOnly => lat,
        GateVariant::ActionOnly => d.action_fired(),
        GateVariant::Dense => true,
        GateVariant::Random { rate } => u < rate,
    };
    d
}

/// `q`-quantile (0..=1) of `v` (linear interpolation; NaNs ignored).
pub fn quantile(v: &[f32], q: f64) -> f32 {
    let mut s: Vec<f32> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return f32::NAN;
    }
    s.sort_by(f32::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (s.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    let w = (pos - lo as f64) as f32;
    s[lo] * (1.0 - w) + s[hi] * w
}
